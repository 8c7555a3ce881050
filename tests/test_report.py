"""The run-directory format (writers/readers) and `corl-report`, on run dirs made up here."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from corl_bench import metrics as M
from corl_bench import results as res

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
STEPS = 100  # steps per task; curves evaluate at mid-window and end of window


def _config(algo, stream, seed, tasks, metric="success", preset="smoke"):
    return {"algo": algo, "stream": stream, "seed": seed, "preset": preset, "tasks": list(tasks),
            "metric": metric, "steps_per_task": STEPS, "algo_config": {"lr": 3e-4}}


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


def make_run(root, algo, stream, seed, tasks, R, mids=None, metric="success", summary=True):
    d = Path(root) / f"{algo}_{stream}_s{seed}"
    res.write_config(d, _config(algo, stream, seed, tasks, metric))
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
            make_run(root / algo, algo, "toy2", seed, TOY, R, mids)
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
    """The rows (lists of cells) of the markdown table under `## heading`."""
    block = md.split(f"## {heading}", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in block.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]], lines[0]


def test_report_markdown_csv_and_plots(runs, tmp_path, capsys):
    root, ref = runs
    out = tmp_path / "report"
    assert res.main([str(root), "--out", str(out), "--decimals", "3", "--reference", str(ref)]) == 0
    md = capsys.readouterr().out
    assert (out / "leaderboard.md").read_text() == md

    rows, header = _table_rows(md, "toy2 (success, 2 tasks)")
    assert header.replace(" ", "") == "|algorithm|seeds|P|FT|F|P+FT-F|CWFT|wall(min)|"
    assert rows[0][-1] == "0.2 ± 0.0"  # every toy run's summary says 12.5 s
    # alpha: P mean(0.9, 0.8) = 0.85, std (ddof 1) = 0.1 / sqrt(2) = 0.0707
    #        FT mean(0, 0.1) = 0.05 ± 0.071; F mean(0.1, 0.2) = 0.15 ± 0.071; total mean(0.8, 0.7) = 0.75
    #        CW FT: seed 0 AUCs (0.8, 0.7) vs refs (0.5, 0.8): ((0.3/0.5) + (-0.1/0.2)) / 2 = 0.05
    #               seed 1 AUCs (0.7, 0.8): ((0.2/0.5) + 0) / 2 = 0.2 -> 0.125 ± 0.15/sqrt(2) = 0.106
    # beta:  P mean(0.65, 0.55) = 0.6 ± 0.071; FT 0 ± 0; F 0.15 ± 0.071; total mean(0.55, 0.35) = 0.45 ± 0.141
    # sorted by total score: alpha first
    assert rows[0][:6] == ["alpha", "2", "0.850 ± 0.071", "0.050 ± 0.071", "0.150 ± 0.071", "0.750 ± 0.071"]
    assert rows[0][6] == "0.125 ± 0.106"
    assert rows[1][:6] == ["beta", "2", "0.600 ± 0.071", "0.000 ± 0.000", "0.150 ± 0.071", "0.450 ± 0.141"]
    assert len(rows) == 2

    rows, header = _table_rows(md, "toy-dir-2 (return, 2 tasks)")
    assert "mean return" in header
    # mean return: seed 0 (100 + 300) / 2 = 200, seed 1 300 -> 250 ± 100 / sqrt(2) = 70.711
    assert rows == [["alpha", "2", "250.000 ± 70.711", "0.2 ± 0.0"]]

    rows, header = _table_rows(md, "Overview")
    assert header.replace(" ", "") == "|algorithm|toy-dir-2|toy2|"
    assert rows == [["alpha", "250.000 ± 70.711", "0.750 ± 0.071"], ["beta", "", "0.450 ± 0.141"]]

    with open(out / "leaderboard.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    by = {(r["algo"], r["stream"]): r for r in table}
    assert set(by) == {("alpha", "toy2"), ("beta", "toy2"), ("alpha", "toy-dir-2")}
    a = by[("alpha", "toy2")]
    assert a["n_seeds"] == "2" and a["seeds"] == "0;1" and a["metric_kind"] == "success"
    assert float(a["performance_mean"]) == pytest.approx(0.85)
    assert float(a["performance_std"]) == pytest.approx(0.1 / math.sqrt(2))
    assert float(a["total_score_mean"]) == pytest.approx(0.75)
    assert float(a["bwt_mean"]) == pytest.approx(-0.3)  # (-0.2, -0.4): only position 0 counts
    assert float(a["cw_ft_mean"]) == pytest.approx(0.125)
    assert float(a["performance_ci_low"]) <= 0.85 <= float(a["performance_ci_high"])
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
    rows, header = _table_rows(md, "toy2 (success, 2 tasks)")
    assert "CW FT" not in header
    # one alpha seed: the mean alone (P 0.9, total 0.8); default 2 decimals
    assert rows[0][:3] == ["alpha", "1", "0.90"] and rows[0][5] == "0.80"
    assert rows[1][:3] == ["beta", "2", "0.60 ± 0.07"]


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

    monkeypatch.setattr(res.pq, "write_table", broken)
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
    rows, _ = _table_rows(capsys.readouterr().out, "toy2 (success, 2 tasks)")
    # P = (0.9 + 1) / 2 = 0.95 and (0.2 + 1) / 2 = 0.6
    assert [r[:3] for r in rows] == [["alpha (paper)", "1", "0.95"], ["alpha (smoke)", "1", "0.60"]]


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
    rows, header = _table_rows(md, "toy-dir-2 (return normalized by the training data's mean return, 2 tasks)")
    assert "P" in header and "F" in header and "mean return" in header
    # normalized matrix [[0, 0], [0.5, 0], [1, 1]]: P 1, F_0 = 0.5 - 1 = -0.5 (F = mean over positions)
    cells = dict(zip([c.strip() for c in header.strip("|").split("|")], rows[0]))
    assert float(cells["P"]) == pytest.approx(1.0)
    assert float(cells["F"]) == pytest.approx(M.forgetting(np.array([[0, 0], [0.5, 0], [1, 1]])))
    assert float(cells["mean return"]) == pytest.approx(6.75)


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
