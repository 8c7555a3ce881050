"""Launching many runs: the cartesian product of algorithms x streams x seeds x sweep values,
checked before anything is written (`check_configs`), then run one after another locally (the
default, no Ray needed) or spread over a Ray cluster (one Ray task per run)."""

from __future__ import annotations

import dataclasses
import itertools
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from corl_bench.harness.runner import RunConfig, read_run_config, run


def parse_sweep(items: Sequence[str]) -> list[dict[str, str]]:
    """`["xi=0.01,0.1", "upsilon=2,10"]` -> every combination as a dict of overrides."""
    axes: list[tuple[str, list[str]]] = []
    for item in items:
        if "=" not in item:
            raise ValueError(f"--sweep {item!r}: expected key=v1,v2,...")
        key, values = item.split("=", 1)
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not vals:
            raise ValueError(f"--sweep {item!r} has no values")
        axes.append((key.strip(), vals))
    if not axes:
        return [{}]
    return [dict(zip([k for k, _ in axes], combo)) for combo in itertools.product(*[v for _, v in axes])]


def expand(base: RunConfig, algos: Sequence[str], streams: Sequence[str], seeds: Sequence[int],
           sweep: Sequence[str] = (), tag: str | None = None) -> list[RunConfig]:
    """One `RunConfig` per (algo, stream, sweep point, seed); sweep points (and a `tag`, e.g. for
    another budget) get their own directory: <stream>/<algo>/<tag>-<sweep point>/<preset>-seed<k>."""
    configs = []
    for algo, stream, point in itertools.product(algos, streams, parse_sweep(sweep)):
        folder = "-".join([*([tag] if tag else []), *(f"{k}{v}" for k, v in point.items())])
        for seed in seeds:
            overrides = tuple(base.overrides) + tuple(f"{k}={v}" for k, v in point.items())
            cfg = dataclasses.replace(base, algo=algo, stream=stream, seed=seed, overrides=overrides)
            if folder:
                cfg = dataclasses.replace(cfg, name=f"{cfg.stream_dir()}/{algo}/{folder}/{base.preset}-seed{seed}")
            configs.append(cfg)
    return configs


def unique_configs(configs: Sequence[RunConfig]) -> list[RunConfig]:
    """`configs` without repeats of a run directory (e.g. `--seeds 1,1`): one directory, one run."""
    seen: dict[Path, RunConfig] = {}
    for c in configs:
        seen.setdefault(c.run_dir(), c)
    return list(seen.values())


@dataclasses.dataclass(frozen=True)
class MissingData:
    """A dataset a run needs that is not usable: absent (`problem` None) or unreadable (why)."""

    task: str
    quality: str
    path: Path
    problem: str | None = None


def needed_datasets(configs: Sequence[RunConfig]) -> dict[Path, tuple[str, str]]:
    """The dataset files the runs of `configs` read, in stream order, each once: path -> (task, quality)."""
    from corl_bench.data.cache import dataset_path
    from corl_bench.harness.runner import build_stream

    needed: dict[Path, tuple[str, str]] = {}
    for cfg in configs:
        for e in build_stream(cfg):
            needed.setdefault(dataset_path(e.name, e.quality, cfg.datasets_root()), (e.name, e.quality))
    return needed


def check_configs(configs: Sequence[RunConfig]) -> list[MissingData]:
    """Check every config before anything is written: algorithm (and that it loads), its preset,
    every `--set` override, the protocol budget, the stream; returns the datasets that are
    missing or unreadable (their headers read, not their data), in stream order, each once.
    Bad input raises the error the run would raise (UnknownNameError, ValueError, ImportError)."""
    from corl_bench.algorithms import get_algorithm
    from corl_bench.data.format import DatasetError, read_metadata
    from corl_bench.harness.runner import algorithm_config
    from corl_bench.metrics import FT_P0

    for cfg in configs:
        if cfg.ft_p0 not in FT_P0:
            raise ValueError(f"ft_p0 must be one of {', '.join(FT_P0)}; got {cfg.ft_p0!r}")
        spec = get_algorithm(cfg.algo)
        spec.load()
        protocol = cfg.protocol()
        if protocol.steps_per_task < 1:
            raise ValueError(f"steps per task must be >= 1; got {protocol.steps_per_task}")
        if protocol.eval_episodes < 1:
            raise ValueError(f"evaluation episodes must be >= 1; got {protocol.eval_episodes}")
        algorithm_config(spec, cfg.preset, cfg.overrides, protocol.steps_per_task)
        diff = stored_run_differs(cfg)
        if diff:
            raise ValueError(f"{cfg.run_dir()} already holds a run with other settings ({'; '.join(diff)}): "
                             "give --out another directory, or delete that one to run again")
    out = []
    for path, (task, quality) in needed_datasets(configs).items():
        if not path.exists():
            out.append(MissingData(task, quality, path))
            continue
        try:
            read_metadata(path)
        except DatasetError as exc:
            out.append(MissingData(task, quality, path, " ".join(str(exc).split())))
    return out


