"""The `corl-run` command that makes a run again, rebuilt from its config.json (pasteable, no placeholders)."""

from __future__ import annotations

import shlex
from collections.abc import Mapping
from typing import Any

#: RunConfig fields and the corl-run flag that sets each (value flags; None/False/default values are left out).
_FLAGS = (("quality", "--quality"), ("steps_per_task", "--steps-per-task"), ("eval_episodes", "--eval-episodes"),
          ("evals_per_task", "--evals-per-task"), ("obs_noise", "--obs-noise"))


def run_command(config: Mapping[str, Any]) -> str:
    """`corl-run --algo A --stream S [--data-version V] --preset P --seeds N [--set k=v ...] ...` for the run
    whose config.json is `config` (its `run_config` where recorded, else the top-level fields), each
    word shell-quoted; the output folder is corl-run's default, so the line pastes as it is."""
    rc = config.get("run_config") if isinstance(config.get("run_config"), Mapping) else {}

    def get(key: str, default: Any = None) -> Any:
        v = rc.get(key)
        return config.get(key, default) if v is None else v

    words = ["corl-run", "--algo", str(get("algo", "?")), "--stream", str(get("stream", "?"))]
    version = get("data_version")
    if version and version != "small":
        words += ["--data-version", str(version)]
    words += ["--preset", str(get("preset", "cpu")), "--seeds", str(get("seed", 0))]
    overrides = rc.get("overrides")
    if not isinstance(overrides, (list, tuple)):
        overrides = config.get("overrides") if isinstance(config.get("overrides"), (list, tuple)) else []
    for o in overrides:
        words += ["--set", str(o)]
    for key, flag in _FLAGS:
        v = rc.get(key)
        if v is not None and v is not False:
            words += [flag, str(v)]
    if rc.get("mixed_data"):
        words.append("--mixed-data")
    if rc.get("ft_p0") not in (None, "measured"):
        words += ["--ft-p0", str(rc["ft_p0"])]
    if rc.get("device") not in (None, "cpu"):
        words += ["--device", str(rc["device"])]
    return " ".join(shlex.quote(w) for w in words)
