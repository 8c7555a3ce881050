"""`corl-report`: the command line, the report it builds, and the marked tables of the docs."""

from __future__ import annotations

import argparse
import math
import os
import re
import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from corl_bench import metrics as M
from corl_bench.cliutil import ArgumentParser, pipe_safe
from corl_bench.fsutil import atomic_write_text
from corl_bench.results.aggregate import (
    Group,
    RefKey,
    aggregate_group,
    collected_warnings,
    group_reference,
    group_runs,
    print_warnings,
    reference_aucs,
    warn,
)
from corl_bench.results.discover import REFERENCE_DIR, find_runs, split_reference_runs
from corl_bench.results.factors import factor_markdown, factor_rows, parse_factor_spec
from corl_bench.results.grid import grid_cells, grid_markdown, parse_grid
from corl_bench.results.html import leaderboard_html
from corl_bench.results.normalize import data_return_range
from corl_bench.results.paired import machine_mismatches, pair_runs, paired_markdown, same_machine_pairs
from corl_bench.results.plots import plot_curves, plot_matrix
from corl_bench.results.read import RunResult, read_run, run_metrics
from corl_bench.results.store import SUMMARY_FILE, RunFormatError
from corl_bench.results.tables import (
    leaderboard_csv,
    leaderboard_latex,
    leaderboard_markdown,
    parse_columns,
    per_task_csv,
    slug,
    stream_tables,
)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default where it has one (not for flags and options without a default)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False or action.default == []:
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="corl-report",
        description=(
            "Leaderboard and plots from corl-bench run directories. Runs are grouped by "
            "(algorithm, stream, preset, steps per task, evaluation episodes, overrides, training episodes per "
            "task; a data version other than small is part of the stream's name, e.g. cw10@paper): runs of different "
            "presets or budgets are never averaged together; each group's seeds are aggregated as the mean with a "
            "Student-t confidence interval (--ci bootstrap: percentile bootstrap; std and CI in the CSV). Success "
            "streams report P, FT (p_i(start) measured), FT paper (R[i-1][i] as the start), F and P+FT-F, and "
            "Continual World's "
            "performance, forgetting and (with reference runs) forward transfer; return streams report the "
            "final mean return."
        ),
        epilog=(
            "A run directory holds config.json and eval_matrix.parquet (curves.parquet and "
            "start_eval.parquet optional), as written by the harness. Runs below a folder named "
            f"'{REFERENCE_DIR}' directly inside a given folder are single-task reference runs (corl-run "
            "--reference puts them there) and serve for CW FT unless --reference is given. Examples: "
            "corl-report runs/ --out report/ ; corl-report results/ --out docs/leaderboard/ ; "
            "corl-report --check-docs docs/*.md (tables marked <!-- corl-report: ARGS --> ... "
            "<!-- /corl-report --> must equal what corl-report ARGS computes)"
        ),
        formatter_class=_HelpFormatter,
    )
    p.add_argument("runs", nargs="*", metavar="RUN_DIR",
                   help="run directories, or folders searched recursively for them (by config.json)")
    p.add_argument("--out", metavar="DIR", type=Path, default=None,
                   help="write leaderboard.md, leaderboard.csv, leaderboard.tex, per_task.csv and PNG plots here")
    p.add_argument("--format", choices=["markdown", "csv", "latex", "html"], default="markdown",
                   help="what is printed: the markdown leaderboard, its CSV (mean, std, CI per metric), LaTeX "
                        "tables (booktabs) or one self-contained HTML page (sortable tables, curves, matrices, "
                        "each run's command, data sha256 and machine; --out writes it as index.html)")
    p.add_argument("--columns", metavar="P,FT,F", default=None,
                   help="the LaTeX tables' metric columns, by their titles (P, FT, FT paper, F, P+FT-F, CW P, CW F, "
                        "CW FT, mean return), or all for every column and the protocol; default P,FT,F (a return "
                        "stream: mean return), which fits one column of a two-column paper")
    p.add_argument("--intervals", action="store_true",
                   help="the LaTeX tables show each mean's interval over seeds (always with --columns all)")
    p.add_argument("--aggregate", action="store_true",
                   help="instead of the leaderboard, aggregates across tasks and seeds with stratified-bootstrap "
                        "intervals at --confidence (rliable: pip install corl-bench[aggregate]): per stream and "
                        "method the IQM, mean, median and optimality gap of the per-task final performance, the "
                        "probability of improvement (the best method by IQM over the runner-up, or --improvement), "
                        "and with --out aggregates.md, aggregates.csv and per stream the figures methods_<stream>.png "
                        "(every method's P with its interval), aggregates_<stream>.png and profiles_<stream>.png")
    p.add_argument("--improvement", metavar="X,Y", action="append", default=[],
                   help="with --aggregate: the probability that method X improves on Y (labels as in the "
                        "leaderboard), on every stream that has both; repeatable")
    p.add_argument("--aggregate-reps", type=int, default=2000, help="bootstrap resamples of --aggregate")
    p.add_argument("--warnings", choices=["summary", "all"], default="summary",
                   help="all: print every warning; summary: up to 3 one per line, more as one line with their "
                        "count per kind")
    p.add_argument("--screenshot", metavar="PNG", type=Path, default=None,
                   help="also save a picture of the HTML page's top (1,400 px wide) here, taken by headless "
                        "Chromium (e.g. docs/images/leaderboard-page.png)")
    p.add_argument("--reference", metavar="DIR", action="append", default=None,
                   help="single-task reference runs (or folders of them) for Continual World's forward "
                        "transfer, matched by task, quality and steps per task; repeatable")
    p.add_argument("--ft-p0", choices=M.FT_P0, default=None,
                   help="p_0(start) in the paper's FT: measured, or zero (t-DGR's convention); default: each "
                        "run's recorded choice (measured when none)")
    p.add_argument("--decimals", type=_decimals, default=2, help="decimals in the markdown table (0-6)")
    p.add_argument("--confidence", type=float, default=0.9, help="confidence level of the intervals")
    p.add_argument("--ci", choices=M.CI_METHODS, default="t",
                   help="interval over seeds: t (Student t of the mean) or bootstrap (percentile bootstrap)")
    p.add_argument("--n-resamples", type=int, default=10_000, help="bootstrap resamples (--ci bootstrap)")
    p.add_argument("--bootstrap-seed", type=int, default=0, help="seed of the bootstrap generator")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--normalize-returns", action="store_true",
                   help="for return-metric streams (Ant-dir, Cheetah-dir), divide each task's returns by the "
                        "mean episode return of its training dataset (read from the path in config.json, "
                        "checksum verified) and report P, FT, F and P+FT-F on that scale")
    p.add_argument("--data-root", metavar="DIR", default=None,
                   help="with --normalize-returns: look for datasets under DIR/<task>/<quality>.hdf5 instead "
                        "of the paths the runs recorded")
    p.add_argument("--check-docs", metavar="MD", nargs="+", default=None,
                   help="check that the tables marked <!-- corl-report: ARGS --> in these markdown files equal "
                        "what corl-report computes (paths in ARGS relative to the current directory); "
                        "exit 1 naming the stale ones")
    p.add_argument("--update-docs", metavar="MD", nargs="+", default=None,
                   help="rewrite the marked tables of these markdown files from the runs")
    p.add_argument("--paired", metavar="A,B", default=None,
                   help="instead of the leaderboard, compare algorithm A with B seed by seed (same goals and "
                        "data within a seed): forgetting before the last task, P and success right after each "
                        "task's own training, with each seed's difference A - B and a Student-t interval at "
                        "--confidence, e.g. --paired cod,cod-norehearsal results/cw4")
    p.add_argument("--vs-paper", metavar="STREAM", default=None,
                   help="print one table of the runs on STREAM (e.g. cw10@paper) beside the CoD paper's numbers, "
                        "with a verdict per row (reproduced / within the interval / not reproduced / no paper "
                        "number; the seed count where under 3)")
    p.add_argument("--factors", metavar="STREAM:ALGO", default=None,
                   help="instead of the leaderboard, every arm and cell among the runs against ALGO's default runs on "
                        "STREAM (or, where ALGO is a group's label as the tables print it, that group's runs), "
                        "paired by seed: P, F and forgetting before the last task, each row's means and its "
                        "differences with a Student-t interval; rows on the stream's first k tasks are compared with "
                        "the base after task k-1, e.g. --factors cw10@paper:cod results/cw10@paper results/cw10, or "
                        "--factors 'cw4@paper:cod (temperature=0, re-evaluated)' results/cw4@paper")
    p.add_argument("--same-machine", action="store_true",
                   help="with --paired or --factors: pair only runs that recorded one machine class (CPU model "
                        "and vector instruction sets), leaving out, and naming, the seeds whose two runs did not")
    p.add_argument("--grid", metavar="ALGO:ROW,COL", default=None,
                   help="instead of the leaderboard, the sensitivity grid of one algorithm over two config "
                        "fields (each cell: P, forgetting before the last task and success right after each "
                        "task's training, mean over the seeds run there), e.g. "
                        "--grid cod:rehearsal_every,rehearsal_fraction results/cw4")
    return p


