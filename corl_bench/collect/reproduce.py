"""Re-collect a data card's dataset with its recorded command and compare the sha256.

A card (an entry of `data_cards/manifest.json`) records the `corl-collect` command that made its
dataset and the sha256 of the dataset's arrays. `reproduce` runs that command into a temporary
directory and compares: the same bytes mean the card is reproducible on this machine. On a
mismatch, a local copy with the card's sha256 (the cache) says which array and episode differ.
A SAC card reuses the trained policy of the local cache when there is one (training it again is
the slow part and is not what is checked); without one the command trains it.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import shlex
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from corl_bench.data.cache import dataset_path, datasets_dir
from corl_bench.data.cards import read_manifest
from corl_bench.data.format import DatasetError, first_difference, read_dataset
from corl_bench.naming import close_matches


class ReproduceError(ValueError):
    """The card cannot be re-collected as asked (unknown card, a command that is not corl-collect)."""


@dataclass
class Reproduction:
    """What re-collecting one card gave."""

    key: str  # "<task>/<quality>"
    command: str
    card_sha256: str
    sha256: str | None  # of the re-collected arrays; None when the collection failed
    difference: str | None = None  # where the arrays differ from a local copy with the card's sha256
    note: str = ""
    log: str = ""  # what corl-collect printed

    @property
    def matches(self) -> bool:
        return self.sha256 is not None and self.sha256 == self.card_sha256


def card_entry(manifest: str | Path, task: str, quality: str) -> tuple[str, dict[str, Any]]:
    """The manifest entry of (task, quality); ReproduceError naming close matches when absent."""
    entries = read_manifest(manifest).get("datasets", {})
    key = f"{task}/{quality}"
    if key not in entries:
        close = close_matches(key, entries, n=4)
        hint = f"; did you mean: {', '.join(close)}?" if close else f" ({len(entries)} cards there)"
        raise ReproduceError(f"no card for {key} in {manifest}{hint}")
    return key, entries[key]


def _command_args(entry: dict[str, Any]) -> tuple[list[str], argparse.Namespace]:
    """The card's corl-collect arguments, checked by corl-collect's own parser."""
    from corl_bench.collect.cli import build_parser

    cmd = entry.get("command")
    argv = shlex.split(cmd) if isinstance(cmd, str) else []
    if not argv or argv[0] != "corl-collect":
        raise ReproduceError(f"the card records no corl-collect command (got {cmd!r}): it cannot be re-collected")
    parser = build_parser()
    parser.exit_on_error = False
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            args = parser.parse_args(argv[1:])
    except (argparse.ArgumentError, SystemExit) as exc:
        raise ReproduceError(f"corl-collect does not accept the card's command {cmd!r}: {exc}") from None
    if args.out is not None or args.force:
        raise ReproduceError("the card's command sets --out or --force, which reproduce chooses itself")
    return argv[1:], args


def _reuse_sac(entry: dict[str, Any], args: argparse.Namespace, tmp: Path, cache_root: Path) -> tuple[bool, str]:
    """Copy the local cache's trained SAC of this card into the temporary root, if it is the one the
    card records (same tasks, seed, steps and hyperparameters): (True, what was reused); otherwise
    (False, why not; "" for a card without SAC)."""
    from corl_bench.collect.sac import sac_dir_for

    if entry.get("policy") != "sac":
        return False, ""
    tasks = [t.strip() for t in args.sac_tasks.split(",")] if args.sac_tasks else [entry["task"]]
    src = sac_dir_for(tasks, cache_root)
    if not (src / "final.zip").exists() or not (src / "train.json").exists():
        return False, f"no trained SAC in {src}: the command trains it (slow)"
    try:
        have = json.loads((src / "train.json").read_text())
    except (OSError, ValueError):
        return False, f"the SAC in {src} has an unreadable train.json: the command trains a new one (slow)"
    want = entry.get("sac_training") or {}
    if not {"seed", "hyperparameters"} <= set(want):
        return False, (f"the card does not record its SAC's seed and hyperparameters, so the SAC in {src} "
                       "cannot be checked against it: the command trains a new one (slow)")
    differs = [k for k in ("steps_done", "seed", "hyperparameters") if have.get(k) != want[k]]
    if differs:
        return False, (f"the SAC in {src} is not the card's (it differs in {', '.join(differs)}): the command "
                       "trains a new one (slow)")
    dst = sac_dir_for(tasks, tmp)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("replay_buffer*"))
    return True, f"reused the trained SAC of {src} (only the collection is re-run)"


def reproduce(task: str, quality: str, manifest: str | Path, *, cache_root: str | Path | None = None,
              keep: str | Path | None = None, say: Callable[[str], None] | None = None) -> Reproduction:
    """Re-collect the card (task, quality) of `manifest` into a temporary root and compare sha256s.

    `cache_root` (default: the cache) is where a local copy and a trained SAC are looked for;
    `keep` moves the re-collected file there instead of deleting it; `say` is told what is about
    to run before the collection starts (it can take long: a SAC trained again)."""
    from corl_bench.collect import cli as collect_cli

    key, entry = card_entry(manifest, task, quality)
    argv, args = _command_args(entry)
    card_sha = str(entry.get("sha256", ""))
    root = datasets_dir(cache_root)
    with tempfile.TemporaryDirectory(prefix="corl-reproduce-") as tmp_name:
        tmp = Path(tmp_name)
        reused, note = _reuse_sac(entry, args, tmp, root)
        actors = Path(manifest).parent / str(entry.get("actors")) if entry.get("actors") else None
        if not reused and actors is not None and actors.exists():
            argv = [*argv, "--sac-actors", str(actors)]  # the card's committed actors instead of a new SAC
            note = f"rolled out the card's committed SAC actors {actors.name} (no training)"
        elif not reused and getattr(args, "sac_actors", None):  # the command itself names committed actors
            note = f"rolls out the SAC actors its command names, {args.sac_actors} (no training)"
        if say is not None:
            say(f"card      {key}: {entry['command']}")
            if note:
                say(f"note      {note}")
            say("re-collecting into a temporary directory ...")
        out = io.StringIO()
        root_log = logging.getLogger()
        handlers_before = list(root_log.handlers)
        try:  # corl-collect's output and log go with the result (its logging setup binds to `out`)
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
                rc = collect_cli.main([*argv, "--out", str(tmp), "--no-progress"])
        except SystemExit as exc:  # an argument corl-collect refused after all
            rc = exc.code if isinstance(exc.code, int) else 1
        finally:  # no handler left writing to `out` once it is gone
            for h in [h for h in root_log.handlers if h not in handlers_before]:
                root_log.removeHandler(h)
        made = dataset_path(entry["task"], entry["quality"], tmp)
        if rc != 0 or not made.exists():
            failed = f"corl-collect exited {rc}" + (f"; {note}" if note else "")
            return Reproduction(key, entry["command"], card_sha, None, note=failed, log=out.getvalue())
        new = read_dataset(made, verify=True)
        result = Reproduction(key, entry["command"], card_sha, str(new.metadata["sha256"]), note=note,
                              log=out.getvalue())
        if not result.matches:
            local = dataset_path(entry["task"], entry["quality"], root)
            try:
                old = read_dataset(local, verify=True) if local.exists() else None
            except DatasetError:
                old = None
            if old is not None and old.metadata.get("sha256") == card_sha:
                result.difference = first_difference(old, new) or "the arrays are equal (a checksum bug)"
            else:
                result.difference = (f"no local copy with the card's sha256 in {root} to compare arrays with "
                                     f"(collect it there, then run reproduce again)")
        if keep is not None:
            dest = Path(keep)
            dest.mkdir(parents=True, exist_ok=True)
            shutil.move(str(made), dest / f"{entry['task']}-{entry['quality']}.hdf5")
    return result
