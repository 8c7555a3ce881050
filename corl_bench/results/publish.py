"""Publishing a finished run's small files (e.g. into the repository's results/), without machine paths."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from corl_bench.fsutil import atomic_write_bytes
from corl_bench.results.read import read_run, write_metrics
from corl_bench.results.store import CONFIG_FILE, METRICS_FILE, PUBLISHED_FILES, RunFormatError, write_json

# ----------------------------------------------------------------------------- publishing

#: Command-line options whose value is a place on the machine that ran (hidden when published).
_PATH_OPTIONS = ("--out", "--data-root", "--publish", "--resume", "--reevaluate")


def public_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """`config` without the places of the machine that ran it: dataset paths relative to the
    datasets root (`<task>/<quality>.hdf5`; the sha256 beside each names the data), absolute
    directories of the run settings and the command as `DIR`, the program by its name."""
    out = json.loads(json.dumps(config))
    for e in out.get("train_data") or []:
        if isinstance(e, dict) and e.get("task") and e.get("quality"):
            e["path"] = f"{e['task']}/{e['quality']}.hdf5"
    rc = out.get("run_config")
    if isinstance(rc, dict):
        for k in ("out", "data_root"):
            if isinstance(rc.get(k), str) and os.path.isabs(rc[k]):
                rc[k] = "DIR"
    if isinstance(out.get("command"), str):
        argv = out["command"].split(" ")
        argv[0] = os.path.basename(argv[0])
        for i in range(1, len(argv)):
            opt, eq, val = argv[i].partition("=")
            if eq and opt in _PATH_OPTIONS and os.path.isabs(val):
                argv[i] = f"{opt}=DIR"
            elif argv[i - 1] in _PATH_OPTIONS and os.path.isabs(argv[i]):
                argv[i] = "DIR"
        out["command"] = " ".join(argv)
    return out


def publish_run(run_dir: str | os.PathLike[str], dest: str | os.PathLike[str]) -> Path:
    """Copy the small result files of a finished run (config, matrix, curves, start evaluations,
    metrics, summary; never checkpoints, logs or datasets) into the run directory `dest`,
    replacing what an earlier copy left there; config.json as `public_config` makes it, and
    metrics.json (where the run wrote one) computed afresh by this version's metrics, so that a
    run finished by older code is published with today's definitions. RunFormatError for an
    unreadable or incomplete run."""
    src, dest = Path(run_dir), Path(dest)
    run = read_run(src)
    if not run.complete:
        raise RunFormatError(f"{src}: not finished (missing (after_task, eval_task) cells {run.missing_cells[:6]}); "
                             "only finished runs are published")
    if src.resolve() == dest.resolve():
        return dest
    dest.mkdir(parents=True, exist_ok=True)
    for name in PUBLISHED_FILES:
        if name == METRICS_FILE and (src / name).exists():
            continue  # computed afresh below, not copied
        if name == CONFIG_FILE:
            write_json(dest / name, public_config(run.config))
        elif (src / name).exists():
            data = (src / name).read_bytes()
            atomic_write_bytes(dest / name, data)
        elif (dest / name).exists():
            (dest / name).unlink()
    if (src / METRICS_FILE).exists():
        write_metrics(dest)
    return dest
