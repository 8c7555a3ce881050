"""The Python API of the harness: what `corl-run` does, callable from a notebook or a script.

`run_experiment` takes what the command line takes (algorithms, stream, preset, seeds, `--set`
overrides, sweeps, the protocol's budget, a data version), checks every input before anything is
written, runs each configuration through the same launcher, and returns the runs read back with
their metrics (`corl_bench.results.RunResult`). `leaderboard` turns such runs into the markdown
table `corl-report` prints. The objects are the command line's own: `RunConfig`, `Protocol`,
`run`, `resume`, `read_run`.

Every path argument takes a str or a `pathlib.Path`; `seeds` takes an int or a list of ints; an
error names the argument that was wrong (`overrides`, `out=`), not the command line's flag.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from corl_bench.harness.runner import RunConfig, check_device

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["MissingDatasetsError", "leaderboard", "markdown_leaderboard", "plan", "run_experiment"]

#: The command line's flags in messages of the code it shares with the API, and the API's names for them.
_FLAG_NAMES = (
    (re.compile(r"give --out another directory"), "pass another out="),
    (re.compile(r"\(--set ([\w.]+)=\.\.\.\)"), r"(overrides={'\1': ...})"),
    (re.compile(r"--set ([\w.]+)=([^\s:]*)"), r"overrides {'\1': '\2'}"),
    (re.compile(r"--set "), "overrides "),
    (re.compile(r"use --steps-per-task N instead"), "pass steps_per_task=N instead"),
    (re.compile(r"--(out|device|sweep|obs-noise|steps-per-task|eval-episodes|data-version|seeds|preset)\b"),
     lambda m: m.group(1).replace("-", "_") + "="),
)


def api_message(text: str) -> str:
    """A message of the shared checks with the command line's flags (`--set lr=x`, `give --out
    another directory`) said in the API's argument names (`overrides {'lr': 'x'}`, `out=`)."""
    for pattern, repl in _FLAG_NAMES:
        text = pattern.sub(repl, text)
    return text


def _api_error(exc: Exception) -> Exception:
    """`exc` again with `api_message` wording (the same type, chained to the original); `exc` itself
    when its type cannot be rebuilt from a message."""
    msg = str(exc)
    new = api_message(msg)
    if new == msg:
        return exc
    try:
        out = type(exc)(new)
    except Exception:  # an exception type whose constructor takes more than a message
        return exc
    return out


def _seeds(seeds: int | Iterable[int]) -> list[int]:
    """`seeds` (an int, or an iterable of ints) as a list, checked: each an int in [0, 2^31), each once."""
    from corl_bench.harness.cli import MAX_SEEDS

    if isinstance(seeds, bool) or isinstance(seeds, (str, bytes)):
        raise TypeError(f"seeds takes an int or a list of ints (e.g. seeds=0 or seeds=[0, 1, 2]); got {seeds!r}")
    if isinstance(seeds, int):
        seeds = [seeds]
    try:
        out = list(seeds)
    except TypeError:
        raise TypeError(f"seeds takes an int or a list of ints (e.g. seeds=0 or seeds=[0, 1, 2]); "
                        f"got {type(seeds).__name__} {seeds!r}") from None
    bad = [s for s in out if isinstance(s, bool) or not isinstance(s, int)]
    if bad:
        raise TypeError(f"seeds takes ints; got {bad[0]!r} ({type(bad[0]).__name__}) in {out!r}")
    if not out:
        raise ValueError("seeds is empty: give at least one seed, e.g. seeds=0")
    wrong = [s for s in out if not 0 <= s < 2**31]
    if wrong:
        raise ValueError(f"seeds must lie in [0, 2^31); got {wrong[0]}")
    if len(set(out)) != len(out):
        raise ValueError(f"seeds lists a seed more than once: {out!r}")
    if len(out) > MAX_SEEDS:
        raise ValueError(f"seeds holds {len(out):,} seeds, more than the {MAX_SEEDS:,} one experiment runs")
    return out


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


def plan(algo: str | Sequence[str], stream: str = "cw10", *, seeds: int | Iterable[int] = 0, preset: str = "cpu",
         overrides: Mapping[str, Any] | Sequence[str] | None = None,
         sweep: Mapping[str, Iterable[Any]] | Sequence[str] | None = None, tag: str | None = None,
         **run_fields: Any) -> list[RunConfig]:
    """The `RunConfig`s of an experiment, checked (unknown names, bad values and missing datasets
    raise before anything is written); `run_fields` are any other `RunConfig` fields
    (`steps_per_task`, `eval_episodes`, `data_version`, `data_root`, `out`, `device`, ...); a path
    field takes a str or a Path."""
    from corl_bench.harness.cli import parse_seeds
    from corl_bench.harness.launch import check_configs, collect_commands, expand, unique_configs

    unknown = sorted(set(run_fields) - {f.name for f in dataclasses.fields(RunConfig)})
    if unknown:
        raise TypeError(f"unknown RunConfig field(s) {unknown}; see corl_bench.RunConfig")
    algos = [algo] if isinstance(algo, str) else list(algo)
    seed_list = _seeds(seeds)
    run_fields = {k: os.fspath(v) if isinstance(v, os.PathLike) else v for k, v in run_fields.items()}
    try:
        base = RunConfig(preset=preset, overrides=_overrides(overrides), **run_fields)
        check_device(base.device)
        configs = unique_configs(expand(base, algos, [stream], parse_seeds(",".join(str(s) for s in seed_list)),
                                        _sweep(sweep), tag=tag))
        missing = check_configs(configs)
    except (ValueError, TypeError, KeyError) as exc:
        new = _api_error(exc)
        if new is exc:
            raise
        raise new from exc
    if missing:
        cmds = "; ".join(collect_commands(missing, base.datasets_root(), base.data_version))
        names = ", ".join(f"{m.task}/{m.quality}" for m in missing)
        raise MissingDatasetsError(f"{len(missing)} dataset(s) missing ({names}); make them with: {cmds}")
    return configs


def run_experiment(algo: str | Sequence[str], stream: str = "cw10", *, seeds: int | Iterable[int] = 0,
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


def _report(runs: Any, confidence: float, ci: str, reference: Any) -> Any:
    """corl-report's `Report` of `runs`: RunResults, or a path (str or Path) or paths of run directories
    or folders of them (reference runs found as corl-report finds them)."""
    from corl_bench.results import RunResult
    from corl_bench.results.cli import build_parser, build_report, report_of_runs
    from corl_bench.results.store import RunFormatError

    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1); got {confidence!r}")
    if isinstance(runs, (str, os.PathLike)):
        runs = [runs]
    runs = list(runs)
    if not runs:
        raise ValueError("runs is empty: give RunResults (e.g. from run_experiment) or run directories")
    if all(isinstance(r, RunResult) for r in runs):
        if reference is not None:
            raise ValueError("reference takes effect with run directories; with RunResults, read the reference "
                             "runs yourself and pass their directories as runs")
        return report_of_runs(runs, confidence=confidence, ci=ci)
    if any(isinstance(r, RunResult) for r in runs):
        raise TypeError("runs mixes RunResults and paths: give one kind")
    args = build_parser().parse_args([os.fspath(p) for p in runs] + ["--confidence", str(confidence), "--ci", ci])
    if reference is not None:
        refs = [reference] if isinstance(reference, (str, os.PathLike)) else list(reference)
        args.reference = [os.fspath(p) for p in refs]
    try:
        return build_report(args)
    except RunFormatError as exc:
        new = _api_error(exc)
        if new is exc:
            raise
        raise new from exc


def leaderboard(runs: Any, confidence: float = 0.9, *, ci: str = "t",
                reference: str | os.PathLike[str] | Sequence[str | os.PathLike[str]] | None = None) -> pd.DataFrame:
    """The leaderboard of `runs` (RunResults, or run directories / folders of them as str or Path) as
    a pandas DataFrame: one row per (stream, algorithm setting) in the page's order (headline stream
    first, best first), the protocol, then per metric its mean, std and interval bounds (the CSV's
    columns); `.attrs["legend"]` says what the numbers are. `markdown_leaderboard` gives corl-report's
    markdown, `df.to_markdown()` a plain table (with `tabulate` installed)."""
    import pandas as pd

    from corl_bench.results.aggregate import CSV_METRICS
    from corl_bench.results.tables import legend, stream_table_data

    rep = _report(runs, confidence, ci, reference)
    rows = []
    for t in stream_table_data(rep.groups, rep.aggs, rep.show_cw, headline_first=True):
        for rank, i in enumerate(t.members):
            g = rep.groups[i]
            row: dict[str, Any] = {
                "stream": g.stream, "algorithm": g.label, "algo": g.algo, "rank": rank + 1, "preset": g.preset,
                "metric_kind": g.metric_kind, "n_tasks": len(g.tasks), "n_seeds": len(g.runs), "seeds": g.seeds,
                "steps_per_task": g.steps_per_task, "eval_episodes": "/".join(map(str, g.eval_episodes)),
                "overrides": " ".join(g.overrides), "data_version": g.runs[0].data_version}
            for k in CSV_METRICS:
                a = rep.aggs[i].get(k)
                row[k] = a.mean if a is not None else float("nan")
                row[f"{k}_std"] = a.std if a is not None else float("nan")
                row[f"{k}_ci_low"] = a.ci[0] if a is not None else float("nan")
                row[f"{k}_ci_high"] = a.ci[1] if a is not None else float("nan")
            rows.append(row)
    df = pd.DataFrame(rows)
    df = df.dropna(axis=1, how="all")
    df.attrs["legend"] = legend(rep.groups, confidence, rep.show_cw, rep.ci_method)
    df.attrs["confidence"] = confidence
    return df


def markdown_leaderboard(runs: Any, confidence: float = 0.9, decimals: int = 2, *, ci: str = "t",
                         reference: str | os.PathLike[str] | Sequence[str | os.PathLike[str]] | None = None) -> str:
    """corl-report's markdown leaderboard (legend, overview, one table per stream) of `runs`, as
    `leaderboard` takes them."""
    from corl_bench.results import leaderboard_markdown

    rep = _report(runs, confidence, ci, reference)
    return leaderboard_markdown(rep.groups, rep.aggs, decimals, show_cw=rep.show_cw, confidence=confidence,
                                method=rep.ci_method)
