"""A researcher's kit II: progress that counts evaluations, tracking by task name, experiment files."""

from __future__ import annotations

import io
import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from corl_bench.collect import collect_dataset
from corl_bench.config import to_dict
from corl_bench.harness.cli import main as run_main
from corl_bench.harness.identity import run_identity
from corl_bench.harness.runner import RunConfig, resume, run

TASKS = ("push-v3", "window-close-v3")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    r = tmp_path_factory.mktemp("kit2data")
    for t in TASKS:
        collect_dataset(t, "expert", episodes=2, root=r, progress=False)
    return r


def _fake_run(tmp_path: Path, n: int = 2, steps: int = 100, eval_steps=(50, 100), **state):
    """What `RunProgress` reads of a `Run`, without environments."""
    st = {"task": 0, "step_in_task": 0, "global_step": 0, "phase": "start", "start": [], "wall_time_s": 0.0, **state}
    return SimpleNamespace(cfg=SimpleNamespace(algo="cod", seed=0, stream="cw2"), state=st, n=n, steps_per_task=steps,
                           eval_steps=list(eval_steps), algo=SimpleNamespace(trains_jointly=False), dir=tmp_path,
                           stream=SimpleNamespace(task_names=["hammer-v3", "push-wall-v3"][:n], metric="success"),
                           evaluator=SimpleNamespace(observer=None))


# ------------------------------------------------------------------------------------------- progress
def test_the_schedule_counts_every_evaluation_and_what_a_checkpoint_has_done():
    from corl_bench.harness.progress import RunSchedule

    s = RunSchedule(n_tasks=2, steps_per_task=100, eval_steps=(50, 100))
    assert s.total_evals() == (1 + 2 * 2, 2)  # the start, 2 per task of every position; each p_i(start)
    mid = {"task": 1, "step_in_task": 50, "phase": "train", "start": [{"eval_task": 0}, {"eval_task": 1}]}
    assert s.done_evals(mid) == (1 + 2 + 1, 2)
    assert RunSchedule(2, 100, (100,), trains_jointly=True).total_evals() == (3, 1)  # p_1(start) is reused


def test_the_time_left_includes_the_evaluations_still_to_come(tmp_path):
    from corl_bench.harness.progress import RunProgress

    p = RunProgress(_fake_run(tmp_path, task=0, step_in_task=50, global_step=50, phase="train",
                              start=[{"eval_task": 0}]), disable=True)
    p.train_s, p.train_steps = 1.0, 100  # 10 ms a step
    p.eval_times = {"full": [20.0], "single": [2.0]}
    # 150 steps (1.5 s) + 3 full evaluations (60 s) + one p_1(start) (2 s)
    assert p.seconds_left() == pytest.approx(150 * 0.01 + 3 * 20.0 + 2.0)
    assert p.status()["evals_done"] == 3 and p.status()["evals_total"] == 7  # the start, p_0(start), step 50


def test_piped_progress_is_plain_uncut_lines_saying_task_phase_and_the_mean_over_trained_tasks(tmp_path):
    from corl_bench.harness.progress import RunProgress

    out = io.StringIO()
    fake = _fake_run(tmp_path)
    p = RunProgress(fake, stream=out)
    assert fake.evaluator.observer is p
    p.eval_begun([0, 1], 2, every=True)
    first = out.getvalue()
    assert "eval before training" in first and "hammer-v3" in first
    p.eval_ended([0, 1], None)
    fake.state.update(phase="train")
    for _ in range(5):
        p.update(1)  # within 30 s of the last line: no new line
    p.log({"event": "update", "step": 5, "task": 0, "loss": 0.5})
    p.log({"event": "eval", "step": 50, "task": 0, "values": [0.8, 0.0]})  # task 1 not trained yet
    p.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == 2
    last = lines[-1]
    assert "success so far 0.80" in last and "loss 0.5" in last and "train" in last and "left" in last
    assert len(last) > 100  # whole: not cut to a 100-column bar


