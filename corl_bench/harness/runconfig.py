"""What defines a run, and the checks made before any work: the `Protocol` (the budget and the
evaluation clock every algorithm shares), the `RunConfig` (one algorithm, one stream, one seed),
the stream and algorithm config a run builds, and its refusals (data sizes, devices, trackers),
each one line naming the fix."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from corl_bench.algorithms import AlgorithmSpec
from corl_bench.config import apply_overrides, doc_field
from corl_bench.data.errors import DatasetError
from corl_bench.naming import UnknownNameError
from corl_bench.streams import Stream, make_stream

#: Gradient steps per task of the `cpu` protocol, the same for every algorithm: what CoD's `cpu`
#: preset trains in about 2.5 minutes per task on one core (docs/cod.md, "Calibration").
CPU_STEPS_PER_TASK = 3000
#: The largest batch a config may ask for: beyond it a step would exhaust a workstation's memory.
MAX_BATCH = 65_536
#: Gradient steps per task of the `paper` protocol (and of algorithm-only presets such as cod's `authors`).
PAPER_STEPS_PER_TASK = 250_000


@dataclass(frozen=True)
class Protocol:
    """Budget, evaluation and checkpoint schedule: the part of a run that is the same for every algorithm."""

    steps_per_task: int = doc_field(CPU_STEPS_PER_TASK, "gradient steps per task, for every algorithm")
    eval_episodes: int = doc_field(20, "evaluation episodes per task at each evaluation")
    evals_per_task: int = doc_field(2, "evaluations during each task's training (curves); the last is the task end")
    checkpoint_every: int = doc_field(0, "steps between periodic checkpoints (0: half a task)")
    log_every: int = doc_field(100, "steps between JSON-lines log records")


PROTOCOLS: dict[str, Protocol] = {
    "smoke": Protocol(steps_per_task=20, eval_episodes=2, evals_per_task=1, log_every=10),
    # one evaluation per task (at its end): on 2 cores evaluation otherwise dominates a cw10 run;
    # 20 episodes per task make a cell a multiple of 0.05, not of 0.2
    "cpu": Protocol(steps_per_task=CPU_STEPS_PER_TASK, eval_episodes=20, evals_per_task=1, log_every=100),
    "paper": Protocol(steps_per_task=PAPER_STEPS_PER_TASK, eval_episodes=30, evals_per_task=10, log_every=1000),
}


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines one run (one algorithm, one stream, one seed)."""

    algo: str = doc_field("", "registered algorithm name (corl-run --list); required: the core has no default")
    stream: str = doc_field("cw10", "named stream, one task name, or comma-separated task names")
    seed: int = doc_field(0, "run seed: model init, batches, evaluation episodes")
    preset: str = doc_field("cpu", "smoke | cpu | paper: the algorithm's and the protocol's preset")
    overrides: tuple[str, ...] = doc_field((), "algorithm config overrides key=value")
    quality: str | None = doc_field(None, "dataset quality for every task (default: the stream's)")
    steps_per_task: int | None = doc_field(None, "gradient steps per task (default: the protocol preset's)")
    eval_episodes: int | None = doc_field(None, "evaluation episodes per task (default: the protocol preset's)")
    evals_per_task: int | None = doc_field(None, "evaluations per task for the curves (default: protocol preset)")
    checkpoint_every: int | None = doc_field(None, "steps between periodic checkpoints")
    ft_p0: str = doc_field("measured", "p_0(start) in the paper's FT: measured, or zero (t-DGR's convention)")
    device: str = doc_field("cpu", "torch device: cpu, cuda, cuda:1, ...")
    data_root: str | None = doc_field(None, "dataset directory (default: $CORL_BENCH_HOME/datasets)")
    data_version: str | None = doc_field(None, "named data version (small, paper; corl_bench.data.versions): "
                                               "its datasets directory, recorded with the run")
    obs_noise: str | None = doc_field(None, "ETA:RHO: train on observations perturbed as o + clip(eta N(0, I), "
                                            "-rho, rho) (the paper's noisy-data test; evaluation stays clean)")
    mixed_data: bool = doc_field(False, "train on a stream whose datasets differ in size, or from the data "
                                        "version's size (refused otherwise; the report labels such runs)")
    out: str = doc_field("runs", "directory under which the run directory is created")
    name: str | None = doc_field(None, "run directory name (default: <stream>/<algo>/<preset>-seed<seed>)")
    tensorboard: bool = doc_field(False, "also write TensorBoard scalars (needs the tensorboard package)")
    wandb: bool = doc_field(False, "also log to Weights & Biases (needs wandb; online when the user's W&B environment "
                                   "says so, offline otherwise: `wandb sync` later)")
    stop_after_steps: int | None = doc_field(None, "testing aid: stop (as if killed) after this many global steps")
    experiment: dict[str, str] | None = dataclasses.field(  # recorded, not part of the run's identity
        default=None, compare=False, metadata={"doc": "the experiment file (path, sha256, text) of corl-run --config"})

    def datasets_root(self) -> str | None:
        """The datasets directory: the data version's, `data_root`, or None (the default cache)."""
        from corl_bench.data.versions import version_root

        return version_root(self.data_version, self.data_root)

    def stream_dir(self) -> str:
        """The stream's folder name: task names joined by '+', and `@<version>` for data other than
        the default `small` version (so that runs on two data versions never share a directory)."""
        v = self.data_version
        return self.stream.replace(",", "+") + (f"@{v}" if v not in (None, "small") else "")

    def run_dir(self) -> Path:
        name = self.name or f"{self.stream_dir()}/{self.algo}/{self.preset}-seed{self.seed}"
        return Path(self.out) / name

    def protocol(self) -> Protocol:
        """The protocol preset of the same name; an algorithm-only preset (e.g. cod's `authors`)
        is evaluated with the `paper` protocol."""
        p = PROTOCOLS.get(self.preset, PROTOCOLS["paper"])
        changes = {k: getattr(self, k) for k in ("steps_per_task", "eval_episodes", "evals_per_task",
                                                 "checkpoint_every")
                   if getattr(self, k) is not None}
        return dataclasses.replace(p, **changes)


