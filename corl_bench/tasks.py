"""The task registry: every task of every registered suite, as a frozen `TaskSpec`.

The suites themselves live in `corl_bench.suites` (built-in: `metaworld`, the 50 Meta-World v3
manipulation tasks; `ant-dir`, the paper's 40 goal directions; `cheetah-dir`, forward and
backward); this module is their union, with name resolution: each suite may map other spellings
to its canonical names (Meta-World v1/v2 and bare names map to v3 and say so once).
"""

from __future__ import annotations

import logging
import warnings

from corl_bench import suites
from corl_bench.naming import unknown_name_error
from corl_bench.suites.base import EPISODE_STEPS, TaskSpec

log = logging.getLogger(__name__)

__all__ = ["EPISODE_STEPS", "TaskSpec", "get_task", "list_tasks", "resolve_task_name"]

_CACHE: tuple[int, dict[str, TaskSpec]] | None = None


def _registry() -> dict[str, TaskSpec]:
    """name -> TaskSpec over every registered suite, rebuilt when a suite is registered."""
    global _CACHE
    gen = suites.generation()
    if _CACHE is None or _CACHE[0] != gen:
        reg: dict[str, TaskSpec] = {}
        for name in suites.list_suites():
            for spec in suites.get_suite(name).tasks():
                if spec.name in reg:
                    raise ValueError(f"task {spec.name!r} of suite {name!r} is already a task of "
                                     f"{reg[spec.name].suite!r}")
                reg[spec.name] = spec
        _CACHE = (gen, reg)
    return _CACHE[1]


def __getattr__(name: str):  # SUITES: the registered suites' names, read at access time
    if name == "SUITES":
        return tuple(suites.list_suites())
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def list_tasks(suite: str | None = None) -> list[str]:
    """Canonical task names, optionally of one suite (metaworld, ant-dir, cheetah-dir, ...)."""
    if suite is not None and suite not in suites.list_suites():
        raise unknown_name_error("suite", suite, suites.list_suites())
    return [n for n, t in _registry().items() if suite is None or t.suite == suite]


_ALIAS_NOTED: set[str] = set()


def resolve_task_name(name: str) -> str:
    """The canonical name of `name`: exact names first, then each suite's aliases (a Meta-World
    v1/v2 or bare name maps to v3, noted once)."""
    reg = _registry()
    if name in reg:
        return name
    key = name.strip().lower()
    if key in reg:
        return key
    for suite_name in suites.list_suites():
        canonical = suites.get_suite(suite_name).aliases(key)
        if canonical is not None and canonical in reg:
            if suite_name == "metaworld" and name not in _ALIAS_NOTED:
                _ALIAS_NOTED.add(name)
                warnings.warn(f"task {name!r} resolves to {canonical!r}: Meta-World 3.x only has v3 environments",
                              stacklevel=3)
            return canonical
    raise unknown_name_error("task", name, reg)


def get_task(name: str) -> TaskSpec:
    """The frozen `TaskSpec` of `name` (aliases accepted; unknown names suggest close ones)."""
    return _registry()[resolve_task_name(name)]