def test_jobs_shows_every_running_run(tmp_path):
    from corl_bench.harness.progress import JobsProgress, RunProgress, write_status

    dirs = []
    for k in range(2):
        d = tmp_path / f"r{k}"
        d.mkdir()
        fake = _fake_run(d)
        fake.cfg.seed = k
        write_status(d / "progress.json", RunProgress(fake, disable=True).status())
        dirs.append(d)
    out = io.StringIO()
    jp = JobsProgress(dirs + [tmp_path / "not-started"], stream=out)
    jp.poll()
    text = out.getvalue()
    assert "0/3 runs done, 2 running" in text and "seed 0" in text and "seed 1" in text
    assert "eval before training" not in text or "cod on cw2" in text


def test_a_real_run_counts_its_evaluations_and_records_its_experiment_file(data, tmp_path, capsys):
    """Before: the bar counted training steps only (`20/20` while evaluations were still to run)."""
    f = tmp_path / "exp.toml"
    f.write_text(f'algorithms = ["finetune"]\nstreams = "{",".join(TASKS)}"\npreset = "smoke"\n'
                 f'steps-per-task = 10\neval-episodes = 1\ndata-root = "{data}"\nset = {{ lr = "0.002" }}\n')
    assert run_main(["--config", str(f), "--out", str(tmp_path / "runs")]) == 0
    err = capsys.readouterr().err
    last = [ln for ln in err.splitlines() if ln.startswith("finetune on")][-1]
    assert "100%" in last and "evaluations 5/5" in last and "\r" not in err
    d = tmp_path / "runs" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    cfg = json.loads((d / "config.json").read_text())
    exp = cfg["run_config"]["experiment"]
    assert exp["path"] == str(f.resolve()) and exp["text"] == f.read_text() and len(exp["sha256"]) == 64
    assert cfg["run_config"]["overrides"] == ["lr=0.002"] and cfg["algo_config"]["lr"] == 0.002
    assert not (d / "progress.json").exists()


# ------------------------------------------------------------------------------------------- tracking
def test_scalars_are_named_by_task_with_a_mean_over_trained_tasks_and_no_bookkeeping():
    from corl_bench.harness.tracking import scalars

    tasks = ["hammer-v3", "push-wall-v3", "faucet-close-v3"]
    ev = dict(scalars({"event": "eval", "step": 20, "task": 1, "after_task": 1, "values": [0.5, 1.0, 0.0],
                       "env_steps": 40, "seconds": 2.0}, tasks))
    assert ev == {"eval/success/hammer-v3": 0.5, "eval/success/push-wall-v3": 1.0, "eval/success/faucet-close-v3": 0.0,
                  "eval/success/mean_trained": 0.75, "eval/seconds": 2.0}
    st = dict(scalars({"event": "eval_start", "step": 20, "task": 2, "value": 0.25, "reused": True, "env_steps": 0,
                       "seconds": 0.0}, tasks))
    assert st == {"eval_start/success/faucet-close-v3": 0.25}  # one series per task; `reused` is bookkeeping
    up = dict(scalars({"event": "update", "step": 10, "task": 0, "loss": 1.5, "bc_loss": 1.5, "lr": 1e-3}, tasks))
    assert up == {"update/loss": 1.5, "update/lr": 1e-3}  # BC's bc_loss is its loss
    done = dict(scalars({"event": "done", "step": 30, "seed": 0, "n_tasks": 3, "performance": 0.4}, tasks))
    assert done == {"done/performance": 0.4}
    assert not dict(scalars({"event": "resume", "step": 10, "task": 0, "step_in_task": 10}, tasks))


def test_optimizer_stats_are_the_learning_rate_and_the_gradient_norm_of_the_last_step():
    import torch

    from corl_bench.harness.tracking import optimizer_stats

    net = torch.nn.Linear(3, 2)
    algo = SimpleNamespace(network=net, optimizer=torch.optim.Adam(net.parameters(), lr=3e-4))
    net(torch.ones(4, 3)).pow(2).sum().backward()
    expected = torch.sqrt(sum(p.grad.pow(2).sum() for p in net.parameters()))
    stats = optimizer_stats(algo)
    assert stats["lr"] == 3e-4 and stats["grad_norm"] == pytest.approx(float(expected), rel=1e-6)
    assert optimizer_stats(SimpleNamespace()) == {}


