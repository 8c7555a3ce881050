"""The console scripts' entry points: each imports its command inside a guard, so Ctrl-C at any
moment, during the imports of torch or gymnasium included, ends in one line and exit 130 (a
signal's traceback of 22-46 lines otherwise)."""

from __future__ import annotations

import sys
from collections.abc import Callable

INTERRUPTED = 130


def _guarded(prog: str, load: Callable[[], Callable[[], int]]) -> int:
    try:
        return load()()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return INTERRUPTED


def run() -> int:
    """corl-run."""
    def load() -> Callable[[], int]:
        from corl_bench.harness.cli import main
        return main
    return _guarded("corl-run", load)


def collect() -> int:
    """corl-collect."""
    def load() -> Callable[[], int]:
        from corl_bench.collect.cli import main
        return main
    return _guarded("corl-collect", load)


def data() -> int:
    """corl-data."""
    def load() -> Callable[[], int]:
        from corl_bench.data_cli import main
        return main
    return _guarded("corl-data", load)


def report() -> int:
    """corl-report."""
    def load() -> Callable[[], int]:
        from corl_bench.results import main
        return main
    return _guarded("corl-report", load)


def quickstart() -> int:
    """corl-quickstart."""
    def load() -> Callable[[], int]:
        from corl_bench.quickstart import main
        return main
    return _guarded("corl-quickstart", load)