def grid_report(args: argparse.Namespace, root: Path | None = None) -> str:
    """The markdown of `--grid ALGO:ROW,COL` over the runs named by `args`."""
    algo, row, col = parse_grid(args.grid)
    run_dirs, _ = split_reference_runs([Path(p) if root is None or Path(p).is_absolute() else root / p
                                        for p in args.runs])
    runs = [r for d in run_dirs for r in _read_or_warn(d, "run")]
    for r in runs:
        check_names(r)
    return grid_markdown(grid_cells(runs, algo, row, col), algo, row, col)


def vs_paper_report(args: argparse.Namespace, root: Path | None = None) -> str:
    """The markdown of `--vs-paper STREAM` over the runs named by `args`."""
    from corl_bench.results.vspaper import vs_paper_markdown

    rep = build_report(args, root)
    return vs_paper_markdown(rep.groups, rep.aggs, args.vs_paper, args.decimals)


def factors_report(args: argparse.Namespace, root: Path | None = None) -> str:
    """The markdown of `--factors STREAM:ALGO` over the runs named by `args`."""
    stream, algo = parse_factor_spec(args.factors)
    run_dirs, _ = split_reference_runs([Path(p) if root is None or Path(p).is_absolute() else root / p
                                        for p in args.runs])
    runs = [r for d in run_dirs for r in _read_or_warn(d, "run")]
    for r in runs:
        check_names(r)
    rows = factor_rows(runs, stream, algo, args.confidence, same_machine=args.same_machine)
    return factor_markdown(rows, stream, algo, args.confidence)


