"""The results store: the run-directory format, its writers and readers, and `corl-report`.

A run directory (one algorithm, one stream, one seed) holds:

- ``config.json``: ``algo``, ``stream``, ``seed``, ``preset``, ``tasks`` (names in stream order),
  ``metric`` ("success" | "return"), ``steps_per_task``, ``algo_config``, ``package_version``,
  ``git_revision`` and whatever else the harness records.
- ``eval_matrix.parquet``: one row per evaluation of the matrix, columns ``after_task`` (int,
  -1..I-1), ``eval_task`` (int stream position 0..I-1), ``task_name`` (str), ``value`` (float),
  ``step`` (int, global step), ``episodes`` (int).
- ``curves.parquet`` (optional): ``step`` (int, global), ``train_task`` (int, the position being
  trained; -1 for the evaluation before any training, which belongs to no window), ``eval_task``
  (int), ``task_name`` (str), ``value`` (float).
- ``start_eval.parquet`` (optional): p_i(start), position i evaluated after ``begin_task(i)`` and
  before its first update: ``eval_task`` (int), ``task_name`` (str), ``value`` (float), ``step``
  (int, global), ``episodes`` (int); one row per position.
  Global steps count from 0 at the start of the stream: global step = position *
  ``steps_per_task`` + step within the task (the plots draw task changes there).
- ``metrics.json``: `corl_bench.metrics.compute_all` of the run (written by `write_metrics`).
- ``summary.json``: ``wall_time_s``, ``peak_memory_mb`` (each may be absent), anything else.

Every file is written to a temporary file in the same directory and moved into place with
`os.replace`, so a reader never sees half a file. The format lives only here: the harness calls
`write_config`, `write_matrix` / `append_matrix`, `write_curves` / `append_curves`,
`write_start` / `append_start`, `write_summary` and `write_metrics`; everything else calls
`read_run`. `publish_run` copies these small files (no checkpoints, no logs) elsewhere, e.g. into
the repository's ``results/``.

The package is split by job: `store` (format, schemas, writers), `read` (`read_run`, metrics of
a run), `normalize` (return normalization by the training data), `discover` (finding runs,
reference runs), `publish`, `aggregate` (grouping seeds, reference AUCs), `paired` (two
algorithms compared seed by seed), `tables` (markdown, LaTeX, CSV), `plots` and `cli`
(`corl-report`). Everything public is importable from `corl_bench.results` itself.

Dependencies: pyarrow and numpy; scipy for the Student-t quantile of `paired`; pandas for
`Curves.to_pandas` and the Python API's `corl_bench.leaderboard` DataFrame; rliable (the
`aggregate` extra) for `corl-report --aggregate`.
"""

from __future__ import annotations

from corl_bench.results.aggregate import (
    CSV_METRICS,
    CW_COLUMNS,
    NORMALIZED_RETURN_COLUMNS,
    RETURN_COLUMNS,
    SUCCESS_COLUMNS,
    Group,
    RefKey,
    aggregate_group,
    group_reference,
    group_runs,
    reference_aucs,
    reference_aucs_by_task,
    warn,
)
from corl_bench.results.cli import (
    MARKER,
    Report,
    build_parser,
    build_report,
    main,
    marked_args,
    marked_table,
    update_marked_tables,
)
from corl_bench.results.discover import REFERENCE_DIR, find_runs, split_reference_runs
from corl_bench.results.factors import FactorRow, factor_markdown, factor_rows, parse_factor_spec
from corl_bench.results.normalize import data_return_range
from corl_bench.results.paired import (
    QUANTITIES,
    Pair,
    PairedSummary,
    PairingError,
    pair_runs,
    paired_markdown,
    summarize,
)
from corl_bench.results.plots import MARKERS, curves_figure, plot_curves, plot_matrix
from corl_bench.results.publish import public_config, publish_run
from corl_bench.results.read import (
    Curves,
    RunResult,
    matrix_from_table,
    read_config,
    read_run,
    run_metrics,
    write_metrics,
)
from corl_bench.results.store import (
    CONFIG_FILE,
    CONFIG_REQUIRED,
    CURVES_FILE,
    CURVES_KEY,
    CURVES_SCHEMA,
    MATRIX_FILE,
    MATRIX_KEY,
    MATRIX_SCHEMA,
    METRICS_FILE,
    PUBLISHED_FILES,
    START_FILE,
    START_KEY,
    START_SCHEMA,
    SUMMARY_FILE,
    RunFormatError,
    append_curves,
    append_matrix,
    append_start,
    check_against_config,
    check_keys_unique,
    package_version,
    read_json,
    read_table,
    validate_config,
    write_config,
    write_curves,
    write_json,
    write_matrix,
    write_start,
    write_summary,
)
from corl_bench.results.tables import (
    TABLE_HEAD,
    StreamTable,
    format_cell,
    latex_escape,
    leaderboard_csv,
    leaderboard_latex,
    leaderboard_markdown,
    per_task_csv,
    slug,
    stream_tables,
)

__all__ = [
    'CONFIG_FILE', 'CONFIG_REQUIRED', 'CURVES_FILE', 'CURVES_KEY', 'CURVES_SCHEMA', 'MATRIX_FILE', 'MATRIX_KEY',
    'MATRIX_SCHEMA', 'METRICS_FILE', 'PUBLISHED_FILES', 'RunFormatError', 'START_FILE', 'START_KEY',
    'START_SCHEMA', 'SUMMARY_FILE', 'append_curves', 'append_matrix', 'append_start',
    'check_against_config', 'check_keys_unique', 'package_version', 'read_json', 'read_table',
    'validate_config', 'write_config', 'write_curves', 'write_json', 'write_matrix', 'write_start',
    'write_summary', 'Curves', 'RunResult', 'matrix_from_table', 'read_config', 'read_run', 'run_metrics',
    'write_metrics', 'data_return_range', 'REFERENCE_DIR', 'find_runs', 'split_reference_runs', 'public_config',
    'publish_run', 'CSV_METRICS', 'CW_COLUMNS', 'Group', 'NORMALIZED_RETURN_COLUMNS', 'RETURN_COLUMNS',
    'RefKey', 'SUCCESS_COLUMNS', 'aggregate_group', 'group_reference', 'group_runs', 'reference_aucs',
    'reference_aucs_by_task', 'warn', 'StreamTable', 'TABLE_HEAD', 'format_cell', 'latex_escape',
    'leaderboard_csv', 'leaderboard_latex', 'leaderboard_markdown', 'per_task_csv', 'slug', 'stream_tables',
    'MARKERS', 'curves_figure', 'plot_curves', 'plot_matrix', 'MARKER', 'Report', 'build_parser',
    'build_report', 'main', 'marked_args', 'marked_table', 'update_marked_tables', 'QUANTITIES', 'Pair',
    'FactorRow', 'factor_markdown', 'factor_rows', 'parse_factor_spec', 'PairedSummary', 'PairingError',
    'pair_runs', 'paired_markdown', 'summarize',
]
