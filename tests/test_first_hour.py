"""What a new user meets in the first hour: corl-run says what it will do and lists every missing
dataset with one command, writing nothing; bad arguments fail in one line before any work;
corl-collect says size and time first; --help shows the defaults; the docs state their facts."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from corl_bench.collect import collect_dataset
from corl_bench.collect.cli import _partial_state, dataset_size
from corl_bench.collect.cli import build_parser as collect_parser
from corl_bench.collect.cli import main as collect_main
from corl_bench.collect.collector import default_episodes
from corl_bench.data.format import read_metadata
from corl_bench.harness import cli
from corl_bench.harness.launch import MissingData, collect_commands
from corl_bench.harness.runner import CPU_STEPS_PER_TASK
from corl_bench.quickstart import main as quickstart_main
from corl_bench.streams import NAMED_STREAMS

REPO = Path(__file__).resolve().parents[1]


def test_corl_run_alone_says_what_it_will_do_lists_every_missing_dataset_and_writes_nothing(
        tmp_path, isolated_cache, capsys):
    out = tmp_path / "runs"
    assert cli.main(["--algo", "finetune", "--out", str(out)]) == 2
    captured = capsys.readouterr()
    # the paper data version by default (Hardening III / Table 1 issue), made by the plain corl-collect
    assert "cw10 (10 tasks, expert data, data version paper)" in captured.out
    assert "defaults: stream cw10, preset cpu" in captured.out
    budget = f"preset cpu: {CPU_STEPS_PER_TASK:,} gradient steps per task, 20 evaluation episodes per task"
    assert budget in captured.out
    cw10 = NAMED_STREAMS["cw10"][0]
    missing_line = next(ln for ln in captured.err.splitlines() if ln.strip().startswith("missing (10)"))
    assert all(f"{t}/expert" in missing_line for t in cw10)  # every one, not only the first
    assert "    corl-collect --stream cw10\n" in captured.err and "--collect 50" in captured.err
    assert "5,000 episodes per dataset, about 180 MB each" in captured.err
    assert not out.exists() and not (isolated_cache / "datasets").exists()  # nothing created


def test_the_missing_data_hint_sizes_the_version_asked(tmp_path, isolated_cache, capsys):
    """`--data-version small` asks for 50-episode data: the hint sizes that, not the paper's counts."""
    assert cli.main(["--algo", "finetune", "--stream", "push-wall-v3", "--data-version", "small",
                     "--out", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert "the small version's size: 50 episodes per dataset" in err and "the paper's size" not in err
    assert "corl-collect --env push-wall-v3 --quality expert --data-version small" in err


def test_collect_commands_cover_a_stream_or_name_the_tasks():
    p = Path("x")
    cw4 = [MissingData(t, "medium", p) for t in NAMED_STREAMS["cw4"][0]]
    assert collect_commands(cw4) == ["corl-collect --stream cw4"]
    assert collect_commands([MissingData(t, "expert", p) for t in NAMED_STREAMS["cw4"][0]]) == \
        ["corl-collect --stream cw4 --quality expert"]
    some = [MissingData("push-v3", "expert", p), MissingData("reach-v3", "expert", p),
            MissingData("push-v3", "medium", p, problem="damaged")]
    assert collect_commands(some, "/data") == [
        "corl-collect --env push-v3,reach-v3 --quality expert --out /data --force",
        "corl-collect --env push-v3 --quality medium --out /data --force"]


def test_an_unreadable_dataset_is_named_before_anything_is_written(tmp_path, capsys):
    data = tmp_path / "data"
    (data / "push-v3").mkdir(parents=True)
    (data / "push-v3" / "expert.hdf5").write_bytes(b"not an hdf5 file")
    collect_dataset("window-close-v3", "expert", episodes=2, root=data, progress=False)
    out = tmp_path / "runs"
    rc = cli.main(["--stream", "push-v3,reach-v3,window-close-v3", "--preset", "smoke", "--data-root", str(data),
                   "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "missing (1): reach-v3/expert" in err and "unreadable: push-v3/expert" in err
    assert "2 of the 3 datasets" in err and "present (1): window-close-v3/expert (2 episodes)" in err
    assert f"corl-collect --env push-v3,reach-v3 --quality expert --out {data} --force" in err
    assert not out.exists()


def test_collect_flag_makes_the_missing_datasets_then_runs_once_per_seed(tmp_path, capsys):
    data, out = tmp_path / "data", tmp_path / "runs"
    args = ["--stream", "reach-v3", "--preset", "smoke", "--steps-per-task", "2", "--eval-episodes", "1",
            "--seeds", "1,1", "--data-root", str(data), "--out", str(out), "--collect", "2", "--no-progress"]
    assert cli.main(args) == 0
    text = capsys.readouterr().out
    assert "1 run(s): finetune on reach-v3 (1 task, expert data), seeds 1" in text
    assert "collecting 1 dataset(s) first, 2 episodes each" in text
    assert read_metadata(data / "reach-v3" / "expert.hdf5")["episodes"] == 2
    assert [p.parent.name for p in out.rglob("metrics.json")] == ["smoke-seed1"]
    log = (out / "reach-v3" / "finetune" / "smoke-seed1" / "log.jsonl").read_text().splitlines()
    assert sum(json.loads(x)["event"] == "done" for x in log) == 1  # --seeds 1,1 ran the directory once


@pytest.mark.parametrize("argv,expected", [
    (["--algos", "codd"], "unknown algorithm 'codd'. Did you mean: cod"),
    (["--algos", "finetune", "--seeds", "0,x"], "--seeds '0,x': 'x' is not a seed"),
    (["--episodes", "0"], "--episodes must be >= 1"),
    (["--jobs", "0"], "--jobs must be >= 1"),
    (["--stream", "cw11"], "unknown stream 'cw11'. Did you mean: cw10"),
])
def test_quickstart_bad_arguments_fail_in_one_line_before_collecting(argv, expected, tmp_path, isolated_cache,
                                                                     capsys):
    assert quickstart_main([*argv, "--out", str(tmp_path / "runs"), "--no-progress"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("corl-quickstart: error: ") and expected in lines[0]
    assert "Traceback" not in captured.err and captured.out == ""
    assert not (isolated_cache / "datasets").exists() and not (tmp_path / "runs").exists()


def test_quickstart_and_corl_run_share_one_run_layout():
    """The quickstart's runs are where `corl-run --stream quickstart` puts them: one tree, not two."""
    from corl_bench.harness.launch import expand
    from corl_bench.harness.runner import RunConfig

    default_out = next(a.default for a in _quickstart_parser()._actions if a.dest == "out")
    (cfg,) = expand(RunConfig(preset="cpu", out=default_out), ["finetune"], ["quickstart"], [0])
    assert cfg.run_dir() == RunConfig(algo="finetune", stream="quickstart", out="runs").run_dir()


def _quickstart_parser():
    from corl_bench.quickstart import _parser

    return _parser()


def test_corl_collect_says_size_and_time_before_starting(tmp_path, capsys):
    out = tmp_path / "data"
    assert collect_main(["--env", "reach-v3", "--episodes", "10", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    plan, _rest = text.split("wrote ", 1)
    assert "reach-v3/expert: 10 episodes, 2,000 transitions (at most), about 0 MB" in plan
    assert re.search(r"in all about \d+ MB and \d+ s at [\d,]+ env steps/s \(metaworld, scripted\) measured here",
                     plan)
    assert "An interrupt (Ctrl-C) loses at most the chunk in progress" in plan
    path = out / "reach-v3" / "expert.hdf5"
    _n, transitions, mb = dataset_size("reach-v3", "expert", 10)
    assert read_metadata(path)["transitions"] == transitions
    assert abs(path.stat().st_size / 1e6 - mb) / mb < 0.1  # the estimate is the file's size within 10%
    n, transitions, mb = dataset_size("push-wall-v3", "expert")
    assert (n, transitions, round(mb)) == (5000, 1_000_000, 180)
    # kept as it is: nothing to announce
    assert collect_main(["--env", "reach-v3", "--episodes", "10", "--out", str(out), "--no-progress"]) == 0
    assert "to collect" not in capsys.readouterr().out


def test_chunk_size_follows_a_partial_collection_and_is_small(tmp_path, capsys):
    """A resume keeps the chunk size its partial collection started with; a new one gets about 10 s
    of rollouts per chunk (at most 25 episodes), what an interrupt can lose."""
    out = tmp_path / "data"
    partial = out / "reach-v3" / ".partial-expert"
    partial.mkdir(parents=True)
    (partial / "config.json").write_text(json.dumps({"chunk_size": 2}))
    (partial / "chunk-0000000-0000002.npz").write_bytes(b"")
    assert _partial_state(out / "reach-v3" / "expert.hdf5") == (2, 2)
    assert collect_main(["--env", "reach-v3", "--episodes", "3", "--out", str(out), "--no-progress"]) == 0
    assert "chunks of 2 episodes" in capsys.readouterr().out
    assert read_metadata(out / "reach-v3" / "expert.hdf5")["collection"]["chunk_size"] == 2
    assert collect_main(["--env", "push-v3", "--episodes", "3", "--out", str(out), "--no-progress"]) == 0
    assert 1 <= read_metadata(out / "push-v3" / "expert.hdf5")["collection"]["chunk_size"] <= 25


@pytest.mark.parametrize("argv,expected", [
    (["--env", "reach-v3", "--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["--env", "reach-v3", "--workers", "0"], "--workers must be >= 1"),
    (["--env", "reach-v3", "--strength", "1.5", "--quality", "medium"], "--strength must be in [0, 1]"),
    (["--env", "ant-dir-10", "--policy", "scripted"], "ant-dir-10 has no scripted expert"),
])
def test_corl_collect_bad_arguments_fail_in_one_line_before_any_work(argv, expected, tmp_path, capsys):
    assert collect_main([*argv, "--out", str(tmp_path / "d"), "--no-progress"]) == 1
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"corl-collect: {expected}") and captured.out == ""
    assert not (tmp_path / "d").exists()


def test_help_of_every_command_shows_its_defaults():
    text = collect_parser().format_help()
    for opt, default in (("--seed", "(default: 0)"), ("--workers", "(default: 1)"),
                         ("--calibration-episodes", "(default: 30")):
        assert opt in text and default in text
    assert "--chunk-size" in text and "about 10 s of rollouts" in " ".join(text.split())
    assert "180 MB" in " ".join(text.split())
    for exe in (["corl_bench.results"], ["corl_bench.harness.cli"], ["corl_bench.data_cli"],
                ["corl_bench.collect.cli"], ["corl_bench.quickstart"]):
        h = subprocess.run([sys.executable, "-m", *exe, "--help"], capture_output=True, text=True)
        assert h.returncode == 0 and "(default: None)" not in h.stdout and "(default: False)" not in h.stdout, exe


def test_report_folder_is_ignored_by_git():
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    for path in ("report/leaderboard.md", "runs/quickstart/report/leaderboard.tex"):
        r = subprocess.run(["git", "check-ignore", "-q", path], cwd=REPO)
        assert r.returncode == 0, f"{path} is not ignored"


def test_collect_doc_sample_output_matches_the_default_size():
    text = (REPO / "docs" / "collect.md").read_text()
    sample = re.search(r"push-wall-v3/expert: ([\d,]+) episodes, ([\d,]+) transitions", text)
    assert sample is not None
    n, transitions, _mb = dataset_size("push-wall-v3", "expert")
    assert int(sample.group(1).replace(",", "")) == n == default_episodes("push-wall-v3", "expert")
    assert int(sample.group(2).replace(",", "")) == transitions


def _project_texts():
    files = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    for pkg in ("corl_bench", "corl_bench_baselines", "cod", "benchmarks"):
        files += sorted((REPO / pkg).rglob("*.py"))
    return [f for f in files if f.exists()]


@pytest.mark.parametrize("path", _project_texts(), ids=lambda f: f.relative_to(REPO).as_posix())
def test_docs_and_code_state_facts_instead_of_citing_outside_files(path):
    text = path.read_text(encoding="utf-8")
    for pattern in (r"REFERENCE\.md", r"DESIGN\.md", r"\bDESIGN\b,", r"\.\./shared"):
        assert not re.search(pattern, text), f"{path.name} cites {pattern}"


def test_readme_says_where_data_goes_and_shows_no_placeholder_repository():
    text = (REPO / "README.md").read_text()
    assert "$CORL_BENCH_HOME" in text and "~/.cache/corl-bench" in text
    assert "hf://ORG/REPO" not in text and "hf://my-org" not in text