def paired_report(args: argparse.Namespace, root: Path | None = None) -> str:
    """The markdown of `--paired A,B` over the runs named by `args`."""
    names = [n.strip() for n in args.paired.split(",") if n.strip()]
    if len(names) != 2 or names[0] == names[1]:
        raise RunFormatError(f"--paired takes two different algorithm names, A,B; got {args.paired!r}")
    run_dirs, _ = split_reference_runs([Path(p) if root is None or Path(p).is_absolute() else root / p
                                        for p in args.runs])
    runs = [r for d in run_dirs for r in _read_or_warn(d, "run")]
    for r in runs:
        check_names(r)
    pairs, left_out = pair_runs(runs, names[0], names[1]), []
    if args.same_machine:
        pairs, left_out = same_machine_pairs(pairs)
        if not pairs:
            raise RunFormatError(f"--same-machine: no seed has runs of {names[0]} and {names[1]} on one recorded "
                                 f"machine class ({'; '.join(machine_mismatches(left_out))}); drop --same-machine "
                                 "to pair across machines, with the differences named")
    return paired_markdown(pairs, args.confidence, left_out)


def aggregate_report(args: argparse.Namespace, rep: Report) -> int:
    """`--aggregate`: print the aggregates' markdown; with --out also write their CSV and figures."""
    from corl_bench.results.robust import AggregateError, aggregates_markdown, stream_aggregates, write_aggregates

    pairs = []
    for text in args.improvement:
        names = [n.strip() for n in text.split(",")]
        if len(names) != 2 or not all(names) or names[0] == names[1]:
            raise RunFormatError(f"--improvement takes two different method labels, X,Y; got {text!r}")
        pairs.append((names[0], names[1]))
    labels = {g.label for g in rep.groups}
    unknown = sorted({n for p in pairs for n in p} - labels)
    if unknown:
        raise RunFormatError(f"--improvement: no method {', '.join(map(repr, unknown))} among the runs; they are "
                             f"{', '.join(sorted(labels))}")
    if args.aggregate_reps < 10:
        raise RunFormatError(f"--aggregate-reps must be at least 10; got {args.aggregate_reps}")
    try:
        aggs = stream_aggregates(rep.groups, args.confidence, args.aggregate_reps, args.bootstrap_seed, pairs)
    except AggregateError as exc:
        print(f"corl-report: error: {exc}", file=sys.stderr)
        return 2
    if not aggs:
        raise RunFormatError("--aggregate: no stream with success rates (or --normalize-returns) among the runs")
    skipped = sorted({g.stream for g in rep.groups} - {a.stream for a in aggs})
    if skipped:
        warn(f"--aggregate: {', '.join(skipped)} left out: raw returns are not on one scale across tasks "
             "(--normalize-returns puts them on one)")
    md = aggregates_markdown(aggs, args.confidence, args.aggregate_reps, args.decimals)
    sys.stdout.write(md)
    if args.out is not None:
        write_aggregates(args.out, rep.groups, rep.aggs, aggs, md, plots=not args.no_plots)
        print(f"\nwrote {args.out}", file=sys.stderr)
    return 0


