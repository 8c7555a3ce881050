"""`corl-report --factors`: arms and cells against one base, paired by seed; prefix streams."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from corl_bench import metrics as M
from corl_bench import results as res
from corl_bench.collect import collect_dataset
from corl_bench.harness.runner import RunConfig, run
from corl_bench.results.paired import Pair, machine_mismatches

TASKS = ["hammer-v3", "push-v3", "reach-v3"]


def _run(root: Path, algo: str, seed: int, R, *, tasks=TASKS, version="paper", overrides=(), episodes=5000,
         eval_base=7, steps=100, machine=None, evals_per_task=None, numerics=None):
    k = len(tasks)
    stream = "s3" if k == 3 else "s3-prefix"
    d = root / f"{algo}-{stream}-{version}-{'-'.join(overrides)}-{evals_per_task}-{seed}"
    cfg = {"algo": algo, "stream": stream, "seed": seed, "preset": "cpu", "tasks": tasks, "metric": "success",
           "steps_per_task": steps, "data_version": version,
           "eval_seeds": {"base": eval_base + seed, "per_position": [[eval_base + seed, j] for j in range(k)]},
           "train_data": [{"task": t, "episodes": episodes, "sha256": version} for t in tasks],
           "run_config": {"overrides": list(overrides), "steps_per_task": None, "obs_noise": None,
                          "evals_per_task": evals_per_task}}
    if machine is not None:
        cfg["machine"] = machine
    if numerics is not None:
        cfg["numerics"] = numerics
    res.write_config(d, cfg)
    R = np.asarray(R, float)
    res.write_matrix(d, [{"after_task": a - 1, "eval_task": j, "task_name": tasks[j], "value": float(R[a, j]),
                          "step": a * 100, "episodes": 20} for a in range(k + 1) for j in range(k)])
    return d


BASE = {0: [[0, 0, 0], [1, 0, 0], [0.8, 1, 0], [0.6, 0.9, 1]],    # P 0.833, F (0.4 + 0.1 + 0) / 3
        1: [[0, 0, 0], [1, 0, 0], [0.9, 1, 0], [0.7, 1.0, 0.9]]}   # P 0.867, F (0.3 + 0 + 0) / 3


def test_factor_rows_pair_cells_versions_and_prefixes_with_the_base(tmp_path):
    for seed, R in BASE.items():
        _run(tmp_path, "cod", seed, R)
        _run(tmp_path, "cod", seed, np.asarray(R) * 0.5, overrides=("rehearsal_fraction=0.01",))
        _run(tmp_path, "cod", seed, np.clip(np.asarray(R) - 0.1, 0.0, 1.0), version="small", episodes=50, eval_base=7)
    # a two-task prefix run with 3x the steps, seed 0 only: P 0.9 against the base's (0.8 + 1) / 2
    # after its task 1
    _run(tmp_path, "cod", 0, [[0, 0], [1, 0], [0.8, 1.0]], tasks=TASKS[:2], steps=300)
    runs = [res.read_run(d) for d in res.find_runs([tmp_path])]
    rows = res.factor_rows(runs, "s3@paper", "cod")
    base = rows[0]
    assert base.is_base and base.seeds == (0, 1)
    assert base.means["performance"] == pytest.approx(np.mean([2.5 / 3, 2.6 / 3]))
    by = {(r.stream, r.label): r for r in rows[1:]}
    cell = next(r for (s, lab), r in by.items() if "rehearsal_fraction=0.01" in lab)
    # every cell half the base: the paired difference of P is -P/2 per seed
    d = [-(2.5 / 3) / 2, -(2.6 / 3) / 2]
    assert cell.diffs["performance"][0] == pytest.approx(np.mean(d))
    assert cell.diffs["performance"][1] == pytest.approx(M.t_interval(d))
    small = by[("s3", "cod")]
    assert small.data_episodes == "50" and small.diffs["performance"][0] == pytest.approx(-0.1)
    assert small.diffs["forgetting"][0] == pytest.approx(0.0)
    prefix = by[("s3-prefix@paper", "cod")]
    assert prefix.paired_seeds == (0,)
    assert prefix.diffs["performance"][0] == pytest.approx(0.0)  # 0.9 against the base's 0.9 after task 1
    md = res.factor_markdown(rows, "s3@paper", "cod")
    assert "| **cod (defaults)** (base) | s3@paper | 5000 | 100 | 0,1 |" in md and "(1 paired)" in md
    # the budget is a column: a cell alone in its stream has no sibling to name its steps in the label
    assert prefix.steps_per_task == 300 and "| cod | s3-prefix@paper | 5000 | 300 | 0 (1 paired) |" in md


def test_factor_rows_refuse_different_goals_and_a_missing_base(tmp_path):
    _run(tmp_path, "cod", 0, BASE[0])
    _run(tmp_path, "finetune", 0, BASE[0], eval_base=99)
    runs = [res.read_run(d) for d in res.find_runs([tmp_path])]
    with pytest.raises(res.RunFormatError, match="different goals"):
        res.factor_rows(runs, "s3@paper", "cod")
    with pytest.raises(res.RunFormatError, match="no default-arm run of mas"):
        res.factor_rows(runs, "s3@paper", "mas")


def test_pairs_across_machine_classes_are_named_in_factor_and_paired_tables(tmp_path):
    avx512 = {"cpu": "AMD EPYC", "cpu_isa": "avx2+avx512f", "cpus": 2}
    avx2 = {"cpu": "AMD EPYC", "cpu_isa": "avx2", "cpus": 2}
    for seed, R in BASE.items():
        _run(tmp_path, "cod", seed, R, machine=avx512)
        # seed 0 of the cell on the same class, seed 1 on another: only seed 1 is named
        _run(tmp_path, "finetune", seed, R, machine=avx512 if seed == 0 else avx2,
             numerics={"train": "bf16", "sample": "bf16"})
    _run(tmp_path, "cod", 0, BASE[0], overrides=("rehearsal_fraction=0.01",),
         machine={"cpu": "AMD EPYC", "cpus": 2})
    _run(tmp_path, "cod", 1, BASE[1], overrides=("rehearsal_fraction=0.5",),  # a recorded name carries no markup
         machine={"cpu": "<script>x</script>[a](javascript:y)", "cpu_isa": "avx2", "cpus": 2})
    runs = [res.read_run(d) for d in res.find_runs([tmp_path])]
    rows = res.factor_rows(runs, "s3@paper", "cod")
    by = {r.label: r for r in rows}
    assert by["finetune"].mixed_machines == (
        "s3@paper seed 1 pairs runs of two machine classes: finetune on AMD EPYC [avx2] "
        "against the base on AMD EPYC [avx2+avx512f]",)
    cell = next(r for lab, r in by.items() if "rehearsal_fraction" in lab)
    assert cell.mixed_machines and "only one run recorded" in cell.mixed_machines[0]
    # precision gets one line per kind too, naming the row and its seeds
    assert by["finetune"].mixed_precision == (
        "s3@paper seeds 0, 1 pair different precisions: finetune (train bf16, sample bf16) "
        "against the base (train fp32, sample fp32)",)
    md = res.factor_markdown(rows, "s3@paper", "cod")
    assert "<script" not in md and "](" not in md
    assert md.count("*Machines*:") == 1 and "s3@paper seed 1 pairs runs of two machine classes" in md
    # a run of the same seed with 5 evaluations per task is a cell of its own, not a second default run
    _run(tmp_path, "finetune", 0, BASE[0], machine=avx512, evals_per_task=5)
    runs = [res.read_run(d) for d in res.find_runs([tmp_path])]
    paired = res.paired_markdown(res.pair_runs(runs, "finetune", "cod"))
    assert "*Machines*: s3@paper seed 1 pairs runs of two machine classes: finetune on AMD EPYC [avx2]" in paired
    assert "seed 0 pairs" not in paired
    # one line per kind of mismatch, naming its seeds
    ft1 = next(r for r in runs if r.algo == "finetune" and r.seed == 1)
    cod1 = next(r for r in runs if r.algo == "cod" and r.seed == 1 and not r.overrides)
    lines = machine_mismatches([Pair("s", "cpu", 0, ft1, cod1), Pair("s", "cpu", 1, ft1, cod1)])
    assert lines == ["s seeds 0, 1 pair runs of two machine classes: finetune on AMD EPYC [avx2] "
                     "against cod on AMD EPYC [avx2+avx512f]"]


def test_same_machine_pairs_only_runs_of_one_class_and_names_the_rest(tmp_path, capsys):
    avx512 = {"cpu": "AMD EPYC", "cpu_isa": "avx2+avx512f", "cpus": 2}
    avx2 = {"cpu": "AMD EPYC", "cpu_isa": "avx2", "cpus": 2}
    for seed, R in BASE.items():
        _run(tmp_path, "cod", seed, R, machine=avx512)
        _run(tmp_path, "finetune", seed, np.asarray(R) * (0.5 if seed == 0 else 0.1),
             machine=avx512 if seed == 0 else avx2)
    runs = [res.read_run(d) for d in res.find_runs([tmp_path])]
    ft = next(r for r in res.factor_rows(runs, "s3@paper", "cod", same_machine=True) if r.label == "finetune")
    # only seed 0 is paired: its difference alone, not the mean over both seeds
    assert ft.paired_seeds == (0,) and ft.mixed_machines == ()
    assert ft.diffs["performance"][0] == pytest.approx(-0.5 * 2.5 / 3)
    assert ft.left_out == ("s3@paper seed 1 pairs runs of two machine classes: finetune on AMD EPYC [avx2] "
                           "against the base on AMD EPYC [avx2+avx512f]",)
    assert res.main(["--paired", "finetune,cod", "--same-machine", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| 0 |" in out and "| 1 |" not in out and "*Left out by --same-machine*: s3@paper seed 1" in out
    assert res.main(["--paired", "finetune,cod", str(tmp_path)]) == 0  # without it both seeds pair
    assert "| 1 |" in capsys.readouterr().out
    # no pair of one class at all: one line naming the fix; the flag alone is refused
    only = tmp_path / "only"
    _run(only, "cod", 1, BASE[1], machine=avx512)
    _run(only, "finetune", 1, BASE[1], machine=avx2)
    assert res.main(["--paired", "finetune,cod", "--same-machine", str(only)]) == 2
    assert "drop --same-machine" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        res.main(["--same-machine", str(tmp_path)])


def test_a_group_label_names_a_cell_as_the_base(tmp_path, monkeypatch):
    for seed, R in BASE.items():
        _run(tmp_path, "cod", seed, R)
        _run(tmp_path, "cod", seed, np.asarray(R) * 0.5, overrides=("rehearsal_fraction=0.01",))
        _run(tmp_path, "finetune", seed, np.asarray(R) * 0.2)
    runs = [res.read_run(d) for d in res.find_runs([tmp_path])]
    rows = res.factor_rows(runs, "s3@paper", "cod (rehearsal_fraction=0.01)")
    assert rows[0].is_base and rows[0].label == "cod (rehearsal_fraction=0.01)"
    by = {r.label: r for r in rows[1:]}
    # the default arm against the half-size cell: +P/2 per seed; finetune (0.2 P) against it: -0.3 P
    assert by["cod (defaults)"].diffs["performance"][0] == pytest.approx(np.mean([2.5 / 6, 2.6 / 6]))
    assert by["finetune"].diffs["performance"][0] == pytest.approx(np.mean([-0.3 * 2.5 / 3, -0.3 * 2.6 / 3]))
    with pytest.raises(res.RunFormatError, match="give a group's label: cod \\(defaults\\)"):
        res.factor_rows(runs, "s3@paper", "cod (rehearsal_fraction=0.5)")
    # two groups under one label: the base would be a guess, so it is refused
    from corl_bench.results import factors

    def alike(rs):
        groups = res.group_runs(rs)
        for g in groups:
            if g.algo == "cod":
                g.label = "cod (x)"
        return groups
    monkeypatch.setattr(factors, "group_runs", alike)
    with pytest.raises(res.RunFormatError, match="2 groups have that label"):
        res.factor_rows(runs, "s3@paper", "cod (x)")


def test_factors_through_the_command_line_and_marked_docs(tmp_path, capsys, monkeypatch):
    for seed, R in BASE.items():
        _run(tmp_path / "r", "cod", seed, R)
        _run(tmp_path / "r", "finetune", seed, np.asarray(R) * 0.2)
    assert res.main(["--factors", "s3@paper:cod", str(tmp_path / "r")]) == 0
    assert "| finetune | s3@paper | 5000 | 100 | 0,1 (2 paired) |" in capsys.readouterr().out
    assert res.main(["--factors", "nocolon", str(tmp_path / "r")]) == 2
    assert "STREAM:ALGO" in capsys.readouterr().err
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- corl-report: --factors s3@paper:cod r -->\nold\n<!-- /corl-report -->\n")
    monkeypatch.chdir(tmp_path)
    assert res.main(["--update-docs", str(doc)]) == 0
    assert "| finetune |" in doc.read_text() and res.main(["--check-docs", str(doc)]) == 0


def test_a_prefix_stream_trains_as_the_full_stream_does_up_to_its_last_task(tmp_path):
    """The steps cell of the paper-scale experiment runs on cw10's first five tasks and is paired
    with the full cw10 run after its task 4: that is exact only because a run on the first k
    tasks of a stream trains and evaluates bit for bit as the full stream's run does up to task
    k - 1 (same seeds, same data order, same goals)."""
    data = tmp_path / "data"
    for t in ("push-v3", "window-close-v3", "reach-v3"):
        collect_dataset(t, "expert", episodes=3, root=data, progress=False)
    out = {}
    for stream in ("push-v3,window-close-v3", "push-v3,window-close-v3,reach-v3"):
        cfg = RunConfig(algo="cod", stream=stream, preset="smoke", steps_per_task=6, eval_episodes=1,
                        data_root=str(data), out=str(tmp_path / "runs"))
        d = run(cfg, progress=False)
        logs = [json.loads(x) for x in (d / "log.jsonl").read_text().splitlines() if '"update"' in x]
        out[stream.count(",") + 1] = (res.read_run(d), logs)
    two, three = out[2], out[3]
    assert two[1] == [e for e in three[1] if e["task"] < 2]
    np.testing.assert_array_equal(two[0].matrix, three[0].matrix[:3, :2])
