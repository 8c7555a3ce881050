"""The run-directory format (writers/readers) and `corl-report`, on run dirs made up here."""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from corl_bench import metrics as M
from corl_bench import results as res

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
STEPS = 100  # steps per task; curves evaluate at mid-window and end of window


def _config(algo, stream, seed, tasks, metric="success", preset="smoke", steps=STEPS, kept=None):
    cfg = {"algo": algo, "stream": stream, "seed": seed, "preset": preset, "tasks": list(tasks),
           "metric": metric, "steps_per_task": steps, "algo_config": {"lr": 3e-4}}
    if kept is not None:
        cfg["kept_data_fraction"] = kept
    return cfg


def _matrix_rows(R, tasks):
    R = np.asarray(R, dtype=float)
    return [{"after_task": k - 1, "eval_task": j, "task_name": tasks[j], "value": float(R[k, j]),
             "step": k * STEPS, "episodes": 10}
            for k in range(R.shape[0]) for j in range(R.shape[1])]


def _curve_rows(R, tasks, mids):
    """At mid-window of position i: own task = mids[i], others = R[i, j]; at the end: R[i + 1, j]."""
    rows = []
    for i in range(len(tasks)):
        for j, name in enumerate(tasks):
            mid = mids[i] if j == i else R[i][j]
            rows.append({"step": i * STEPS + STEPS // 2, "train_task": i, "eval_task": j,
                         "task_name": name, "value": float(mid)})
            rows.append({"step": (i + 1) * STEPS, "train_task": i, "eval_task": j,
                         "task_name": name, "value": float(R[i + 1][j])})
    return rows


def make_run(root, algo, stream, seed, tasks, R, mids=None, metric="success", summary=True, kept=None):
    d = Path(root) / f"{algo}_{stream}_s{seed}"
    res.write_config(d, _config(algo, stream, seed, tasks, metric, kept=kept))
    res.write_matrix(d, _matrix_rows(R, tasks))
    if mids is not None:
        res.write_curves(d, _curve_rows(R, tasks, mids))
    if summary:
        res.write_summary(d, {"wall_time_s": 12.5, "peak_memory_mb": 300.0})
    return d


TOY = ["hammer-v3", "push-v3"]
# alpha: seed 0 -> P 0.9, F 0.1, FT (0 + 0)/2 = 0, total 0.8
#        seed 1 -> P 0.8, F 0.2, FT (0 + 0.2)/2 = 0.1, total 0.7
ALPHA = {0: ([[0, 0], [1.0, 0.0], [0.8, 1.0]], [0.6, 0.4]),
         1: ([[0, 0], [1.0, 0.2], [0.6, 1.0]], [0.4, 0.6])}
# beta:  seed 0 -> P 0.65, F 0.1, FT (-0.4 + 0.4)/2 = 0, total 0.55
#        seed 2 -> P 0.55, F 0.2, FT (-0.2 + 0.2)/2 = 0, total 0.35
BETA = {0: ([[0, 0], [0.6, 0.5], [0.4, 0.9]], [0.3, 0.5]),
        2: ([[0, 0], [0.8, 0.5], [0.4, 0.7]], [0.4, 0.5])}


@pytest.fixture
def runs(tmp_path):
    root = tmp_path / "runs"
    for algo, table in (("alpha", ALPHA), ("beta", BETA)):
        for seed, (R, mids) in table.items():
            make_run(root / algo, algo, "toy2", seed, TOY, R, mids, kept=0.1 if algo == "alpha" else 0.0)
    # a return-metric stream: final returns (100, 300) and (200, 400) -> mean return 200 and 300
    for seed, final in ((0, (100.0, 300.0)), (1, (200.0, 400.0))):
        make_run(root / "ret", "alpha", "toy-dir-2", seed, ["dir-a", "dir-b"],
                 [[0, 0], [250.0, -20.0], list(final)], mids=[120.0, 90.0], metric="return")
    # single-task reference runs: hammer AUC 0.4 and 0.6 (mean 0.5), push AUC 0.8
    ref = tmp_path / "ref"
    for name, seed, mid, end in (("hammer-v3", 0, 0.2, 0.6), ("hammer-v3", 1, 0.4, 0.8),
                                 ("push-v3", 0, 0.6, 1.0)):
        make_run(ref, "base", f"single-{name}", seed, [name], [[0.0], [end]], [mid])
    return root, ref


def _table_rows(md, heading):
    """The rows (lists of cells) and the header line of the markdown table under `## heading`."""
    block = md.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in block.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]], lines[0]


def _cells(md, heading):
    """Each row of the table under `## heading` as {column title: cell}."""
    rows, header = _table_rows(md, heading)
    titles = [c.strip() for c in header.strip("|").split("|")]
    return [dict(zip(titles, r, strict=True)) for r in rows]


def test_cw_columns_that_equal_p_and_f_are_left_out_with_a_note(tmp_path, capsys):
    """Runs whose curves make CW P / CW F equal P / F (what one evaluation per task gives) show no
    duplicate columns; the caption says why. The CSV keeps them."""
    root = tmp_path / "runs"
    for seed in (0, 1):  # every mid-window value equals the window's end: the CW tails equal the matrix
        make_run(root, "flat", "toy2", seed, TOY, [[0, 0], [1.0, 0.0], [1.0, 1.0]], [1.0, 1.0])
    assert res.main([str(root), "--out", str(tmp_path / "rep"), "--no-plots"]) == 0
    md = capsys.readouterr().out
    _, header = _table_rows(md, "toy2")
    assert "CW P" not in header and "CW F" not in header
    assert "CW P / CW F equal P / F in every run here (one evaluation per task) and are left out." in md
    with open(tmp_path / "rep" / "leaderboard.csv", newline="") as fh:
        row = next(csv.DictReader(fh))
    assert float(row["cw_performance_mean"]) == pytest.approx(float(row["performance_mean"]))


def test_legend_explains_only_the_seed_counts_the_report_has(tmp_path, capsys):
    """The one- and two-seed clauses of the legend appear only where rows with that many seeds do."""
    R = [[0, 0], [1.0, 0.0], [0.8, 1.0]]
    for seed in (0, 1, 2):
        make_run(tmp_path / "three", "gamma", "toy2", seed, TOY, R)
    make_run(tmp_path / "one", "delta", "toy2", 0, TOY, R)
    assert res.main([str(tmp_path / "three"), "--no-plots"]) == 0
    md = capsys.readouterr().out
    assert "CI of the mean]. At 3 seeds it is the mean ± 1.69 sample standard deviations. train ep/task:" in md
    assert res.main([str(tmp_path / "three"), str(tmp_path / "one"), "--no-plots"]) == 0
    md = capsys.readouterr().out
    assert "CI of the mean]; one seed: the mean. At 3 seeds" in md