def _load(paths: Sequence[str | os.PathLike[str]], what: str) -> list[RunResult]:
    """Complete runs among `paths`; an incomplete or unreadable run is skipped with a one-line warning."""
    runs = []
    for d in find_runs(paths):
        runs += _read_or_warn(d, what)
    return runs


def _read_or_warn(d: Path, what: str) -> list[RunResult]:
    try:
        r = read_run(d)
    except RunFormatError as exc:
        warn(f"skipping {what} {d}: " + " ".join(str(exc).split()), f"unreadable {what}s skipped")
        return []
    except OSError as exc:  # a file that fails on read (EIO): this run is skipped, the report goes on
        warn(f"skipping {what} {d}: {exc.filename or d}: {exc.strerror or exc}", f"unreadable {what}s skipped")
        return []
    if not r.complete:
        warn(f"skipping incomplete {what} {d}: missing (after_task, eval_task) {r.missing_cells[:6]}"
             f"{' ...' if len(r.missing_cells) > 6 else ''}", f"incomplete {what}s skipped")
        return []
    return [r]


def _wall_time(r: RunResult) -> float | None:
    """summary.json's wall_time_s; a value that is not a finite number is left out with a warning."""
    w = r.summary.get("wall_time_s")
    if w is None:
        return None
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w):
        warn(f"{r.path / SUMMARY_FILE}: wall_time_s {w!r} is not a number; this run's wall time is left out")
        return None
    return float(w)


def _decimals(text: str) -> int:
    """--decimals: an integer in 0..6 (argparse turns the ValueError into a one-line usage error)."""
    v = int(text)
    if not 0 <= v <= 6:
        raise argparse.ArgumentTypeError(f"must be in 0..6; got {v}")
    return v


