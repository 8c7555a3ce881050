"""The Python API of the harness: what `corl-run` does, callable from a notebook or a script.

`run_experiment` takes what the command line takes (algorithms, stream, preset, seeds, `--set`
overrides, sweeps, the protocol's budget, a data version), checks every input before anything is
written, runs each configuration through the same launcher, and returns the runs read back with
their metrics (`corl_bench.results.RunResult`). `leaderboard` turns such runs into the markdown
table `corl-report` prints. The objects are the command line's own: `RunConfig`, `Protocol`,
`run`, `resume`, `read_run`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from corl_bench.harness.runner import RunConfig, check_device

__all__ = ["MissingDatasetsError", "leaderboard", "plan", "run_experiment"]


class MissingDatasetsError(FileNotFoundError):
    """Datasets the experiment needs are not in the cache; the message has the command that makes them."""


def _overrides(overrides: Mapping[str, Any] | Sequence[str] | None) -> tuple[str, ...]:
    """`{"lr": 1e-3}` or `["lr=1e-3"]` as the command line's `key=value` strings."""
    if overrides is None:
        return ()
    if isinstance(overrides, Mapping):
        return tuple(f"{k}={v}" for k, v in overrides.items())
    return tuple(str(o) for o in overrides)


def _sweep(sweep: Mapping[str, Iterable[Any]] | Sequence[str] | None) -> list[str]:
    if sweep is None:
        return []
    if isinstance(sweep, Mapping):
        return [f"{k}={','.join(str(v) for v in vals)}" for k, vals in sweep.items()]
    return [str(s) for s in sweep]


def plan(algo: str | Sequence[str], stream: str = "cw10", *, seeds: Iterable[int] = (0,), preset: str = "cpu",
         overrides: Mapping[str, Any] | Sequence[str] | None = None,
         sweep: Mapping[str, Iterable[Any]] | Sequence[str] | None = None, tag: str | None = None,
         **run_fields: Any) -> list[RunConfig]:
    """The `RunConfig`s of an experiment, checked (unknown names, bad values and missing datasets
    raise before anything is written); `run_fields` are any other `RunConfig` fields
    (`steps_per_task`, `eval_episodes`, `data_version`, `data_root`, `out`, `device`, ...)."""
    from corl_bench.harness.cli import parse_seeds
    from corl_bench.harness.launch import check_configs, collect_commands, expand, unique_configs

    unknown = sorted(set(run_fields) - {f.name for f in dataclasses.fields(RunConfig)})
    if unknown:
        raise TypeError(f"unknown RunConfig field(s) {unknown}; see corl_bench.RunConfig")
    algos = [algo] if isinstance(algo, str) else list(algo)
    base = RunConfig(preset=preset, overrides=_overrides(overrides), **run_fields)
    check_device(base.device)
    configs = unique_configs(expand(base, algos, [stream], parse_seeds(",".join(str(s) for s in seeds)),
                                    _sweep(sweep), tag=tag))
    missing = check_configs(configs)
    if missing:
        cmds = "; ".join(collect_commands(missing, base.datasets_root(), base.data_version))
        names = ", ".join(f"{m.task}/{m.quality}" for m in missing)
        raise MissingDatasetsError(f"{len(missing)} dataset(s) missing ({names}); make them with: {cmds}")
    return configs


def run_experiment(algo: str | Sequence[str], stream: str = "cw10", *, seeds: Iterable[int] = (0,),
                   preset: str = "cpu", overrides: Mapping[str, Any] | Sequence[str] | None = None,
                   sweep: Mapping[str, Iterable[Any]] | Sequence[str] | None = None, tag: str | None = None,
                   jobs: int = 1, launcher: str = "local", progress: bool = True, **run_fields: Any) -> list[Any]:
    """Run an experiment as `corl-run` would and return its runs (`RunResult`: `.matrix`, `.metrics`,
    `.config`, `.curves`), one per (algorithm, sweep point, seed). Finished runs are read back, not
    retrained; killed ones resume. Example::

        runs = corl_bench.run_experiment("finetune", "push-v3,window-close-v3", seeds=[0, 1],
                                         preset="smoke", overrides={"lr": 1e-3})
        [r.metrics["performance"] for r in runs]
    """
    from corl_bench.harness.launch import launch
    from corl_bench.results import read_run

    configs = plan(algo, stream, seeds=seeds, preset=preset, overrides=overrides, sweep=sweep, tag=tag, **run_fields)
    return [read_run(d) for d in launch(configs, launcher, progress=progress, jobs=jobs)]


def leaderboard(runs: Sequence[Any], confidence: float = 0.9, decimals: int = 2) -> str:
    """The markdown leaderboard of `runs` (what `corl-report` prints for their directories)."""
    from corl_bench.results import leaderboard_markdown
    from corl_bench.results.cli import report_of_runs

    rep = report_of_runs(list(runs), confidence=confidence)
    return leaderboard_markdown(rep.groups, rep.aggs, decimals, confidence=confidence, method=rep.ci_method)
