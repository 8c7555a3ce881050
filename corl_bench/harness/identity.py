"""A run's identity: what a checkpoint must share with the run that resumes it.

A checkpoint is only worth resuming into the run that wrote it. Its identity is everything that
decides the run's numbers: the run config without its location (out, name, data root), the
resolved algorithm config and protocol, the sha256 of every dataset it trains on, and the code's
result-relevant version. The identity's own sha256 is stored in the checkpoint, in latest.json and
in config.json; a resume recomputes it from config.json and the datasets on disk, and refuses a
mismatch in one line naming what differs.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from corl_bench import __version__

#: Bumped whenever a change of code changes a run's numbers (the golden files move with it): a
#: checkpoint written by code of another results version is not resumed.
RESULTS_VERSION = 1

#: RunConfig fields that say where a run lives or what it reports to, not what it computes.
NOT_IDENTITY = frozenset({"out", "name", "data_root", "stop_after_steps", "tensorboard", "wandb",
                          "checkpoint_every", "experiment"})
#: Protocol fields that change the files a run writes, not its numbers.
PROTOCOL_NOT_IDENTITY = frozenset({"checkpoint_every", "log_every"})


class IdentityMismatch(RuntimeError):
    """A checkpoint written by another run (another config, other data, other code) than the one
    resuming it; the message is one line naming what differs."""


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def run_identity(run_config: dict[str, Any], algo_config: dict[str, Any], protocol: dict[str, Any],
                 data_sha256: list[str | None]) -> dict[str, Any]:
    """The identity of a run (a JSON-able dict) with its sha256 under `hash`."""
    ident = {"config": {k: v for k, v in run_config.items() if k not in NOT_IDENTITY},
             "algo_config": algo_config,
             "protocol": {k: v for k, v in protocol.items() if k not in PROTOCOL_NOT_IDENTITY},
             "data_sha256": list(data_sha256),
             "code": {"package": __version__, "results_version": RESULTS_VERSION}}
    return {**ident, "hash": hashlib.sha256(_canonical(ident).encode()).hexdigest()}


def _flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: obj}


_LABELS = {"config": "run config", "algo_config": "algorithm config", "protocol": "protocol", "code": "code"}


def differences(saved: dict[str, Any], current: dict[str, Any], limit: int = 3) -> list[str]:
    """Human lines for what differs between two identities, e.g. `algorithm config lr: 0.5 in the
    checkpoint, 0.001 here`; the data by position."""
    out: list[str] = []
    a_data, b_data = saved.get("data_sha256") or [], current.get("data_sha256") or []
    if a_data != b_data:
        pos = [i for i in range(max(len(a_data), len(b_data)))
               if (a_data[i] if i < len(a_data) else None) != (b_data[i] if i < len(b_data) else None)]
        out.append(f"the data of stream position(s) {', '.join(map(str, pos))} changed since the checkpoint "
                   f"(sha256 {str(a_data[pos[0]] if pos[0] < len(a_data) else None)[:12]}... then, "
                   f"{str(b_data[pos[0]] if pos[0] < len(b_data) else None)[:12]}... on disk now)")
    a, b = _flatten({k: saved.get(k) for k in _LABELS}), _flatten({k: current.get(k) for k in _LABELS})
    for key in sorted(set(a) | set(b)):
        if a.get(key) != b.get(key):
            section, _, field = key.partition(".")
            out.append(f"{_LABELS[section]} {field or section}: {_short(a.get(key))} in the checkpoint, "
                       f"{_short(b.get(key))} here")
    if len(out) > limit:
        out = out[:limit] + [f"and {len(out) - limit} more"]
    return out


def _short(v: Any) -> str:
    text = _canonical(v)
    return text if len(text) <= 40 else text[:37] + "..."


def check_identity(saved: dict[str, Any] | None, current: dict[str, Any], where: str) -> None:
    """Raise IdentityMismatch unless the checkpoint's identity `saved` is `current`'s."""
    if saved is None:
        raise IdentityMismatch(f"{where} carries no run identity (written before checkpoints did), so it cannot be "
                               "checked against this run's config and data; resume it anyway with "
                               "--trust-checkpoint if it is yours")
    if saved.get("hash") == current.get("hash"):
        return
    what = "; ".join(differences(saved, current)) or "its identity hash differs"
    raise IdentityMismatch(f"{where} belongs to another run ({what}): it was not resumed and nothing was changed; "
                           "resume the run that wrote it, or start this one again")