#: Streams longer than this get no plots (a matrix of 1,000 tasks is a million annotated cells).
MAX_PLOT_TASKS = 60
#: The longest algorithm or stream name a report shows (a longer one is refused before any file is written).
MAX_NAME = 200


def check_names(r: RunResult) -> None:
    """RunFormatError when a run's algorithm or stream name is not a name: over `MAX_NAME`
    characters, or holding line breaks or other control characters (a hostile config.json)."""
    for what, value in (("algorithm", r.config.get("algo")), ("stream", r.stream), ("data version", r.data_version)):
        text = str(value)
        if len(text) > MAX_NAME or any(ord(c) < 32 or ord(c) == 127 for c in text):
            shown = text[:40].encode("unicode_escape").decode("ascii")
            more = "..." if len(text) > 40 else ""
            raise RunFormatError(f"{r.path / 'config.json'}: its {what} name {shown!r}{more} "
                                 f"is not a name (at most {MAX_NAME} characters, no control characters); nothing was "
                                 "written")


@dataclass
class Report:
    """What `corl-report` computed: the groups with their per-run metrics and aggregates."""

    groups: list[Group]
    aggs: dict[int, dict[str, M.Aggregate]]
    show_cw: bool
    ci_method: str = "t"


def build_report(args: argparse.Namespace, root: Path | None = None) -> Report:
    """Read, group and aggregate the runs named by parsed `corl-report` arguments (paths relative
    to `root` when given). RunFormatError / FileNotFoundError when nothing usable is found."""
    def at(p: str) -> Path:
        return Path(p) if root is None or Path(p).is_absolute() else root / p

    if not args.runs:
        raise RunFormatError("no run directories given")
    run_dirs, auto_refs = split_reference_runs([at(p) for p in args.runs])
    runs = [r for d in run_dirs for r in _read_or_warn(d, "run")]
    if not runs:
        raise RunFormatError(f"no complete runs in {', '.join(args.runs)} (every run was incomplete or unreadable)")
    refs: dict[RefKey, float] = {}
    if args.reference:
        refs = reference_aucs(_load([at(p) for p in args.reference], "reference run"))
        if not refs:
            raise RunFormatError(f"no usable single-task reference runs in {', '.join(args.reference)}")
    elif auto_refs:
        refs = reference_aucs([r for d in auto_refs for r in _read_or_warn(d, "reference run")])
    return report_of_runs(runs, refs, confidence=args.confidence, ci=args.ci, n_resamples=args.n_resamples,
                          bootstrap_seed=args.bootstrap_seed, ft_p0=args.ft_p0,
                          normalize_returns=args.normalize_returns, data_root=args.data_root)


def report_of_runs(runs: Sequence[RunResult], refs: dict[RefKey, float] | None = None, *, confidence: float = 0.9,
                   ci: str = "t", n_resamples: int = 10_000, bootstrap_seed: int = 0, ft_p0: str | None = None,
                   normalize_returns: bool = False, data_root: str | None = None) -> Report:
    """Group `runs`, compute each run's metrics (CW FT against `refs` where given) and aggregate every
    group over its seeds: what `corl-report` shows, for runs already read (the Python API's too)."""
    for r in runs:
        check_names(r)
    refs = refs or {}
    groups = group_runs(runs)
    for g in groups:
        ref = None
        if refs and g.metric_kind == "success":
            ref, used = group_reference(g, refs)
            if used - {g.algo}:
                warn(f"CW FT of {g.label} on {g.stream}: reference runs of {sorted(used)} (averaged where several)",
                     "CW FT against another algorithm's reference runs")
            missing = sorted({t for t, v in zip(g.tasks, ref) if not math.isfinite(v)})
            if missing:
                warn(f"no reference run with {g.steps_per_task} steps per task for {missing}: CW FT of {g.label} "
                     f"on {g.stream} is undefined", "CW FT undefined for lack of reference runs")
        norm = normalize_returns and g.metric_kind == "return"
        g.per_run = [run_metrics(r, reference_aucs=ref, ft_p0=ft_p0,
                                 return_range=data_return_range(r, data_root) if norm else None)
                     for r in g.runs]
        for d, r in zip(g.per_run, g.runs):  # the run's wall time, for the table (not in metrics.json)
            d["wall_time_s"] = _wall_time(r)
    aggs = {i: aggregate_group(g, confidence, n_resamples, bootstrap_seed, ci) for i, g in enumerate(groups)}
    return Report(groups, aggs, bool(refs), ci)