def stored_run_differs(cfg: RunConfig) -> list[str]:
    """How the run already in `cfg`'s directory differs from `cfg` (empty: none there, or the same
    run). The directory's name does not carry the budget, so without this check a finished run of
    another budget would be taken for this one and skipped."""
    d = cfg.run_dir()
    if not (d / "config.json").exists():
        return []
    try:
        stored = read_run_config(d)
    except (OSError, ValueError, KeyError, TypeError):
        return []  # unreadable: the runner's own checks report it
    def value(c: RunConfig, k: str) -> object:
        v = getattr(c, k)
        return (v or "small") if k == "data_version" else v  # None is the default version, small

    diff = [f"{k} {value(stored, k)!r}, asked {value(cfg, k)!r}"
            for k in ("algo", "stream", "seed", "preset", "quality", "ft_p0", "data_version", "obs_noise")
            if value(stored, k) != value(cfg, k)]
    if tuple(stored.overrides) != tuple(cfg.overrides):
        diff.append(f"overrides {list(stored.overrides)}, asked {list(cfg.overrides)}")
    ps, pc = stored.protocol(), cfg.protocol()
    diff += [f"{k} {getattr(ps, k)}, asked {getattr(pc, k)}"
             for k in ("steps_per_task", "eval_episodes", "evals_per_task") if getattr(ps, k) != getattr(pc, k)]
    return diff


def collect_commands(missing: Sequence[MissingData], root: str | None = None,
                     data_version: str | None = None) -> list[str]:
    """The fewest `corl-collect` commands that make every dataset of `missing`: `--stream NAME` when
    they are exactly a named stream's datasets, else one `--env a,b,...` per quality; a named data
    version is named (`--data-version`), not its directory."""
    from corl_bench.streams import NAMED_STREAMS

    wanted = {(m.task, m.quality) for m in missing}
    where = f" --data-version {data_version}" if data_version is not None else \
        (f" --out {root}" if root is not None else "")
    extra = where + (" --force" if any(m.problem for m in missing) else "")
    qualities = {m.quality for m in missing}
    for name, (tasks, quality, _setting, _desc) in NAMED_STREAMS.items():
        if len(qualities) == 1 and {t for t, _ in wanted} == set(tasks):
            q = qualities.pop()
            return [f"corl-collect --stream {name}{'' if q == quality else f' --quality {q}'}{extra}"]
    by_quality: dict[str, list[str]] = {}
    for m in missing:
        by_quality.setdefault(m.quality, []).append(m.task)
    return [f"corl-collect --env {','.join(dict.fromkeys(tasks))} --quality {q}{extra}"
            for q, tasks in by_quality.items()]


#: Seconds between two looks at the `--jobs` runs' progress files.
JOBS_POLL_S = 2.0


class RunProcessDied(RuntimeError):
    """A run's process ended without an answer (killed, e.g. by the out-of-memory killer)."""