def test_report_markdown_csv_and_plots(runs, tmp_path, capsys):
    root, ref = runs
    out = tmp_path / "report"
    assert res.main([str(root), "--out", str(out), "--decimals", "3", "--reference", str(ref), "--ci",
                     "bootstrap"]) == 0
    captured = capsys.readouterr()
    md = captured.out
    assert (out / "leaderboard.md").read_text() == md
    assert "90% percentile-bootstrap CI" in md
    assert "two seeds: the bracket is the two seeds' range" in md  # what the two-seed cells below are
    assert "reference runs of ['base']" in captured.err  # no reference of alpha's own algorithm

    rows, header = _table_rows(md, "toy2")
    assert header.replace(" ", "") == ("|algorithm|seeds|trainep/task|evalep|steps/task|keptdata|P|FT|FTpaper|F"
                                       "|P+FT-F|CWP|CWF|CWFT|wall(min)|")
    assert "**toy2** (success, 2 tasks). FT with p_0(start) measured." in md
    assert rows[0][-1] == "0.2"  # every toy run's summary says 12.5 s
    # cells: mean [90% bootstrap CI]; with two seeds a and b the resampled means are a, (a + b) / 2
    # and b with probabilities 1/4, 1/2, 1/4, so the 5% and 95% quantiles are min and max.
    # alpha: P mean(0.9, 0.8) = 0.85; FT mean(0, 0.1) = 0.05; F mean(0.1, 0.2) = 0.15; total mean(0.8, 0.7)
    #        CW FT: seed 0 AUCs (0.8, 0.7) vs refs (0.5, 0.8): ((0.3/0.5) + (-0.1/0.2)) / 2 = 0.05
    #               seed 1 AUCs (0.7, 0.8): ((0.2/0.5) + 0) / 2 = 0.2 -> 0.125
    #        CW P: the final window's two evaluations of each task: seed 0 task 0 mean(1, 0.8) = 0.9,
    #              task 1 mean(0.4, 1) = 0.7 -> 0.8; seed 1 mean(1, 0.6) = 0.8, mean(0.6, 1) = 0.8 -> 0.8
    #        CW F: seed 0 own-window means (0.8, 0.7) - (0.9, 0.7) = (-0.1, 0) -> -0.05;
    #              seed 1 (0.7, 0.8) - (0.8, 0.8) = (-0.1, 0) -> -0.05
    # beta:  P mean(0.65, 0.55) = 0.6; FT 0; F 0.15; total mean(0.55, 0.35) = 0.45
    # FT paper (start R[i-1][i], 0 for the first): these runs have no start_eval.parquet, so FT's
    # start is R[i, i] too and the two agree: alpha 0.05, beta 0
    # sorted by total score: alpha first
    # (train ep/task is "—": these toy runs record no training data)
    assert rows[0][:11] == ["alpha", "2", "—", "10", "100", "10%", "0.850 [0.800, 0.900]", "0.050 [0.000, 0.100]",
                            "0.050 [0.000, 0.100]", "0.150 [0.100, 0.200]", "0.750 [0.700, 0.800]"]
    assert rows[0][11:14] == ["0.800 [0.800, 0.800]", "-0.050 [-0.050, -0.050]", "0.125 [0.050, 0.200]"]
    assert rows[1][:11] == ["beta", "2", "—", "10", "100", "0%", "0.600 [0.550, 0.650]", "0.000 [0.000, 0.000]",
                            "0.000 [0.000, 0.000]", "0.150 [0.100, 0.200]", "0.450 [0.350, 0.550]"]
    assert len(rows) == 2

    assert "CW FT averages" not in md  # every reference is below 1.0: no task left out
    rows, header = _table_rows(md, "toy-dir-2")
    assert "mean return" in header and "**toy-dir-2** (return, 2 tasks)" in md
    # mean return: seed 0 (100 + 300) / 2 = 200, seed 1 300 -> 250 [200, 300]
    assert rows == [["alpha", "2", "—", "10", "100", "—", "250.000 [200.000, 300.000]", "0.2"]]

    rows, header = _table_rows(md, "Overview (P+FT-F; mean return for return-metric streams)")
    assert header.replace(" ", "") == "|algorithm|toy-dir-2|toy2|"
    assert rows == [["alpha", "250.000 [200.000, 300.000]", "0.750 [0.700, 0.800]"],
                    ["beta", "", "0.450 [0.350, 0.550]"]]

    with open(out / "leaderboard.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    by = {(r["algo"], r["stream"]): r for r in table}
    assert set(by) == {("alpha", "toy2"), ("beta", "toy2"), ("alpha", "toy-dir-2")}
    a = by[("alpha", "toy2")]
    assert a["n_seeds"] == "2" and a["seeds"] == "0;1" and a["metric_kind"] == "success"
    assert a["steps_per_task"] == "100" and a["eval_episodes"] == "10" and a["kept_data_fraction"] == "0.1"
    assert a["ft_p0"] == "measured"
    assert float(a["performance_mean"]) == pytest.approx(0.85)
    assert float(a["performance_std"]) == pytest.approx(0.1 / math.sqrt(2))
    assert float(a["total_score_mean"]) == pytest.approx(0.75)
    assert float(a["bwt_mean"]) == pytest.approx(-0.3)  # (-0.2, -0.4): only position 0 counts
    assert float(a["cw_ft_mean"]) == pytest.approx(0.125)
    assert float(a["performance_ci_low"]) == pytest.approx(0.8)
    assert float(a["performance_ci_high"]) == pytest.approx(0.9)
    assert by[("beta", "toy2")]["seeds"] == "0;2"
    r = by[("alpha", "toy-dir-2")]
    assert float(r["mean_return_mean"]) == pytest.approx(250.0)
    assert r["ft_mean"] == "" and r["total_score_mean"] == ""  # undefined on raw returns

    with open(out / "per_task.csv", newline="") as fh:
        per = [r for r in csv.DictReader(fh) if r["algo"] == "alpha" and r["stream"] == "toy2"]
    # forgetting of position 0: seeds (0.2, 0.4) -> 0.3
    assert [r["task_name"] for r in per] == TOY
    assert float(per[0]["forgetting_mean"]) == pytest.approx(0.3)

    import matplotlib.image as mpimg

    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(f"{kind}_{a}_{s}.png" for kind in ("curves", "matrix")
                          for a, s in (("alpha", "toy2"), ("beta", "toy2"), ("alpha", "toy-dir-2")))
    for p in out.glob("*.png"):
        data = p.read_bytes()
        assert len(data) > 1000 and data.startswith(PNG_MAGIC)
        img = mpimg.imread(p)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def test_report_without_reference_or_out(runs, capsys):
    root, _ = runs
    assert res.main([str(root / "alpha" / "alpha_toy2_s0"), str(root / "beta")]) == 0
    md = capsys.readouterr().out
    rows = _cells(md, "toy2")
    assert "CW FT" not in rows[0]
    # one alpha seed: the mean alone (P 0.9, total 0.8); default 2 decimals
    assert rows[0]["algorithm"] == "alpha" and rows[0]["seeds"] == "1" and rows[0]["P"] == "0.90"
    assert rows[0]["P+FT-F"] == "0.80"
    # two beta seeds, P 0.65 and 0.55: 0.6 +- t(0.95, 1) * s / sqrt(2) = 0.6 +- 6.314 * 0.0707 / 1.414
    assert rows[1]["algorithm"] == "beta" and rows[1]["seeds"] == "2" and rows[1]["P"] == "0.60 [0.28, 0.92]"


def test_report_errors(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert res.main([str(empty)]) == 2
    err = capsys.readouterr().err
    assert "no runs found" in err and "config.json" in err and str(empty) in err
    assert res.main([str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        res.main(["--help"])
    assert exc.value.code == 0
    assert "--reference" in capsys.readouterr().out


def test_incomplete_run_is_skipped(runs, tmp_path, capsys):
    root, _ = runs
    d = tmp_path / "partial" / "r"
    res.write_config(d, _config("gamma", "toy2", 0, TOY))
    res.write_matrix(d, _matrix_rows([[0, 0], [1.0, 0.0]], TOY)[:4])  # only after_task -1 and 0
    assert res.main([str(tmp_path / "partial"), str(root / "beta")]) == 0
    captured = capsys.readouterr()
    assert "skipping incomplete run" in captured.err and "(1, 0)" in captured.err
    assert "gamma" not in captured.out and "beta" in captured.out
    assert res.main([str(tmp_path / "partial")]) == 2


# ----------------------------------------------------------------------------- format

def test_round_trip_and_repeated_tasks(tmp_path, runs, capsys):
    # a CW20-like stream: position 2 repeats position 0's task; the matrix stays positional
    tasks = ["hammer-v3", "push-v3", "hammer-v3"]
    R = [[0.0, 0.0, 0.0], [0.9, 0.1, 0.8], [0.5, 1.0, 0.6], [0.3, 0.7, 1.0]]
    d = make_run(tmp_path, "alpha", "rep3", 4, tasks, R, mids=[0.5, 0.5, 0.5])
    run = res.read_run(d)
    assert run.algo == "alpha" and run.seed == 4 and run.tasks == tasks and run.complete
    np.testing.assert_allclose(run.matrix, R)
    assert run.matrix_table["step"].tolist() == [k * STEPS for k in range(4) for _ in range(3)]
    assert len(run.curves) == 18 and set(run.curves.eval_task.tolist()) == {0, 1, 2}
    # own-window curves: position 0 (0.5, 0.9), 1 (0.5, 1.0), 2 (0.5, 1.0): not merged by name
    np.testing.assert_allclose(M.curve_aucs(run.curves), [0.7, 0.75, 0.75])
    assert run.summary == {"wall_time_s": 12.5, "peak_memory_mb": 300.0}
    assert run.config["package_version"] and "git_revision" in run.config
    out = res.write_metrics(d)
    on_disk = json.loads((d / res.METRICS_FILE).read_text())
    assert on_disk["per_task"]["forgetting"] == pytest.approx([0.6, 0.3, 0.0])  # 0.9-0.3, 1-0.7, 1-1
    assert on_disk["performance"] == pytest.approx(2.0 / 3) == out["performance"]
    assert on_disk["tasks"] == tasks and on_disk["matrix"] == R
    assert res.read_run(d).metrics == on_disk
    # the reference of a repeated task serves both its positions (hammer b = 0.5, push b = 0.8):
    # CW FT = [(0.7 - 0.5) / 0.5, (0.75 - 0.8) / 0.2, (0.75 - 0.5) / 0.5] = [0.4, -0.25, 0.5]
    out_dir = tmp_path / "rep_report"
    assert res.main([str(d), "--reference", str(runs[1]), "--out", str(out_dir), "--no-plots"]) == 0
    assert "| alpha | 1 |" in capsys.readouterr().out
    with open(out_dir / "per_task.csv", newline="") as fh:
        per = list(csv.DictReader(fh))
    assert [r["task_name"] for r in per] == tasks
    np.testing.assert_allclose([float(r["cw_ft_mean"]) for r in per], [0.4, -0.25, 0.5])
    assert not list(out_dir.glob("*.png"))


def test_metrics_json_has_no_nan(tmp_path):
    d = make_run(tmp_path, "base", "single", 0, ["push-v3"], [[0.0], [1.0]], mids=[0.5])
    out = res.write_metrics(d)
    assert math.isnan(out["bwt"])  # one task: BWT is an empty mean
    text = (d / res.METRICS_FILE).read_text()
    assert "NaN" not in text and json.loads(text)["bwt"] is None


def test_writer_validation(tmp_path):
    d = tmp_path / "r"
    with pytest.raises(res.RunFormatError, match="missing 'seed'"):
        res.write_config(d, {k: v for k, v in _config("a", "s", 0, TOY).items() if k != "seed"})
    with pytest.raises(res.RunFormatError, match="metric"):
        res.write_config(d, _config("a", "s", 0, TOY, metric="accuracy"))
    res.write_config(d, _config("a", "s", 0, TOY))
    rows = _matrix_rows([[0, 0], [1, 0], [1, 1]], TOY)
    with pytest.raises(res.RunFormatError, match="unknown"):
        res.write_matrix(d, [{**r, "extra": 1} for r in rows])
    with pytest.raises(res.RunFormatError, match="missing"):
        res.write_matrix(d, [{k: v for k, v in r.items() if k != "episodes"} for r in rows])
    with pytest.raises(res.RunFormatError, match="config.json says position 1 is 'push-v3'"):
        res.write_matrix(d, [{**r, "task_name": "hammer-v3"} for r in rows])
    with pytest.raises(res.RunFormatError, match="duplicate"):
        res.write_matrix(d, rows + rows[:1])
    with pytest.raises(res.RunFormatError, match="eval_task must lie in 0..1"):
        res.write_matrix(d, [{**rows[0], "eval_task": 2}])
    with pytest.raises(res.RunFormatError, match="integers"):
        res.write_matrix(d, [{**rows[0], "step": 1.5}])
    with pytest.raises(res.RunFormatError, match="NaN"):
        res.write_matrix(d, [{**rows[0], "value": float("nan")}])
    with pytest.raises(res.RunFormatError, match="one row"):
        res.write_matrix(d, rows[0])
    assert not (d / res.MATRIX_FILE).exists()
    # a dict of columns is accepted as well as a list of rows
    cols = {k: [r[k] for r in rows] for k in rows[0]}
    res.write_matrix(d, cols)
    np.testing.assert_allclose(res.read_run(d).matrix, [[0, 0], [1, 0], [1, 1]])


def test_append_replaces_and_failed_write_keeps_old_file(tmp_path, monkeypatch):
    d = tmp_path / "r"
    res.write_config(d, _config("a", "s", 0, TOY))
    rows = _matrix_rows([[0, 0], [0.5, 0], [1, 1]], TOY)
    res.append_matrix(d, rows[:2])
    res.append_matrix(d, rows[2:])
    res.append_matrix(d, [{**rows[2], "value": 0.75}])  # re-evaluation after resume replaces
    run = res.read_run(d)
    assert run.matrix[1, 0] == 0.75 and run.complete and len(run.matrix_table["value"]) == 6
    res.append_curves(d, _curve_rows([[0, 0], [0.5, 0], [1, 1]], TOY, [0.2, 0.3])[:4])
    res.append_curves(d, _curve_rows([[0, 0], [0.5, 0], [1, 1]], TOY, [0.2, 0.3])[2:])
    assert len(res.read_run(d).curves) == 8
    before = (d / res.MATRIX_FILE).read_bytes()
    plain = tmp_path / "plain"
    plain.write_text("x")  # written files get the umask's permissions, not a private 0600
    assert (d / res.MATRIX_FILE).stat().st_mode == plain.stat().st_mode

    def broken(table, where):
        Path(where).write_bytes(b"PAR1 half a file")
        raise OSError("disk full")

    import pyarrow.parquet as pq

    monkeypatch.setattr(pq, "write_table", broken)
    with pytest.raises(OSError, match="disk full"):
        res.write_matrix(d, rows)
    assert (d / res.MATRIX_FILE).read_bytes() == before
    assert sorted(p.name for p in d.iterdir()) == sorted(
        [res.CONFIG_FILE, res.MATRIX_FILE, res.CURVES_FILE])  # no temporary file left behind


def test_read_errors(tmp_path):
    with pytest.raises(res.RunFormatError, match="no config.json"):
        res.read_run(tmp_path)
    d = tmp_path / "r"
    res.write_config(d, _config("a", "s", 0, TOY))
    (d / res.MATRIX_FILE).write_bytes(b"not parquet")
    with pytest.raises(res.RunFormatError, match="not a readable Parquet"):
        res.read_run(d)
    (d / res.MATRIX_FILE).unlink()
    run = res.read_run(d)  # a run that has not evaluated yet: all NaN, incomplete
    assert not run.complete and np.isnan(run.matrix).all()
    with pytest.raises(res.RunFormatError, match="incomplete"):
        res.write_metrics(d)


def test_find_runs_recursive(runs):
    root, ref = runs
    found = res.find_runs([root, root / "alpha"])
    assert len(found) == 6 and len(set(found)) == 6
    assert all((p / res.CONFIG_FILE).exists() for p in found)


def test_presets_are_not_mixed(tmp_path, capsys):
    # the same algorithm and stream under two presets: two rows, never one mean over both
    for preset, final in (("smoke", 0.2), ("paper", 0.9)):
        d = tmp_path / preset
        res.write_config(d, _config("alpha", "toy2", 0, TOY, preset=preset))
        res.write_matrix(d, _matrix_rows([[0, 0], [1.0, 0.0], [final, 1.0]], TOY))
    assert res.main([str(tmp_path)]) == 0
    rows = _cells(capsys.readouterr().out, "toy2")
    # P = (0.9 + 1) / 2 = 0.95 and (0.2 + 1) / 2 = 0.6
    assert [(r["algorithm"], r["seeds"], r["P"]) for r in rows] == [("alpha (paper)", "1", "0.95"),
                                                                    ("alpha (smoke)", "1", "0.60")]


def _return_run_with_data(tmp_path):
    """A return-metric run whose config.json records two real dataset files (mean returns 6 and 7.5)."""
    from conftest import make_synthetic

    from corl_bench.data.format import write_dataset

    entries = []
    for j, (task, lengths) in enumerate((("dir-a", (4, 4)), ("dir-b", (5, 5)))):
        path = tmp_path / "data" / task / "expert.hdf5"
        sha = write_dataset(make_synthetic(lengths=lengths, terminal_last=(False, False), task=task), path)
        entries.append({"position": j, "task": task, "quality": "expert", "path": str(path), "sha256": sha})
    d = tmp_path / "runs" / "dir"
    cfg = _config("alpha", "toy-dir-2", 0, ["dir-a", "dir-b"], metric="return")
    cfg["train_data"] = entries
    res.write_config(d, cfg)
    res.write_matrix(d, _matrix_rows([[0, 0], [3.0, 0.0], [6.0, 7.5]], ["dir-a", "dir-b"]))
    return d, entries


def test_normalize_returns_by_training_data(tmp_path, capsys):
    d, entries = _return_run_with_data(tmp_path)
    low, high = res.data_return_range(res.read_run(d))
    assert low == [0.0, 0.0] and high == pytest.approx([6.0, 7.5])  # episode returns (4, 8) and (5, 10)
    assert res.main([str(d), "--normalize-returns"]) == 0
    md = capsys.readouterr().out
    assert "**toy-dir-2** (return normalized by the training data's mean return, 2 tasks)" in md
    rows, header = _table_rows(md, "toy-dir-2")
    assert "P" in header and "F" in header and "mean return" in header
    # normalized matrix [[0, 0], [0.5, 0], [1, 1]]: P 1, F_0 = 0.5 - 1 = -0.5 (F = mean over positions)
    cells = dict(zip([c.strip() for c in header.strip("|").split("|")], rows[0]))
    assert float(cells["P"]) == pytest.approx(1.0)
    assert float(cells["F"]) == pytest.approx(M.forgetting(np.array([[0, 0], [0.5, 0], [1, 1]])))
    assert float(cells["mean return"]) == pytest.approx(6.75)


def test_published_return_run_normalizes_from_the_datasets_root(tmp_path, monkeypatch):
    """A published config records dataset paths relative to the datasets root: normalizing finds
    them in the cache ($CORL_BENCH_HOME/datasets), checked by sha256."""
    d, _ = _return_run_with_data(tmp_path)
    res.write_summary(d, {"wall_time_s": 1.0})
    pub = res.publish_run(d, tmp_path / "results" / "dir")
    monkeypatch.setenv("CORL_BENCH_HOME", str(tmp_path))  # its datasets root is tmp_path/datasets
    (tmp_path / "data").rename(tmp_path / "datasets")
    low, high = res.data_return_range(res.read_run(pub))
    assert high == pytest.approx([6.0, 7.5])


def test_normalize_returns_refuses_other_or_missing_data(tmp_path, capsys):
    from conftest import make_synthetic

    from corl_bench.data.format import write_dataset

    d, entries = _return_run_with_data(tmp_path)
    write_dataset(make_synthetic(lengths=(3, 3), terminal_last=(False, False), task="dir-b"), entries[1]["path"])
    assert res.main([str(d), "--normalize-returns"]) == 2
    assert "not the dataset the run trained on" in capsys.readouterr().err
    Path(entries[1]["path"]).unlink()
    assert res.main([str(d), "--normalize-returns"]) == 2
    assert "needs the training data of dir-b" in capsys.readouterr().err


# ----------------------------------------------------------------------------- protocol columns, references

def test_start_evaluations_round_trip_and_drive_the_paper_ft(tmp_path):
    d = make_run(tmp_path, "alpha", "toy2", 0, TOY, [[0.0, 0.0], [1.0, 0.0], [0.8, 1.0]])
    assert res.read_run(d).start is None
    res.append_start(d, [{"eval_task": 0, "task_name": "hammer-v3", "value": 0.3, "step": 0, "episodes": 10}])
    res.append_start(d, [{"eval_task": 1, "task_name": "push-v3", "value": 0.5, "step": 100, "episodes": 10}])
    run = res.read_run(d)
    np.testing.assert_allclose(run.start, [0.3, 0.5])
    # FT_i = p_i(start) + p_i(i) - 1 = [0.3 + 1 - 1, 0.5 + 1 - 1] = [0.3, 0.5]
    m = res.write_metrics(d)
    assert m["ft"] == pytest.approx(0.4) and m["ft_p0"] == "measured"
    assert json.loads((d / res.METRICS_FILE).read_text())["per_task"]["start"] == [0.3, 0.5]
    assert res.write_metrics(d, ft_p0="zero")["ft"] == pytest.approx(0.25)  # [0 + 1 - 1, 0.5]
    with pytest.raises(res.RunFormatError, match="config.json says position 1 is 'push-v3'"):
        res.append_start(d, [{"eval_task": 1, "task_name": "hammer-v3", "value": 0.5, "step": 100, "episodes": 10}])
    with pytest.raises(res.RunFormatError, match="duplicate"):
        res.write_start(d, [{"eval_task": 1, "task_name": "push-v3", "value": 0.5, "step": 100, "episodes": 10}] * 2)


def test_groups_split_by_budget_and_episodes(tmp_path, capsys):
    R = [[0, 0], [1.0, 0.0], [0.5, 1.0]]
    for steps in (100, 500):
        d = tmp_path / f"s{steps}"
        res.write_config(d, _config("alpha", "toy2", 0, TOY, steps=steps))
        res.write_matrix(d, _matrix_rows(R, TOY))
    assert res.main([str(tmp_path)]) == 0
    rows = _cells(capsys.readouterr().out, "toy2")
    assert sorted((r["algorithm"], r["steps/task"]) for r in rows) == [("alpha (100 steps)", "100"),
                                                                      ("alpha (500 steps)", "500")]


def _ref_run(root, task, seed, mid, end, steps=STEPS, algo="alpha"):
    d = Path(root) / f"{task}-expert" / algo / f"smoke-seed{seed}"
    cfg = _config(algo, task, seed, [task], steps=steps)
    cfg["qualities"] = ["expert"]
    res.write_config(d, cfg)
    res.write_matrix(d, _matrix_rows([[0.0], [end]], [task]))
    rows = _curve_rows([[0.0], [end]], [task], [mid])
    rows.insert(0, {"step": 0, "train_task": -1, "eval_task": 0, "task_name": task, "value": 0.9})  # untrained
    res.write_curves(d, rows)
    return d


def test_reference_folder_is_found_and_matched_by_steps(runs, tmp_path, capsys):
    """Runs under <folder>/reference/ are CW FT references, not leaderboard rows; a reference with
    another budget does not count (Continual World compares curves on the same steps)."""
    root, _ = runs
    for seed in (0, 1):
        d = root / "alpha" / f"alpha_toy2_s{seed}"
        cfg = json.loads((d / res.CONFIG_FILE).read_text())
        cfg["qualities"] = ["expert", "expert"]
        (d / res.CONFIG_FILE).write_text(json.dumps(cfg))
    # hammer AUC^b mean(0.2, 0.6) = 0.4 (the untrained 0.9 at step 0 is in no window), push 0.8
    _ref_run(root / "reference", "hammer-v3", 0, 0.2, 0.6)
    _ref_run(root / "reference", "push-v3", 0, 0.6, 1.0)
    _ref_run(root / "reference", "push-v3", 1, 0.0, 0.0, steps=5 * STEPS)  # another budget: ignored
    assert res.main([str(root)]) == 0
    out = capsys.readouterr()
    assert "## hammer-v3" not in out.out and "## push-v3" not in out.out  # no rows for the single-task runs
    rows = _cells(out.out, "toy2")
    assert [r["algorithm"] for r in rows] == ["alpha", "beta"]
    # alpha's AUCs: seed 0 (0.8, 0.7), seed 1 (0.7, 0.8) against (0.4, 0.8):
    # seed 0 ((0.4 / 0.6) + (-0.1 / 0.2)) / 2 = 1/12; seed 1 ((0.3 / 0.6) + 0) / 2 = 0.25 -> mean 1/6
    assert rows[0]["CW FT"] == "0.17 [-0.36, 0.69]"
    # alpha's own references, found without --reference; beta has none of its own and says so
    assert "CW FT of alpha" not in out.err and "CW FT of beta on toy2: reference runs of ['alpha']" in out.err


def test_bad_wall_time_and_malformed_metrics_are_skipped_with_one_line(runs, capsys):
    root, _ = runs
    (root / "alpha" / "alpha_toy2_s1" / res.SUMMARY_FILE).write_text(json.dumps({"wall_time_s": "12 s"}))
    (root / "beta" / "beta_toy2_s2" / res.METRICS_FILE).write_text("{not json")
    assert res.main([str(root / "alpha"), str(root / "beta")]) == 0
    out = capsys.readouterr()
    lines = [ln for ln in out.err.splitlines() if "warning" in ln]
    assert any("alpha_toy2_s1/summary.json: wall_time_s '12 s' is not a number" in ln for ln in lines)
    assert any("skipping run" in ln and "beta_toy2_s2/metrics.json is not valid JSON" in ln for ln in lines)
    rows = {r["algorithm"]: r for r in _cells(out.out, "toy2")}
    assert rows["beta"]["seeds"] == "1" and rows["alpha"]["seeds"] == "2"
    assert rows["alpha"]["wall (min)"] == "0.2"  # the other seed's wall time


def test_publish_run_copies_the_small_files_only(runs, tmp_path):
    root, _ = runs
    src = root / "alpha" / "alpha_toy2_s0"
    (src / "checkpoints").mkdir()
    (src / "checkpoints" / "latest.pt").write_bytes(b"x" * 100)
    (src / "log.jsonl").write_text("{}\n")
    dest = res.publish_run(src, tmp_path / "results" / "toy2" / "alpha" / "smoke-seed0")
    assert sorted(p.name for p in dest.iterdir()) == sorted(
        [res.CONFIG_FILE, res.MATRIX_FILE, res.CURVES_FILE, res.SUMMARY_FILE])
    np.testing.assert_array_equal(res.read_run(dest).matrix, res.read_run(src).matrix)
    # metrics.json written by older code is published as today's metrics compute it
    (src / res.METRICS_FILE).write_text(json.dumps({"performance": 123.0, "cw_performance": 123.0}))
    dest = res.publish_run(src, dest)
    published = json.loads((dest / res.METRICS_FILE).read_text())
    assert published["performance"] == pytest.approx(0.9) and published["cw_performance"] == pytest.approx(0.8)
    partial = tmp_path / "partial"
    res.write_config(partial, _config("gamma", "toy2", 0, TOY))
    with pytest.raises(res.RunFormatError, match="not finished"):
        res.publish_run(partial, tmp_path / "results" / "p")


def test_published_config_names_no_place_of_the_machine(runs, tmp_path):
    """Dataset paths become `<task>/<quality>.hdf5` (relative to the datasets root, beside their
    sha256), absolute directories in the settings and the command become DIR; the rest is kept."""
    root, _ = runs
    src = root / "alpha" / "alpha_toy2_s0"
    cfg = json.loads((src / res.CONFIG_FILE).read_text())
    cfg["train_data"] = [{"position": i, "task": t, "quality": "expert", "sha256": "ab" * 32,
                          "path": f"/home/someone/cache/datasets/{t}/expert.hdf5", "episodes": 50}
                         for i, t in enumerate(TOY)]
    cfg["run_config"] = {"out": "/home/someone/runs", "data_root": None}
    cfg["command"] = "/home/someone/.venv/bin/corl-run --algo alpha --out /home/someone/runs --publish results/"
    (src / res.CONFIG_FILE).write_text(json.dumps(cfg))
    dest = res.publish_run(src, tmp_path / "results" / "toy2" / "alpha" / "smoke-seed0")
    pub = json.loads((dest / res.CONFIG_FILE).read_text())
    assert [e["path"] for e in pub["train_data"]] == ["hammer-v3/expert.hdf5", "push-v3/expert.hdf5"]
    assert pub["train_data"][0]["sha256"] == "ab" * 32 and pub["run_config"] == {"out": "DIR", "data_root": None}
    assert pub["command"] == "corl-run --algo alpha --out DIR --publish results/"
    assert "/home/someone" not in (dest / res.CONFIG_FILE).read_text()
    assert {k: v for k, v in pub.items() if k not in ("train_data", "run_config", "command")} == \
        {k: v for k, v in cfg.items() if k not in ("train_data", "run_config", "command")}


# ----------------------------------------------------------------------------- tables in the docs

def test_marked_tables_are_regenerated_and_checked(runs, tmp_path, capsys, monkeypatch):
    root, ref = runs
    monkeypatch.chdir(tmp_path)
    doc = tmp_path / "doc.md"
    example = "```\n<!-- corl-report: no/such/runs -->\nan example, not a table\n<!-- /corl-report -->\n```\n"
    doc.write_text("# Results\n\nText.\n\n<!-- corl-report: runs/alpha runs/beta --reference ref -->\n"
                   "old table\n<!-- /corl-report -->\n\nMore text.\n" + example)
    assert res.main(["--check-docs", str(doc)]) == 1
    assert "differs" in capsys.readouterr().err
    assert res.main(["--update-docs", str(doc)]) == 0
    text = doc.read_text()
    assert text.startswith("# Results\n\nText.\n\n<!-- corl-report: runs/alpha runs/beta --reference ref -->\n")
    assert text.endswith("<!-- /corl-report -->\n\nMore text.\n" + example) and "old table" not in text
    assert res.marked_args(text) == ["runs/alpha runs/beta --reference ref"]  # fenced examples are skipped
    assert "| alpha | 2 | — | 10 | 100 | 10% | 0.85 [0.53, 1.17] |" in text and "CW FT" in text
    assert res.main(["--check-docs", str(doc)]) == 0
    doc.write_text(text.replace("0.85 [0.53, 1.17]", "0.86 [0.53, 1.17]"))  # a hand-edited number
    assert res.main(["--check-docs", str(doc)]) == 1


REPO = Path(__file__).resolve().parents[1]


def _doc_files():
    return sorted([*REPO.glob("docs/**/*.md"), *REPO.glob("*.md")])


def test_every_leaderboard_table_in_the_docs_matches_results():
    """Every table marked `<!-- corl-report: ARGS -->` in the docs equals what corl-report computes
    from results/, and every stream with runs in results/ has such a table somewhere."""
    marked = []
    for p in _doc_files():
        text = p.read_text(encoding="utf-8")
        assert res.update_marked_tables(text, REPO) == text, f"{p.relative_to(REPO)}: stale marked table"
        marked += res.marked_args(text)
    results_dir = REPO / "results"
    streams = sorted(d.name for d in results_dir.iterdir() if d.is_dir() and d.name != res.REFERENCE_DIR
                     and any(d.rglob(res.CONFIG_FILE))) if results_dir.is_dir() else []
    named = " ".join(marked)
    missing = [s for s in streams if f"results/{s}" not in named]
    assert not missing, f"results/ streams without a marked table in the docs: {missing}"


def test_docs_leaderboard_folder_is_what_corl_report_makes_from_results(tmp_path, monkeypatch, capsys):
    """docs/leaderboard/ (written by `corl-report results/ --out docs/leaderboard/`) holds the
    tables corl-report computes from results/ now: regenerate it after every publish."""
    folder = REPO / "docs" / "leaderboard"
    if not (REPO / "results").is_dir():
        pytest.skip("no results/ in this checkout")
    assert folder.is_dir(), "docs/leaderboard/ is missing: run corl-report results/ --out docs/leaderboard/"
    monkeypatch.chdir(REPO)
    from matplotlib.figure import Figure

    # every figure is built, none is rendered: only the plots' names are compared below, and rendering
    # them took most of this test's minute
    monkeypatch.setattr(Figure, "savefig", lambda self, path, **kw: path.write(b"") if hasattr(path, "write")
                        else Path(path).write_bytes(b""))
    fresh = tmp_path / "lb"
    assert res.main(["results/", "--out", str(fresh)]) == 0
    capsys.readouterr()
    hint = "run: rm -r docs/leaderboard && corl-report results/ --out docs/leaderboard/"
    assert sorted(p.name for p in folder.iterdir()) == sorted(p.name for p in fresh.iterdir()), \
        f"docs/leaderboard/ holds other files than corl-report writes now; {hint}"
    for p in sorted(fresh.iterdir()):
        if p.suffix != ".png":  # the tables and exports byte for byte (plots differ by renderer)
            assert (folder / p.name).read_text() == p.read_text(), f"docs/leaderboard/{p.name} is stale; {hint}"


# ----------------------------------------------------------------------------- paper-ready output
def _latex_rows(tex, stream):
    """The body rows (lists of cells) of the LaTeX table whose label is tab:corl-bench-<stream>."""
    block = tex.split(f"\\label{{tab:corl-bench-{stream}}}", 1)[1].split("\\end{table}", 1)[0]
    body = block.split("\\midrule\n", 1)[1].split("\\bottomrule", 1)[0]
    return [[c.strip() for c in ln.removesuffix("\\\\").split(" & ")] for ln in body.strip().splitlines()]


def test_latex_tables_hold_the_markdown_numbers(runs, tmp_path, capsys):
    root, _ref = runs
    make_run(root / "odd", "my_algo", "toy2", 0, TOY, ALPHA[0][0], ALPHA[0][1], kept=0.1)
    out = tmp_path / "report"
    assert res.main([str(root), "--out", str(out), "--format", "latex", "--no-plots", "--columns", "all"]) == 0
    tex = capsys.readouterr().out
    assert (out / "leaderboard.tex").read_text() == tex
    tex = re.sub(r"\\textbf\{([^}]*)\}", r"\1", tex)  # the best values' bold, for the comparison
    assert tex.count("\\begin{table}") == tex.count("\\end{table}") == 2  # one table per stream
    assert tex.count("\\begin{tabular}") == 2 and "\\toprule" in tex and "booktabs" in tex
    md = (out / "leaderboard.md").read_text()
    for stream in ("toy2", "toy-dir-2"):
        md_rows, _ = _table_rows(md, stream)
        tex_rows = _latex_rows(tex, stream)
        assert len(tex_rows) == len(md_rows) >= 1
        for t_row, m_row in zip(tex_rows, md_rows):
            assert len(t_row) == len(m_row)
            plain = [c.replace("{\\scriptsize ", "").replace("]}", "]").replace("\\_", "_").replace("\\%", "%")
                     .replace("--", "—") for c in t_row]
            assert plain == m_row
    labels = [r[0] for r in _latex_rows(tex, "toy2")]
    assert "my\\_algo" in labels and "alpha" in labels  # underscores escaped
    alpha = next(r for r in _latex_rows(tex, "toy2") if r[0] == "alpha")
    assert alpha[1] == "2" and "{\\scriptsize [" in alpha[6]  # two seeds: the CI in small type
    assert "10\\%" in next(r for r in _latex_rows(tex, "toy2") if r[0] == "my\\_algo")[5]
    # --format csv prints the CSV table
    assert res.main([str(root), "--format", "csv", "--no-plots"]) == 0
    assert capsys.readouterr().out == (out / "leaderboard.csv").read_text()
    assert latex_escape_roundtrip()


def latex_escape_roundtrip() -> bool:
    return res.latex_escape("a_b & 50% #1 {x} ~ ^ \\ —") == (
        "a\\_b \\& 50\\% \\#1 \\{x\\} \\textasciitilde{} \\textasciicircum{} \\textbackslash{} --")


def test_curve_plots_have_markers_and_per_seed_lines(runs, tmp_path):
    root, _ref = runs
    single = make_run(tmp_path / "one", "gamma", "toy2", 0, TOY, ALPHA[0][0], ALPHA[0][1])
    groups = res.group_runs([res.read_run(d) for d in res.find_runs([root, single.parent])])
    by = {(g.algo, g.stream): g for g in groups}
    fig = res.curves_figure(by[("alpha", "toy2")])
    ax = fig.axes[0]
    means = [ln for ln in ax.get_lines() if (ln.get_gid() or "").startswith("mean-task-")]
    seeds = [ln for ln in ax.get_lines() if (ln.get_gid() or "").startswith("seed-")]
    assert len(means) == 2 and len(seeds) == 2 * 2  # two tasks; each seed's own line per task
    assert all(ln.get_marker() not in (None, "None", "") for ln in means)
    assert len({ln.get_marker() for ln in means}) == 2 and all(ln.get_markerfacecolor() == "none" for ln in means)
    assert list(means[0].get_xdata()) == [50, 100, 150, 200]  # every evaluation a marked point (2 mids, 2 ends)
    assert len(ax.collections) == 2  # a std band per task
    one = res.curves_figure(by[("gamma", "toy2")]).axes[0]
    assert not [ln for ln in one.get_lines() if (ln.get_gid() or "").startswith("seed-")]
    assert all(ln.get_marker() not in (None, "None", "") for ln in one.get_lines()
               if (ln.get_gid() or "").startswith("mean-task-"))
    assert res.plot_curves(by[("alpha", "toy2")], tmp_path / "c.png").read_bytes()[:8] == PNG_MAGIC


def test_groups_split_by_training_data_size(tmp_path, capsys):
    """A quickstart run on 50 episodes per task and a run on the paper's 5000 are two rows, never one mean."""
    R = [[0, 0], [1.0, 0.0], [0.5, 1.0]]
    for n in (50, 5000):
        d = tmp_path / f"data{n}"
        cfg = _config("alpha", "toy2", 0, TOY)
        cfg["train_data"] = [{"position": j, "task": t, "episodes": n} for j, t in enumerate(TOY)]
        res.write_config(d, cfg)
        res.write_matrix(d, _matrix_rows(R, TOY))
    out = tmp_path / "report"
    assert res.main([str(tmp_path / "data50"), str(tmp_path / "data5000"), "--out", str(out), "--no-plots"]) == 0
    rows = _cells(capsys.readouterr().out, "toy2")
    assert sorted((r["algorithm"], r["seeds"]) for r in rows) == [("alpha (data 50 ep/task)", "1"),
                                                                  ("alpha (data 5000 ep/task)", "1")]
    with open(out / "leaderboard.csv", newline="") as fh:
        assert sorted(r["train_episodes"] for r in csv.DictReader(fh)) == ["5000;5000", "50;50"]


def test_report_help_shows_real_defaults_only():
    text = res.build_parser().format_help()
    assert "(default: None)" not in text and "(default: False)" not in text
    assert "(default: 0.9)" in text and "(default: markdown)" in text and "latex" in text


def test_report_cw_ft_over_defined_tasks_when_a_reference_is_perfect(runs, tmp_path, capsys):
    """A reference run that ends at 1.0 (one evaluation per task) leaves that task's CW FT
    undefined: the table averages the other task and its caption says so."""
    root, _ = runs
    ref = tmp_path / "perfect"
    make_run(ref, "base", "single-hammer-v3", 0, ["hammer-v3"], [[0.0], [0.5]], [0.5])  # AUC 0.5
    make_run(ref, "base", "single-push-v3", 0, ["push-v3"], [[0.0], [1.0]], [1.0])  # AUC 1.0
    assert res.main([str(root / "alpha"), "--out", str(tmp_path / "rep"), "--reference", str(ref)]) == 0
    md = capsys.readouterr().out
    assert "CW FT averages the 1 of 2 tasks whose reference run ends below 1.0" in md
    # alpha's hammer AUCs 0.8 (seed 0) and 0.7 (seed 1) against 0.5: FT 0.6 and 0.4 -> 0.5
    cells = _cells(md, "toy2")
    assert cells[0]["CW FT"].startswith("0.50 ")


def _paired_run(root, algo, seed, R, eval_base=0, sha="aa", metric="success"):
    tasks = ["hammer-v3", "push-wall-v3", "faucet-close-v3"]
    d = Path(root) / algo / f"s{seed}"
    cfg = _config(algo, "cw3", seed, tasks, metric)
    cfg["eval_seeds"] = {"base": seed, "per_position": [[eval_base + seed, 7], [8, 9], [10, 11]]}
    cfg["train_data"] = [{"position": i, "task": t, "sha256": sha} for i, t in enumerate(tasks)]
    res.write_config(d, cfg)
    res.write_matrix(d, _matrix_rows(R, tasks))
    return d


# forgetting before the last = mean(p_0(0) - p_0(2), p_1(1) - p_1(2))
PAIRED_A = {0: [[0, 0, 0], [0.8, 0, 0], [0.7, 0.9, 0], [0.7, 0.8, 1.0]],   # (0.1 + 0.1) / 2 = 0.10
            1: [[0, 0, 0], [0.6, 0, 0], [0.6, 0.7, 0], [0.5, 0.7, 0.9]],   # (0.1 + 0.0) / 2 = 0.05
            2: [[0, 0, 0], [1.0, 0, 0], [0.9, 0.8, 0], [0.8, 0.8, 0.8]]}   # (0.2 + 0.0) / 2 = 0.10
PAIRED_B = {0: [[0, 0, 0], [0.9, 0, 0], [0.1, 0.9, 0], [0.0, 0.3, 1.0]],   # (0.9 + 0.6) / 2 = 0.75
            1: [[0, 0, 0], [0.8, 0, 0], [0.2, 1.0, 0], [0.1, 0.2, 0.9]],   # (0.7 + 0.8) / 2 = 0.75
            2: [[0, 0, 0], [1.0, 0, 0], [0.0, 0.8, 0], [0.0, 0.4, 0.8]]}   # (1.0 + 0.4) / 2 = 0.70


def test_paired_forgetting_difference_by_seed(tmp_path, capsys):
    from scipy import stats

    for s in range(3):
        _paired_run(tmp_path, "cod", s, PAIRED_A[s])
        _paired_run(tmp_path, "cod-norehearsal", s, PAIRED_B[s])
    _paired_run(tmp_path, "cod", 5, PAIRED_A[0])  # no partner: left out
    runs = [res.read_run(d) for d in res.find_runs([tmp_path])]
    pairs = res.pair_runs(runs, "cod", "cod-norehearsal")
    assert [p.seed for p in pairs] == [0, 1, 2]
    s = res.summarize(pairs, "forgetting_before_last")
    diff = np.array([0.10 - 0.75, 0.05 - 0.75, 0.10 - 0.70])
    assert np.allclose(s.diff, diff) and s.mean == pytest.approx(diff.mean())
    half = stats.t.ppf(0.95, 2) * diff.std(ddof=1) / np.sqrt(3)
    assert s.ci == pytest.approx((diff.mean() - half, diff.mean() + half))
    assert np.allclose(res.summarize(pairs, "own_training").a, [0.9, 2.2 / 3, 2.6 / 3])
    assert res.main(["--paired", "cod,cod-norehearsal", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| 1 | 0.05 | 0.75 | -0.70 |" in out and f"| mean | 0.08 | 0.73 | {diff.mean():+.2f} [" in out
    assert "| cod-norehearsal | 0.90 | 0.90 | 0.90 |" in out  # right after each task's own training
    assert "| cod-norehearsal | 0.87 | 0.60 | 0.00 |" in out  # F_i per task, mean over seeds
    assert "P: mean final success over all tasks" in out and "*Success right after its own training*" in out
    other = tmp_path.with_name(tmp_path.name + "_other")
    _paired_run(other, "cod", 0, PAIRED_A[0], eval_base=100)
    _paired_run(other, "cod-norehearsal", 0, PAIRED_B[0])
    with pytest.raises(res.PairingError, match="different goals"):
        res.pair_runs([res.read_run(d) for d in res.find_runs([other])], "cod", "cod-norehearsal")
    with pytest.raises(res.PairingError, match="two runs of cod with its defaults"):  # never one silently dropped
        res.pair_runs([res.read_run(d) for d in res.find_runs([tmp_path, other])], "cod", "cod-norehearsal")
    assert res.main(["--paired", "cod,finetune", str(tmp_path)]) == 2
    assert "no seed has runs of both cod and finetune" in capsys.readouterr().err
    assert res.main(["--paired", "cod", str(tmp_path)]) == 2
    for algo, R in (("cod", PAIRED_A[0]), ("finetune", PAIRED_B[0])):  # a return-metric stream says so
        _paired_run(tmp_path / "ret", algo, 0, (np.array(R) * 500).tolist(), metric="return")
    assert res.main(["--paired", "cod,finetune", str(tmp_path / "ret")]) == 0
    out = capsys.readouterr().out
    assert "P: mean final return over all tasks" in out and "*Return right after its own training*" in out
    assert "success" not in out


def _grid_run(root, seed, R, every, frac, overrides=()):
    d = _paired_run(Path(root) / f"e{every}-f{frac}-{'-'.join(overrides)}", "cod", seed, R)
    cfg = json.loads((d / "config.json").read_text())
    cfg["algo_config"] = {"rehearsal_every": every, "rehearsal_fraction": frac, "lr": 3e-4}
    cfg["run_config"] = {"overrides": list(overrides)}
    res.write_config(d, cfg)
    return d


def test_sensitivity_grid_cells_from_each_runs_recorded_config(tmp_path, capsys):
    """`--grid cod:rehearsal_every,rehearsal_fraction`: each cell the mean of its seeds, the
    defaults' cell (no overrides) marked, a run that set another field left out."""
    _grid_run(tmp_path, 0, PAIRED_A[0], 2, 0.1)
    _grid_run(tmp_path, 1, PAIRED_A[1], 2, 0.1)
    _grid_run(tmp_path, 0, PAIRED_B[0], 10, 0.01, ("rehearsal_every=10", "rehearsal_fraction=0.01"))
    _grid_run(tmp_path, 0, PAIRED_B[1], 2, 0.1, ("lr=0.1",))  # another experiment
    assert res.main(["--grid", "cod:rehearsal_every,rehearsal_fraction", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    p_a = (np.mean(PAIRED_A[0][-1]) + np.mean(PAIRED_A[1][-1])) / 2
    assert f"| 2 | - | {p_a:.2f} (2)* |" in out and f"| 10 | {np.mean(PAIRED_B[0][-1]):.2f} (1) | - |" in out
    f_a = (0.10 + 0.05) / 2   # forgetting before the last, seeds 0 and 1 of PAIRED_A
    assert f"| 2 | - | {f_a:.2f} (2)* |" in out and "| 10 | 0.75 (1) | - |" in out
    assert res.main(["--grid", "cod:rehearsal_every", str(tmp_path)]) == 2
    assert "ALGO:ROW_FIELD,COLUMN_FIELD" in capsys.readouterr().err
    assert res.main(["--grid", "cod:rehearsal_every,no_such_field", str(tmp_path)]) == 2
    assert "no config field 'no_such_field'" in capsys.readouterr().err


def test_vs_paper_sets_each_row_beside_the_papers_and_says_what_the_seeds_carry(tmp_path, capsys):
    """`--vs-paper`: the paper's number beside ours and a verdict per row (the Table 1 issue)."""
    from corl_bench.results.vspaper import verdict

    root = tmp_path / "runs"
    # cod on "cw10": P 0.98 / 0.96 / 0.97, F -0.01 on average: at the paper's 0.98 / -0.01
    for seed, last in ((0, [0.98, 0.98]), (1, [0.96, 0.96]), (2, [0.97, 0.97])):
        make_run(root, "cod", "cw10", seed, TOY, [[0, 0], [last[0] - 0.01, 0], last])
    # ewc: P 0.60 with a tight interval, against the paper's 0.20
    for seed, p in ((0, 0.60), (1, 0.61), (2, 0.59)):
        make_run(root, "ewc", "cw10", seed, TOY, [[0, 0], [p, 0], [p, p]])
    make_run(root, "dgr", "cw10", 0, TOY, [[0, 0], [0.3, 0], [0.3, 0.3]])  # one seed: P 0.3 as the paper, F not
    make_run(root, "cod-norehearsal", "cw10", 0, TOY, [[0, 0], [0.9, 0], [0.1, 0.3]])  # P 0.20: the paper's
    make_run(root, "mine", "cw10", 0, TOY, [[0, 0], [0.5, 0], [0.5, 0.5]])  # no paper row
    assert res.main([str(root), "--vs-paper", "cw10"]) == 0
    out = capsys.readouterr().out
    rows = {r.split(" | ")[0].lstrip("| "): r for r in out.splitlines()[4:]}
    assert out.startswith("**cw10** beside the CoD paper (success, 2 tasks)")
    assert rows["cod"].endswith("| reproduced |") and "| 0.98 |" in rows["cod"]
    assert rows["ewc"].endswith("| not reproduced: P, F |")  # F 0.00 against the paper's 0.80 too
    assert rows["dgr"].endswith("| one seed: off in F (-0.70) |")
    assert rows["cod-norehearsal"].endswith("| one seed: at the paper's (P only) |")  # the paper's ablation: P
    assert rows["mine"].endswith("| no paper number |")
    # the paper value inside a wide interval but beyond the tolerance: no contradiction, no confirmation
    wide = {"performance": M.aggregate([0.5, 0.9, 0.7]), "forgetting": M.aggregate([0.8, 0.8, 0.8])}
    assert verdict(wide, 3, {"performance": 0.6, "forgetting": 0.8}, "success") == "within the interval"
    two = {"performance": M.aggregate([0.98, 0.97]), "forgetting": M.aggregate([0.0, 0.0])}
    assert verdict(two, 2, {"performance": 0.98, "forgetting": -0.01}, "success") == "within the tolerance (n = 2)"
    assert verdict(two, 2, {"performance": 0.98}, "success") == "within the tolerance (n = 2) (P only)"


def test_runs_with_denser_curves_are_their_own_group(tmp_path):
    """A rerun of a seed with 5 evaluations per task (same algorithm, config and seed) is not pooled
    with the 1-evaluation runs as a duplicate seed: its group is labelled by its evaluations."""
    root = tmp_path / "runs"
    plain = make_run(root / "a", "alpha", "toy2", 0, TOY, *ALPHA[0])
    dense = make_run(root / "b", "alpha", "toy2", 0, TOY, *ALPHA[0])
    cfg = json.loads((dense / "config.json").read_text())
    cfg["protocol"] = {"evals_per_task": 5}
    (dense / "config.json").write_text(json.dumps(cfg))
    groups = res.group_runs([res.read_run(d) for d in (plain, dense)])
    assert sorted(g.label for g in groups) == ["alpha", "alpha (5 evaluations per task)"]
    assert all(len(g.runs) == 1 for g in groups)