MARKER = re.compile(r"^(<!-- corl-report: (?P<args>.*?) -->\n)(?P<body>.*?)(<!-- /corl-report -->)", re.S | re.M)
_FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def _markers(text: str) -> list[re.Match[str]]:
    """The marked regions of `text`, except those inside fenced code blocks (examples)."""
    fences = [m.span() for m in _FENCE.finditer(text)]
    return [m for m in MARKER.finditer(text) if not any(a <= m.start() < b for a, b in fences)]


def marked_table(marker_args: str, root: Path | None = None) -> str:
    """The content `corl-report` puts between `<!-- corl-report: ARGS -->` and `<!-- /corl-report -->`:
    the per-stream tables of `corl-report ARGS` (paths relative to `root`)."""
    args = build_parser().parse_args(shlex.split(marker_args))
    if args.paired:
        return paired_report(args, root)
    if args.grid:
        return grid_report(args, root)
    if args.factors:
        return factors_report(args, root)
    if args.vs_paper:
        return vs_paper_report(args, root)
    rep = build_report(args, root)
    tables = stream_tables(rep.groups, rep.aggs, args.decimals, rep.show_cw)
    return "\n".join(tables.values())


def update_marked_tables(text: str, root: Path | None = None) -> str:
    """`text` (markdown) with every marked table regenerated from the runs it names."""
    out, pos = [], 0
    for m in _markers(text):
        out += [text[pos:m.start()], m.group(1), marked_table(m.group("args"), root), m.group(4)]
        pos = m.end()
    return "".join(out) + text[pos:]


def marked_args(text: str) -> list[str]:
    """The ARGS of every `<!-- corl-report: ARGS -->` marker in `text`."""
    return [m.group("args") for m in _markers(text)]


def _docs(paths: Sequence[str], update: bool) -> int:
    stale = []
    for p in paths:
        text = Path(p).read_text(encoding="utf-8")
        new = update_marked_tables(text)
        if new != text:
            if update:
                atomic_write_text(Path(p), new)
                print(f"updated {p}", file=sys.stderr)
            else:
                stale.append(p)
    for p in stale:
        print(f"corl-report: {p}: a marked table differs from what corl-report computes "
              f"(refresh it with: corl-report --update-docs {p})", file=sys.stderr)
    return 1 if stale else 0


@pipe_safe
def main(argv: Sequence[str] | None = None) -> int:
    """`corl-report RUN_DIRS... [--out DIR] [--reference DIR]`; returns the exit status. Warnings are
    collected and printed at the end: a few one per line, more as one summary line."""
    parser = build_parser()
    args = parser.parse_args(argv)
    with collected_warnings() as collected:
        try:
            return _main(parser, args)
        finally:
            print_warnings(collected, show_all=args.warnings == "all")