def launch(configs: Sequence[RunConfig], launcher: str = "local", progress: bool = True,
           skip_done: bool = True, jobs: int = 1, on_done: Callable[[Path], None] | None = None) -> list[Path]:
    """Run every config (a repeated run directory once); returns their run directories. Finished
    runs are skipped; killed ones resume. `on_done(run_dir)` is called as each run finishes (so a
    later failure loses nothing already done). Locally, `jobs` > 1 runs that many at once, each in
    a fresh process of its own (one core each: their environments are stepped in-process; a process
    is not reused, since memory a run's environments leave behind is not returned). A process that
    dies raises `RunProcessDied`; the finished runs are kept. With Ray each run is
    one task of one CPU, run in this process's working directory with its `CORL_BENCH_HOME` (the
    paths must be on a filesystem every node sees); a local Ray instance is started unless one is
    already initialized."""
    configs = unique_configs(configs)
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    done = on_done or (lambda _d: None)
    if launcher == "local" and (jobs == 1 or len(configs) == 1):
        out = []
        for c in configs:
            out.append(_run_or_resume(c, progress, skip_done))
            done(out[-1])
        return out
    if launcher == "local":
        import multiprocessing as mp
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from concurrent.futures.process import BrokenProcessPool

        from corl_bench.harness.progress import STATUS_ENV, JobsProgress

        # each worker keeps its run's progress.json current; this process shows them all
        env = {**_worker_env(), "CORL_BENCH_ENV_WORKERS": "0", STATUS_ENV: "1" if progress else None}
        fresh = {"max_tasks_per_child": 1} if sys.version_info >= (3, 11) else {}  # 3.10 reuses workers
        n = min(jobs, len(configs))
        with ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"), **fresh) as pool:
            futures = [pool.submit(_run_in, c, skip_done, os.getcwd(), env) for c in configs]
            if progress:
                print(f"{len(configs)} runs, {n} at once", flush=True)
            watch = JobsProgress([c.run_dir() for c in configs], disable=not progress)
            try:
                pending, k = set(futures), 0
                while pending:
                    finished, pending = wait(pending, timeout=JOBS_POLL_S, return_when=FIRST_COMPLETED)
                    for f in finished:
                        k += 1
                        d = Path(f.result())
                        watch.done(d)
                        done(d)
                        if progress:
                            print(f"  [{k}/{len(configs)}] done: {d}", flush=True)
                    watch.poll()
            except BrokenProcessPool as exc:
                raise RunProcessDied(
                    "a run's process ended abruptly (killed; out of memory is the usual cause: each run "
                    "holds its evaluation environments, several GB for a 10-task stream, so run fewer "
                    "--jobs); finished runs are kept, and the same command resumes the others") from exc
            finally:
                watch.close()
            return [Path(f.result()) for f in futures]
    if launcher == "ray":
        try:
            import ray
        except ImportError as exc:
            raise ImportError('the Ray launcher needs Ray: pip install "corl-bench[ray]" '
                              "(or use --launcher local)") from exc
        if not ray.is_initialized():
            ray.init(ignore_reinit_error=True)
        remote = ray.remote(num_cpus=1)(_run_in)
        env = _worker_env()
        refs = [remote.remote(c, skip_done, os.getcwd(), env) for c in configs]
        paths = [Path(p) for p in ray.get(refs)]
        for d in paths:
            done(d)
        return paths
    raise ValueError(f"unknown launcher {launcher!r}: use local or ray")


def _worker_env() -> dict[str, str | None]:
    """The settings a run in another process (local pool or Ray worker) takes from this one."""
    # the W&B settings --wandb-* put in the environment (never a credential: a node has its own login)
    keys = ("CORL_BENCH_HOME", "CORL_BENCH_THREADS", "WANDB_MODE", "WANDB_PROJECT", "WANDB_ENTITY",
            "WANDB_RUN_GROUP", "WANDB_TAGS")
    return {k: os.environ.get(k) for k in keys}


def _run_in(cfg: RunConfig, skip_done: bool, cwd: str, env: dict[str, str | None]) -> str:
    """A Ray task: `_run_or_resume` in the driver's working directory and cache (a Ray worker
    starts elsewhere and with the environment Ray itself was started with)."""
    if os.path.isdir(cwd):
        os.chdir(cwd)
    _watch_parent()
    for k, v in env.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    return str(_run_or_resume(cfg, False, skip_done))


def _watch_parent(every_s: float = 5.0) -> None:
    """In a `--jobs` worker: a daemon thread that notices when the corl-run that started this
    process is gone (killed with -9, say: the worker is re-parented) and asks the run to stop at
    its next checkpoint, saying so in one line. Nothing is lost: the run resumes from there."""
    import threading

    from corl_bench.harness.runner import STOP_AT_CHECKPOINT

    parent = os.getppid()

    def watch() -> None:
        while not STOP_AT_CHECKPOINT.wait(every_s):
            if os.getppid() != parent:
                print(f"corl-run worker {os.getpid()}: the corl-run that launched it (pid {parent}) is gone; "
                      "stopping at the next checkpoint", file=sys.stderr, flush=True)
                STOP_AT_CHECKPOINT.set()

    threading.Thread(target=watch, name="corl-parent-watch", daemon=True).start()


def _run_or_resume(cfg: RunConfig, progress: bool, skip_done: bool) -> Path:
    from corl_bench.harness.checkpoint import CheckpointStore
    from corl_bench.harness.runner import resume

    d = cfg.run_dir()
    if skip_done and (d / "summary.json").exists() and (d / "metrics.json").exists():
        return d
    if CheckpointStore(d / "checkpoints").exists():
        return resume(d, progress=progress)
    return run(cfg, progress=progress)