def parse_obs_noise(text: str) -> tuple[float, float]:
    """'ETA:RHO' as (eta, rho), both finite and > 0; ValueError naming --obs-noise otherwise."""
    try:
        eta, rho = (float(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"--obs-noise {text!r}: give ETA:RHO, e.g. 0.1:0.5") from None
    if not (0 < eta < 1e3 and 0 < rho < 1e3):
        raise ValueError(f"--obs-noise {text!r}: ETA and RHO must be positive (and below 1000)")
    return eta, rho


def build_stream(cfg: RunConfig) -> Stream:
    """The run's stream: a named one, one task, or a comma-separated list of tasks; with `obs_noise`
    each position's data is perturbed by a generator seeded from (run seed, position)."""
    stream = make_stream(cfg.stream, quality=cfg.quality, root=cfg.datasets_root())
    if cfg.obs_noise is not None:
        eta, rho = parse_obs_noise(cfg.obs_noise)
        for e in stream:
            e.noise = (eta, rho, int(np.random.SeedSequence([cfg.seed, e.index]).generate_state(1)[0]))
    return stream


def check_data_sizes(train_data: Sequence[dict[str, Any]], data_version: str | None) -> None:
    """DatasetError (one line, before anything is written) when a stream's datasets differ in
    episodes from one another, or from the size its data version collects: a cw10 of 5- and
    20-episode tasks is no cw10 of either, and would be reported as plain cw10. A data version's
    own per-task sizes (the paper's 999 episodes for Ant-dir goal 19 beside 1,000) are no mix."""
    from corl_bench.collect.collector import default_episodes
    from corl_bench.data.versions import get_data_version
    from corl_bench.tasks import get_task

    def fix(d: dict[str, Any], n: int) -> str:
        v = f" --data-version {data_version}" if data_version else ""
        return f"corl-collect --env {d['task']} --quality {d['quality']} --episodes {n}{v} --force"

    if data_version is not None:
        ver = get_data_version(data_version)
        off = []
        for d in train_data:
            want = ver.episodes if ver.episodes is not None else default_episodes(get_task(d["task"]), d["quality"])
            if d["episodes"] != want:
                off.append((d, want))
        if off:
            d, want = off[0]
            names = ", ".join(f"{x['task']}/{x['quality']} ({x['episodes']:,})" for x, _ in off[:4])
            raise DatasetError(f"the {data_version} data version has {want:,} episodes per {d['quality']} dataset; "
                               f"{names}{' ...' if len(off) > 4 else ''} differ: re-collect with {fix(d, want)} "
                               "(each), or pass --mixed-data to train on them as they are")
        return
    sizes = {d["episodes"] for d in train_data}
    if len(sizes) > 1:
        common = max(sizes, key=lambda n: sum(d["episodes"] == n for d in train_data))
        off = [d for d in train_data if d["episodes"] != common]
        names = ", ".join(f"{x['task']} ({x['episodes']:,})" for x in off[:4])
        raise DatasetError(f"the stream's datasets differ in size: {names}{' ...' if len(off) > 4 else ''} against "
                           f"{common:,} episodes for the others; re-collect them at one size ({fix(off[0], common)}) "
                           "or pass --mixed-data to train on them as they are (the report labels such runs)")


def algorithm_config(spec: AlgorithmSpec, preset: str, overrides: Sequence[str], steps_per_task: int) -> Any:
    """The algorithm's config for a harness run: its preset, the variant's and the user's
    `key=value` overrides (a bad value names its option and field), and the protocol's
    `steps_per_task` (an algorithm preset never decides a run's budget)."""
    config = spec.make_config(preset)
    types = {f.name: f.type for f in dataclasses.fields(config)}
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if key == "steps_per_task":
            raise ValueError(f"--set {item}: the protocol owns the budget; use --steps-per-task N instead")
        try:
            config = apply_overrides(config, [item])
        except UnknownNameError:
            raise
        except (ValueError, TypeError) as exc:
            kind = types.get(key)
            kind = getattr(kind, "__name__", kind)
            raise ValueError(f"--set {item}: field {key!r} of {type(config).__name__} takes {kind}: {exc}") from None
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if f.name.endswith("batch_size") and isinstance(v, int) and not 1 <= v <= MAX_BATCH:
            raise ValueError(f"{f.name} {v:,}: a batch holds 1 to {MAX_BATCH:,} samples (--set {f.name}=...)")
    if "steps_per_task" in types:
        config = dataclasses.replace(config, steps_per_task=steps_per_task)
    return config


def check_device(device: str) -> None:
    """ValueError (one line, before anything is written) for a device this torch cannot use."""
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ValueError(f"--device {device!r} is not a torch device (cpu, cuda, cuda:1, ...)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: this torch ({torch.__version__}) sees no CUDA GPU; install a CUDA "
                             "build of torch on a machine with one, or use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) here")
    elif dev.type != "cpu":
        raise ValueError(f"--device {device}: corl-bench runs on cpu or cuda")


def tracker_names(cfg: RunConfig) -> tuple[str, ...]:
    """The experiment trackers a run logs to besides log.jsonl (`corl_bench.harness.tracking`)."""
    return tuple(n for n, on in (("tensorboard", cfg.tensorboard), ("wandb", cfg.wandb)) if on)


def check_trackers(cfg: RunConfig) -> None:
    """ImportError naming the extra when a tracker is asked for but not installed."""
    from corl_bench.harness.tracking import check_tracker

    for name in tracker_names(cfg):
        check_tracker(name)