def test_a_tracker_skips_what_it_logged_before_a_resume(tmp_path):
    from corl_bench.harness.tracking import Tracker

    class Memory(Tracker):
        def __init__(self, folder):
            super().__init__(folder, {"tasks": ["a"], "metric": "success"})
            self.written = []

        def write(self, record, values):
            self.written.append((record["event"], record["step"]))

    recs = [{"event": "eval", "step": 0, "task": -1, "values": [0.0]}, {"event": "update", "step": 10, "loss": 1.0},
            {"event": "update", "step": 20, "loss": 1.0}, {"event": "eval", "step": 20, "task": 0, "values": [1.0]}]
    first = Memory(tmp_path)
    for r in recs[:3]:
        first.log(r)
    again = Memory(tmp_path)  # resumed from the checkpoint at step 10: steps 20.. are redone
    for r in [{"event": "resume", "step": 10}, *recs[2:]]:
        again.log(r)
    assert first.written == [("eval", 0), ("update", 10), ("update", 20)]
    assert again.written == [("eval", 20)]


def test_tensorboard_after_a_resume_has_each_step_once_by_task_with_lr_grad_norm_and_step_time(data, tmp_path):
    """Before: scalars by position (eval/values/0), and the steps redone after a resume logged twice."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = RunConfig(algo="finetune", stream=",".join(TASKS), preset="smoke", steps_per_task=20, eval_episodes=1,
                    checkpoint_every=5, data_root=str(data), out=str(tmp_path), tensorboard=True,
                    stop_after_steps=28)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, progress=False)
    d = resume(cfg.run_dir(), progress=False)
    acc = EventAccumulator(str(d / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"eval/success/push-v3", "eval/success/window-close-v3", "eval/success/mean_trained",
            "eval_start/success/window-close-v3", "update/lr", "update/grad_norm", "update/step_time_s",
            "done/performance"} <= tags
    assert not any("/values/" in t or t in ("done/seed", "done/n_tasks", "eval_start/reused") for t in tags)
    for tag in tags:
        steps = [e.step for e in acc.Scalars(tag)]
        assert len(steps) == len(set(steps)), tag  # nothing logged twice
    assert [e.step for e in acc.Scalars("update/loss")] == [10, 20, 30, 40]


def test_wandb_is_online_when_logged_in_and_groups_seeds(tmp_path):
    from corl_bench.harness.tracking import wandb_mode, wandb_settings

    assert wandb_mode({"HOME": str(tmp_path)}) == "offline"
    assert wandb_mode({"WANDB_MODE": "disabled", "WANDB_API_KEY": "k"}) == "disabled"
    assert wandb_mode({"WANDB_API_KEY": "k"}) == "online"
    (tmp_path / ".netrc").write_text("machine api.wandb.ai\n  login user\n  password secret\n")
    (tmp_path / ".netrc").chmod(0o600)
    assert wandb_mode({"HOME": str(tmp_path)}) == "online"
    cfg = {"algo": "cod", "stream": "cw10", "preset": "cpu", "data_version": "paper", "seed": 1,
           "run_config": {"algo": "cod", "stream": "cw10", "seed": 1, "preset": "cpu", "data_version": "paper",
                          "name": "cw10@paper/cod/rehearsal_every2/cpu-seed1"}}
    s = wandb_settings(cfg, {})
    assert s["group"] == "cw10@paper/cod/rehearsal_every2/cpu" and s["name"].startswith("cw10@paper/")
    assert s["project"] == "corl-bench" and s["entity"] is None
    assert {"cod", "cw10", "cpu", "data-paper"} <= set(s["tags"])
    s = wandb_settings(cfg, {"WANDB_PROJECT": "p", "WANDB_ENTITY": "e", "WANDB_RUN_GROUP": "g", "WANDB_TAGS": "x,y"})
    assert (s["project"], s["entity"], s["group"]) == ("p", "e", "g") and {"x", "y"} <= set(s["tags"])


def test_wandb_options_go_with_wandb(capsys, tmp_path):
    assert run_main(["--algo", "finetune", "--wandb-project", "p", "--out", str(tmp_path)]) == 2
    assert "--wandb-project goes with --wandb" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ experiment files
def _yaml(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "exp.yaml"
    f.write_text(text)
    return f


def test_print_lists_the_runs_of_a_file_and_runs_nothing(data, tmp_path, capsys):
    f = _yaml(tmp_path, f"algorithms: [finetune, il-rehearsal]\nstreams: {TASKS[0]}\nseeds: [0, 1]\npreset: smoke\n"
                        f"data-root: {data}\nout: {tmp_path / 'runs'}\n")
    assert run_main(["--config", str(f), "--print"]) == 0
    out = capsys.readouterr().out
    assert "4 run(s), 4 new" in out and "nothing was run" in out
    assert f"{tmp_path / 'runs'}/push-v3/il-rehearsal/smoke-seed1" in out
    assert not (tmp_path / "runs").exists()


def test_the_command_line_overrides_the_file(data, tmp_path, capsys):
    f = _yaml(tmp_path, f"algo: finetune\nstream: {TASKS[0]}\nseeds: 0-2\npreset: smoke\ndata-root: {data}\n"
                        "set: {lr: 0.5, batch_size: 8}\n")
    assert run_main(["--config", str(f), "--seeds", "2", "--set", "lr=0.1", "--out", str(tmp_path / "r"),
                     "--print"]) == 0
    out = capsys.readouterr().out
    assert "1 run(s)" in out and "seed 2" in out and "--set lr=0.1 batch_size=8" in out


@pytest.mark.parametrize("text, words", [
    ("algoritms: [cod]\n", ["unknown key 'algoritms'", "did you mean algorithms"]),
    ("resume: runs/x\n", ["unknown key 'resume'", "one run directory"]),
    ("jobs: two\n", ["key 'jobs' takes an integer"]),
    ("launcher: rey\n", ["key 'launcher' is one of local, ray", "did you mean ray"]),
    ("algo: [cod\n", ["not valid YAML at line"]),
    ("- cod\n", ["must hold a mapping"]),
])
def test_a_bad_file_is_one_line_with_close_matches(tmp_path, capsys, text, words):
    f = _yaml(tmp_path, text)
    assert run_main(["--config", str(f), "--print"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)


def test_the_headline_file_names_the_leaderboard_runs():
    from corl_bench.algorithms import get_algorithm
    from corl_bench.harness.cli import _parser
    from corl_bench.harness.experiment import file_argv

    parser = _parser()
    argv, record = file_argv(Path(__file__).parent.parent / "configs" / "cw10-paper-headline.yaml", parser)
    args = parser.parse_args(argv)
    algos = args.algo.split(",")
    assert algos == ["cod", "cod-norehearsal", "il-rehearsal", "packnet", "multitask", "finetune", "der", "agem", "si",
                     "ewc", "l2", "vcl", "dgr", "tdgr", "cril"]
    for a in algos:
        get_algorithm(a)
    assert (args.stream, args.data_version, args.preset, args.seeds) == ("cw10", "paper", "cpu", "0,1,2")
    assert len(record["sha256"]) == 64


def test_a_plain_runs_identity_is_unchanged_and_the_file_is_outside_it():
    """The identity of a plain run as the code before experiment files computed it: runs resume by it."""
    plain = RunConfig(algo="finetune", stream="push-v3", preset="smoke")
    ident = run_identity(to_dict(plain), {"lr": 0.001}, {"steps_per_task": 20}, ["abc"])
    assert ident["hash"] == "c1c112f808a54b736619e214866e15b3acac40852dea3138b8f9d3b33b2a3437"
    from_file = RunConfig(algo="finetune", stream="push-v3", preset="smoke",
                          experiment={"path": "/x.yaml", "sha256": "0" * 64, "text": "algo: finetune\n"})
    assert run_identity(to_dict(from_file), {"lr": 0.001}, {"steps_per_task": 20}, ["abc"])["hash"] == ident["hash"]


def test_the_paper_preset_is_the_authors_schedule():
    """Before: --preset paper trained 100,000 steps per task and evaluated 10 episodes, while the
    authors run 500,000 micro-batches of 32 (250,000 optimizer steps of 64 windows), 30 episodes."""
    from cod.agent import CoD
    from corl_bench.harness.runner import PROTOCOLS

    paper, cod = PROTOCOLS["paper"], CoD.presets()["paper"]
    assert (paper.steps_per_task, paper.eval_episodes, paper.evals_per_task) == (250_000, 30, 10)
    assert (cod.steps_per_task, cod.batch_size, cod.grad_accum) == (250_000, 32, 2)
    assert cod.steps_per_task * cod.grad_accum == 500_000