def _main(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """`main` once the arguments are parsed."""
    if not 0.0 < args.confidence < 1.0:
        parser.error("--confidence must be in (0, 1)")
    try:
        if args.check_docs or args.update_docs:
            return _docs(args.update_docs or args.check_docs, update=bool(args.update_docs))
        if not args.runs:
            parser.error("give run directories (or --check-docs / --update-docs)")
        if args.same_machine and not (args.paired or args.factors):
            parser.error("--same-machine goes with --paired A,B or --factors STREAM:ALGO")
        if args.out is not None:
            from corl_bench.fsutil import check_writable_dir

            check_writable_dir(args.out, "--out")
        if args.paired:
            sys.stdout.write(paired_report(args))
            return 0
        if args.grid:
            sys.stdout.write(grid_report(args))
            return 0
        if args.factors:
            sys.stdout.write(factors_report(args))
            return 0
        if args.vs_paper:
            sys.stdout.write(vs_paper_report(args))
            return 0
        rep = build_report(args)
        if args.aggregate:
            return aggregate_report(args, rep)
    except (RunFormatError, FileNotFoundError, ValueError) as exc:
        print(f"corl-report: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if isinstance(exc, BrokenPipeError):
            raise  # a reader that closed stdout: pipe_safe ends quietly
        from corl_bench.fsutil import describe_os_error

        print(f"corl-report: error: {describe_os_error(exc)}", file=sys.stderr)
        return 1
    groups, aggs = rep.groups, rep.aggs
    md = leaderboard_markdown(groups, aggs, args.decimals, show_cw=rep.show_cw, confidence=args.confidence,
                              method=rep.ci_method)
    try:
        tex = leaderboard_latex(groups, aggs, args.decimals, show_cw=rep.show_cw, confidence=args.confidence,
                                method=rep.ci_method, columns=parse_columns(args.columns), intervals=args.intervals)
    except ValueError as exc:
        print(f"corl-report: error: {exc}", file=sys.stderr)
        return 2
    table = leaderboard_csv(groups, aggs)
    page = leaderboard_html(groups, aggs, args.decimals, show_cw=rep.show_cw, confidence=args.confidence,
                            method=rep.ci_method)
    sys.stdout.write({"markdown": md, "csv": table, "latex": tex, "html": page}[args.format])
    if args.out is not None:
        try:
            _write_outputs(args.out, groups, md, table, tex, page, plots=not args.no_plots)
        except OSError as exc:
            from corl_bench.fsutil import describe_os_error

            print(f"corl-report: error: {describe_os_error(exc)}", file=sys.stderr)
            return 1
        print(f"\nwrote {args.out}", file=sys.stderr)
    if args.screenshot is not None:
        from corl_bench.results.screenshot import ScreenshotError, screenshot

        try:
            screenshot(page, args.screenshot)
        except ScreenshotError as exc:
            print(f"corl-report: error: --screenshot: {exc}", file=sys.stderr)
            return 1
        print(f"wrote {args.screenshot}", file=sys.stderr)
    return 0


def _write_outputs(out: Path, groups: Sequence[Group], md: str, table: str, tex: str, page: str,
                   plots: bool) -> None:
    """The report folder: leaderboard.{md,csv,tex}, index.html, per_task.csv and the plots, each file atomic."""
    out.mkdir(parents=True, exist_ok=True)
    for name, text in (("leaderboard.md", md), ("leaderboard.csv", table), ("leaderboard.tex", tex),
                       ("index.html", page), ("per_task.csv", per_task_csv(groups))):
        atomic_write_text(out / name, text)
    if plots:
        for g in groups:
            stem = slug(g.label, g.stream)
            if len(g.tasks) > MAX_PLOT_TASKS:  # a 1,000-task matrix plot: minutes and gigabytes for no reader
                warn(f"{g.label} on {g.stream}: {len(g.tasks):,} tasks, more than the {MAX_PLOT_TASKS} a plot can "
                     "show; its plots were skipped (the tables and CSVs hold every task)")
                continue
            if plot_curves(g, out / f"curves_{stem}.png") is None:
                warn(f"{g.label} on {g.stream}: no curves.parquet, no curve plot", "groups without curves")
            plot_matrix(g, out / f"matrix_{stem}.png")
