"""Experiment files: `corl-run --config FILE` reads a command's options from YAML or TOML.

An experiment file names what a paper's table needs (algorithms, streams, seeds, preset, data
version, `--set` overrides, sweeps, and most other corl-run options) under the options' own names,
`-` or `_` alike (`data-version`, `data_version`), with a few plural aliases (`algorithms`,
`streams`, `set`). Lists may be YAML/TOML lists; `set` a mapping `{lr: 0.001}`; `sweep` a mapping
of lists. The file becomes corl-run options placed before those of the command line, so an option
given beside `--config` overrides the file's (a `--set` key replaces the file's value of that key).
Each run records the file (path, sha256, text) in its `config.json` under `run_config.experiment`,
outside its identity, so a run made from a file and the same run made from the command line are
one run.
"""

from __future__ import annotations

import argparse
import difflib
import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

#: corl-run options an experiment file may not hold: they act on one run or on nothing.
NOT_IN_FILE = frozenset({"resume", "previous_checkpoint", "trust_checkpoint", "list", "show_config", "config",
                         "print_runs", "help"})
#: Other names a file may use for an option (plural forms, the option's own name for `overrides`).
ALIASES = {"algos": "algo", "algorithms": "algo", "algorithm": "algo", "streams": "stream", "seed": "seeds",
           "set": "overrides", "sweeps": "sweep", "tags": "tag"}
#: Keys that describe the file and are not options.
FREE_KEYS = frozenset({"description", "name", "notes"})


class ExperimentFileError(ValueError):
    """A bad experiment file; the message is one line naming the file and the key."""


def _read(path: Path) -> dict[str, Any]:
    """The file's top-level mapping (YAML for .yaml/.yml, TOML for .toml)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ExperimentFileError(f"--config {path}: cannot read it ({exc.strerror or exc})") from None
    suffix = path.suffix.lower()
    if suffix == ".toml":
        try:
            import tomllib
        except ImportError:  # Python 3.10
            try:
                import tomli as tomllib  # type: ignore[no-redef]
            except ImportError:
                raise ImportError('--config FILE.toml on Python 3.10 needs tomli: pip install "corl-bench[experiments]"'
                                  ) from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ExperimentFileError(f"--config {path}: not valid TOML: {exc}") from None
    elif suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ImportError('--config FILE.yaml needs PyYAML: pip install "corl-bench[experiments]"') from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            raise ExperimentFileError(f"--config {path}: not valid YAML{where}: "
                                      f"{getattr(exc, 'problem', None) or exc}") from None
    else:
        raise ExperimentFileError(f"--config {path}: give a .yaml, .yml or .toml file")
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ExperimentFileError(f"--config {path}: the file must hold a mapping of options (key: value), "
                                  f"not a {type(data).__name__}")
    return data


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """corl-run's options a file may hold, by dest."""
    return {a.dest: a for a in parser._actions if a.option_strings and a.dest not in NOT_IN_FILE}


def _scalar(path: Path, key: str, value: Any) -> str:
    if isinstance(value, (dict, list)) or value is None:
        raise ExperimentFileError(f"--config {path}: key {key!r} takes one value, got {value!r}")
    return str(value).lower() if isinstance(value, bool) else str(value)


def _joined(path: Path, key: str, value: Any, sep: str) -> str:
    if isinstance(value, list):
        return sep.join(_scalar(path, key, v) for v in value)
    return _scalar(path, key, value)


def _pairs(path: Path, key: str, value: Any, sweep: bool) -> list[str]:
    """`set` / `sweep` as `key=value` strings (a sweep's values joined by commas)."""
    if isinstance(value, Mapping):
        out = []
        for k, v in value.items():
            v = _joined(path, f"{key}.{k}", v, ",") if sweep else _scalar(path, f"{key}.{k}", v)
            out.append(f"{k}={v}")
        return out
    if isinstance(value, list):
        return [_scalar(path, key, v) for v in value]
    return [_scalar(path, key, value)]


def file_argv(path: str | Path, parser: argparse.ArgumentParser) -> tuple[list[str], dict[str, Any]]:
    """(the corl-run options the file says, as argv, the record a run keeps: path, sha256, text)."""
    p = Path(path)
    data = _read(p)
    options = _options(parser)
    names = sorted({*(d for d in options), *(d.replace("_", "-") for d in options), *ALIASES, *FREE_KEYS}
                   - {"overrides"} | {"set"})
    argv: list[str] = []
    seen: dict[str, str] = {}
    for raw, value in data.items():
        key = str(raw)
        dest = ALIASES.get(key.replace("-", "_"), key.replace("-", "_"))
        if key in FREE_KEYS:
            continue
        if dest not in options:
            near = difflib.get_close_matches(key, names, n=3, cutoff=0.6)
            hint = (f"; did you mean {', '.join(near)}?" if near
                    else f"; the keys are corl-run's options: {', '.join(names)}")
            why = " (it acts on one run directory, not an experiment)" if dest in NOT_IN_FILE else ""
            raise ExperimentFileError(f"--config {p}: unknown key {key!r}{why}{hint}")
        if dest in seen:
            raise ExperimentFileError(f"--config {p}: {key!r} and {seen[dest]!r} are the same option; keep one")
        seen[dest] = key
        action = options[dest]
        flag = action.option_strings[-1] if dest != "overrides" else "--set"
        if isinstance(action, argparse._StoreTrueAction):
            if not isinstance(value, bool):
                raise ExperimentFileError(f"--config {p}: key {key!r} takes true or false, got {value!r}")
            if value:
                argv.append(flag)
        elif isinstance(action, argparse._AppendAction):
            for item in _pairs(p, key, value, sweep=dest == "sweep"):
                argv += [flag, item]
        else:
            if action.type is int and (isinstance(value, bool) or not isinstance(value, int)):
                raise ExperimentFileError(f"--config {p}: key {key!r} takes an integer, got {value!r}")
            sep = ";" if dest == "stream" else ","
            text = _joined(p, key, value, sep)
            if action.choices is not None and text not in action.choices:
                near = difflib.get_close_matches(text, [str(c) for c in action.choices], n=3, cutoff=0.6)
                raise ExperimentFileError(f"--config {p}: key {key!r} is one of {', '.join(map(str, action.choices))}; "
                                          f"got {text!r}{'; did you mean ' + ', '.join(near) + '?' if near else ''}")
            argv += [flag, text]
    text = p.read_text()
    record = {"path": str(p.resolve()), "sha256": hashlib.sha256(text.encode()).hexdigest(), "text": text}
    return argv, record


def last_set_wins(overrides: list[str]) -> list[str]:
    """`--set` items with one per key, the last given (the command line's over the file's), in the
    order the keys first appear."""
    by_key: dict[str, str] = {}
    for item in overrides:
        by_key[item.split("=", 1)[0].strip()] = item
    return list(by_key.values())
