"""What every command-line front end shares: a quiet end on a closed pipe, and progress bars
that also read well in a log file.

`corl-run --list | head` closes stdout before the listing ends; Python would then print a
`BrokenPipeError` traceback (or "Exception ignored" at exit). `pipe_safe` wraps a `main(argv)`
so that the command stops with exit status 141 (128 + SIGPIPE, what a shell reports for a
program killed by SIGPIPE) and prints nothing more, as the Python documentation recommends; it
also prints the command's warnings as one line each, without the source line Python adds.

`progress_bar` is tqdm's bar on a terminal; written to a file or a pipe (a background run's
log), tqdm's carriage returns would make one ever longer line, so there it prints one plain line
at most every `LOG_INTERVAL_S` seconds instead.

`ArgumentParser` is argparse's with close-match suggestions (`difflib`) for a mistyped option
(`--qualty` -> `--quality`) or choice (`corl-data cards` -> `card`): argparse before Python 3.14
names neither. Its usage errors are one line (no usage block before them), ending with where the
help is.
"""

from __future__ import annotations

import argparse
import difflib
import functools
import os
import re
import sys
import warnings
from collections.abc import Callable
from typing import IO, Any

SIGPIPE_STATUS = 141
#: Seconds between the lines of a progress bar written to a file or pipe.
LOG_INTERVAL_S = 30.0


_INVALID_CHOICE = re.compile(r"invalid choice: '([^']*)' \(choose from (.*)\)")


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser whose usage errors suggest the closest option or choice (sub-commands inherit it)."""

    def _all_options(self) -> list[str]:
        """The long options of this parser and of every sub-command below it."""
        out = [o for o in self._option_string_actions if o.startswith("--")]
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    out += sub._all_options() if isinstance(sub, ArgumentParser) else []
        return sorted(set(out))

    def error(self, message: str) -> Any:  # argparse's own signature; it exits
        hint = ""
        if "Did you mean" not in message:
            if message.startswith("unrecognized arguments:"):
                options = self._all_options()
                for token in message.split(":", 1)[1].split():
                    if token.startswith("--"):
                        near = difflib.get_close_matches(token.split("=", 1)[0], options, n=1, cutoff=0.6)
                        if near:
                            hint = f". Did you mean {near[0]}?"
                            break
            elif (m := _INVALID_CHOICE.search(message)) is not None:
                choices = [c.strip().strip("'") for c in m.group(2).split(",")]
                near = difflib.get_close_matches(m.group(1), choices, n=3, cutoff=0.6)
                if near:
                    hint = f". Did you mean: {', '.join(near)}?"
        # one line, not argparse's usage block first: the mistake and its fix are what a reader needs
        self.exit(2, f"{self.prog}: error: {message}{hint or f' (see {self.prog} --help)'}\n")


def _one_line_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                      line: str | None = None) -> str:
    """A warning as the commands print it: one line, without the source line Python shows."""
    return f"warning: {' '.join(str(message).split())}\n"


def pipe_safe(main: Callable[..., int]) -> Callable[..., int]:
    """`main` whose stdout may be closed by the reader (a pager, `head`) without a traceback."""

    @functools.wraps(main)
    def wrapper(*args: Any, **kwargs: Any) -> int:
        warnings.formatwarning = _one_line_warning
        try:
            code = main(*args, **kwargs)
            sys.stdout.flush()   # a pipe closed after the last write fails here, not at exit
            return code
        except BrokenPipeError:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())   # nothing left to flush at interpreter exit
            return SIGPIPE_STATUS

    return wrapper


class _LineStream:
    """A non-terminal stream for tqdm: each refresh becomes one line, without carriage returns."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        text = text.replace("\r", "").strip()
        if text:
            self.stream.write(text + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(total: int, *, desc: str, unit: str, initial: int = 0, disable: bool = False,
                 file: IO[str] | None = None) -> Any:
    """A tqdm bar on `file` (stderr by default): live on a terminal, one line every
    `LOG_INTERVAL_S` seconds elsewhere."""
    from tqdm.auto import tqdm

    stream = sys.stderr if file is None else file
    if disable or (hasattr(stream, "isatty") and stream.isatty()):
        return tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True, file=stream,
                    disable=disable)
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, ncols=100, file=_LineStream(stream),
                mininterval=LOG_INTERVAL_S, maxinterval=LOG_INTERVAL_S * 4)
