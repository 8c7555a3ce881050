"""corl-collect: real environments, tiny episode counts, the cache in a tmp dir (conftest)."""

from __future__ import annotations

import importlib.util
import json
import os
import shlex
import signal
import subprocess
import sys
import time
import types

import numpy as np
import pytest

from corl_bench.collect import collect_dataset, collect_many, default_episodes, default_policy
from corl_bench.collect.cli import build_parser
from corl_bench.collect.cli import main as collect_main
from corl_bench.collect.launchers import RAY_MISSING, Job
from corl_bench.collect.policies import PerturbedPolicy, PolicySpec, make_policy
from corl_bench.collect.rollout import run_episode
from corl_bench.data.cache import dataset_path
from corl_bench.data.format import read_dataset, read_metadata
from corl_bench.data.loaders import load_dataset
from corl_bench.envs import episode_seed
from corl_bench.tasks import get_task

ARRAYS = ("observations", "actions", "rewards", "terminals", "timeouts")


def _same_data(a, b) -> None:
    for k in ARRAYS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    for k in ("start", "length", "seed", "return", "success", "final_observations"):
        np.testing.assert_array_equal(a.episode_index[k], b.episode_index[k], err_msg=k)


def test_defaults_follow_the_paper():
    assert default_episodes("push-wall-v3", "expert") == 5000
    assert default_episodes("ant-dir-10", "expert") == 1000
    assert default_episodes("cheetah-dir-forward", "expert") == 999  # the paper's own count per direction
    assert default_episodes("ant-dir-19", "expert") == 999  # and for Ant-dir goal 19
    assert default_episodes("hammer-v3", "medium") == 2000
    assert default_policy("push-wall-v3", "expert") == "scripted"
    assert default_policy("ant-dir-10", "expert") == "sac"
    assert default_policy("ant-dir-10", "random") == "random"


def test_two_metaworld_tasks_and_ant_dir_load_back():
    """Tiny datasets of two Meta-World tasks and one Ant-dir task: shapes, seeds, stats, replay."""
    with pytest.warns(UserWarning, match="push-v3"):
        p1 = collect_dataset("push-v2", "expert", episodes=3, progress=False)
    p2 = collect_dataset("window-close-v3", "expert", episodes=2, progress=False, chunk_size=1)
    p3 = collect_dataset("ant-dir-10", "random", episodes=2, progress=False)
    assert p1 == dataset_path("push-v3", "expert")
    for path, task, n, (d, a) in ((p1, "push-v3", 3, (39, 4)), (p2, "window-close-v3", 2, (39, 4)),
                                  (p3, "ant-dir-10", 2, (27, 8))):
        ds = load_dataset(task, path.stem)
        assert ds.num_episodes == n and ds.obs_dim == d and ds.act_dim == a
        assert ds.observations.dtype == np.float32 and ds.actions.dtype == np.float32
        assert np.all(np.abs(ds.actions) <= 1.0)
        ep = ds.episode_index
        assert list(ep["seed"]) == [episode_seed(0, k) for k in range(n)]
        assert ep["final_observations"].shape == (n, d)
        ends = ep["start"] + ep["length"] - 1
        assert np.all(ds.terminals[ends] | ds.timeouts[ends])
        assert (ds.terminals | ds.timeouts).sum() == n
        np.testing.assert_allclose(ep["return"], [ds.rewards[s:s + m].sum(dtype=np.float64)
                                                  for s, m in zip(ep["start"], ep["length"])], rtol=1e-6)
        meta = ds.metadata
        assert meta["task"] == task and meta["episodes"] == n and meta["transitions"] == ds.num_transitions
        assert meta["statistics"]["mean_success"] == pytest.approx(float(ep["success"].mean()))
        assert meta["statistics"]["return_mean"] == pytest.approx(float(ep["return"].mean()))
    mw = load_dataset("push-v3")
    assert np.all(mw.episode_index["length"] == 200)  # Meta-World: 200 steps, timeouts only
    assert mw.episode_index["success"].all()  # the scripted expert solves push
    # success = ever 1 (it may drop back): the episode flag is the OR of the step flags
    starts, lengths = mw.episode_index["start"], mw.episode_index["length"]
    assert [bool(mw.infos["success"][s:s + m].any()) for s, m in zip(starts, lengths)] == \
        list(mw.episode_index["success"])
    assert read_metadata(p1)["policy"]["kind"] == "scripted"
    # an episode is a pure function of its seed: replay episode 2 alone in a fresh env
    task = get_task("push-v3")
    env = task.make_env(0)
    pol = make_policy(PolicySpec("scripted", task.name), env.action_space.low, env.action_space.high)
    again = run_episode(env, pol, episode_seed(0, 2))
    s = int(starts[2])
    np.testing.assert_array_equal(again.observations, mw.observations[s:s + 200])
    np.testing.assert_array_equal(again.actions, mw.actions[s:s + 200])


def test_existing_valid_dataset_is_kept_unless_force():
    p = collect_dataset("reach-v3", "expert", episodes=1, progress=False)
    sha = read_metadata(p)["sha256"]
    mtime = p.stat().st_mtime_ns
    assert collect_dataset("reach-v3", "expert", episodes=1, progress=False) == p
    assert p.stat().st_mtime_ns == mtime
    collect_dataset("reach-v3", "expert", episodes=1, seed=1, progress=False, force=True)
    assert read_metadata(p)["sha256"] != sha


def test_workers_do_not_change_the_data(tmp_path):
    one = collect_dataset("reach-v3", "expert", episodes=4, chunk_size=1, progress=False, root=tmp_path / "a")
    two = collect_dataset("reach-v3", "expert", episodes=4, chunk_size=1, workers=2, progress=False,
                          root=tmp_path / "b")
    _same_data(read_dataset(one), read_dataset(two))
    assert read_metadata(two)["collection"]["workers"] == 2


def test_successful_only_keeps_the_first_successes_of_the_same_episodes(tmp_path, capsys):
    """push-back's scripted expert fails about a third of its episodes: --successful-only rolls
    episodes out in order until enough succeed and keeps exactly those episodes, byte for byte
    the ones a plain collection of as many episodes holds; the card's command says so."""
    kept_path = collect_dataset("push-back-v3", "expert", episodes=4, chunk_size=2, successful_only=True,
                                progress=False, root=tmp_path / "kept")
    kept = read_dataset(kept_path)
    info = kept.metadata["successful_only"]
    assert kept.num_episodes == 4 and kept.episode_index["success"].all()
    assert info["episodes_tried"] > 4 and info["success_of_tried"] < 1.0 and len(info["kept_episode_indices"]) == 4
    assert "--successful-only" in kept.metadata["command"] and kept.metadata["settings"]["successful_only"] is True
    plain = read_dataset(collect_dataset("push-back-v3", "expert", episodes=info["episodes_tried"], chunk_size=2,
                                         progress=False, root=tmp_path / "plain"))
    assert np.flatnonzero(plain.episode_index["success"])[:4].tolist() == info["kept_episode_indices"]
    kept_again = plain.select_episodes(info["kept_episode_indices"])
    _same_data(kept, kept_again)
    args = build_parser().parse_args(shlex.split(kept.metadata["command"])[1:])
    assert args.successful_only and args.episodes == 4
    # only expert data of a task with a success signal can be filtered by it
    with pytest.raises(ValueError, match="successful_only"):
        collect_dataset("push-back-v3", "medium", episodes=2, successful_only=True, progress=False,
                        root=tmp_path / "x")
    assert collect_main(["--env", "ant-dir-10", "--quality", "expert", "--successful-only", "--no-progress"]) == 1
    assert "--successful-only keeps the expert episodes that succeeded" in capsys.readouterr().err


def test_perturbation_rate_and_identity():
    class Zero:
        def reset(self, rng):
            pass

        def act(self, obs):
            return np.zeros(4)

    lo, hi = -np.ones(4), np.ones(4)
    p0 = PerturbedPolicy(Zero(), 0.0, lo, hi)
    p0.reset(np.random.default_rng(0))
    assert all(np.all(p0.act(None) == 0) for _ in range(100))
    p1 = PerturbedPolicy(Zero(), 1.0, lo, hi)
    rates, replaced = [], 0
    for e in range(400):
        p1.reset(np.random.default_rng(e))
        rates.append(p1.rate)
        replaced += sum(np.any(p1.act(None) != 0) for _ in range(50))
    # rho = min(1, 2u): mean 3/4; the replaced fraction follows the rates
    assert np.mean(rates) == pytest.approx(0.75, abs=0.04)
    assert replaced / (400 * 50) == pytest.approx(np.mean(rates), abs=0.02)
    with pytest.raises(ValueError):
        PerturbedPolicy(Zero(), 1.5, lo, hi)


def test_calibration_tie_goes_to_the_smaller_strength(monkeypatch):
    """Two evaluated strengths equally far from the target (11/20 and 9/20 around 0.5, equal only up
    to float noise, which favours 9/20) are decided by the rule, not by the noise: the smaller."""
    from corl_bench.collect import medium
    from corl_bench.collect.policies import PolicySpec

    table = {0.0: 1.0, 1.0: 0.3, 0.5: 11 / 20, 0.75: 9 / 20}
    monkeypatch.setattr(medium, "success_rate", lambda env, spec, seed, n: table[spec.perturbation])
    cal = medium.calibrate_strength(None, PolicySpec(task="push-v3", kind="scripted"), 0, episodes=20,
                                    target=0.5, tolerance=0.01, iterations=2)
    assert [p[0] for p in cal["trace"]] == [0.0, 1.0, 0.5, 0.75]
    assert abs(11 / 20 - 0.5) > abs(9 / 20 - 0.5)  # the float noise the rule must ignore
    assert cal["strength"] == 0.5 and "a tie to the smaller" in cal["rule"]


def test_medium_dataset_is_calibrated_into_its_band():
    """faucet-close: the scripted expert always succeeds and plain noise does not hurt it
    (success 1.0 at sigma 0.5); the calibrated perturbation brings the dataset into 0.3-0.8."""
    p = collect_dataset("faucet-close-v3", "medium", episodes=10, calibration_episodes=10, progress=False)
    ds = read_dataset(p)
    cal = ds.metadata["calibration"]
    success = float(ds.episode_index["success"].mean())
    assert 0.3 <= success <= 0.8
    assert cal["in_band"] and cal["strength"] > 0
    assert cal["calibrated_success"] == pytest.approx(success)  # same seeds: the dataset is the calibration
    assert cal["trace"][0] == [0.0, 1.0]  # unperturbed expert
    assert ds.metadata["policy"]["perturbation"]["strength"] == cal["strength"]
    # stronger perturbation, lower success (common random numbers)
    by_strength = sorted((s, v) for s, v in cal["trace"])
    assert by_strength[0][1] >= by_strength[-1][1]


def test_random_quality_and_bad_combinations():
    p = collect_dataset("reach-v3", "random", episodes=2, progress=False)
    assert read_metadata(p)["policy"]["kind"] == "random"
    with pytest.raises(ValueError, match="random"):
        collect_dataset("reach-v3", "expert", policy="random", episodes=1, progress=False)
    with pytest.raises(ValueError, match="scripted"):
        collect_dataset("ant-dir-10", "expert", policy="scripted", episodes=1, progress=False)
    with pytest.raises(KeyError, match="Did you mean"):
        collect_dataset("push-wal-v3", "expert", episodes=1, progress=False)


def test_cli_push_wall_v1_as_typed(capsys, isolated_cache):
    rc = collect_main(["--env", "push-wall-v1", "--quality", "expert", "--episodes", "2", "--no-progress"])
    out = capsys.readouterr()
    assert rc == 0
    path = isolated_cache / "datasets" / "push-wall-v3" / "expert.hdf5"
    assert f"wrote {path}" in out.out
    assert "2 episodes, 400 transitions, mean success" in out.out
    assert "push-wall-v1" in out.err and "push-wall-v3" in out.err  # the alias is noted
    assert read_metadata(path)["command"].startswith("corl-collect --env push-wall-v3 --quality expert")


def test_cli_suite_and_all_select_many(capsys, isolated_cache):
    assert collect_main(["--all", "--suite", "cheetah-dir", "--quality", "random", "--episodes", "1",
                         "--no-progress"]) == 0
    out = capsys.readouterr().out
    for name in ("cheetah-dir-forward", "cheetah-dir-backward"):
        assert f"wrote {isolated_cache / 'datasets' / name / 'random.hdf5'}" in out
    with pytest.raises(SystemExit, match="exactly one of"):
        collect_main(["--env", "reach-v3", "--suite", "metaworld"])


def test_cli_help_and_errors(capsys):
    with pytest.raises(SystemExit):
        collect_main(["--help"])
    text = capsys.readouterr().out
    for opt in ("--episodes", "--policy", "--seed", "--workers", "--out", "--force", "--all", "--suite", "--stream",
                "--launcher", "--sac-steps", "--calibration-episodes", "5000"):
        assert opt in text
    assert collect_main(["--env", "nope-v3", "--no-progress"]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert collect_main(["--env", "reach-v3", "--policy", "random", "--quality", "expert", "--no-progress"]) == 1
    if importlib.util.find_spec("ray") is None:
        rc = collect_main(["--env", "reach-v3", "--quality", "random", "--episodes", "1", "--launcher", "ray",
                           "--no-progress"])
        assert rc == 1
        assert RAY_MISSING in capsys.readouterr().err


def test_ray_launcher_with_a_stand_in_module(monkeypatch, tmp_path):
    """The Ray path (remote tasks, get) run through a stand-in `ray` module that executes in-process."""
    calls = []

    class Remote:
        def __init__(self, fn, opts):
            self.fn, self.opts = fn, opts

        def remote(self, *a):
            calls.append((self.fn.__name__, self.opts))
            return self.fn(*a)

    fake = types.ModuleType("ray")
    fake.is_initialized = lambda: False
    fake.init = lambda address=None: calls.append(("init", address))
    fake.remote = lambda **opts: (lambda fn: Remote(fn, opts))
    fake.get = lambda ref: ref
    monkeypatch.setitem(sys.modules, "ray", fake)
    paths = collect_many([Job("reach-v3", "random"), Job("push-v3", "random")], launcher="ray",
                         ray_address="ray://head:10001", episodes=1, policy="random", progress=False,
                         root=tmp_path, workers=1)
    assert [p.parent.name for p in paths] == ["reach-v3", "push-v3"] and all(p.exists() for p in paths)
    assert calls[0] == ("init", "ray://head:10001")
    assert [c for c in calls if c[0] == "_collect_one"] == [("_collect_one", {"num_cpus": 1})] * 2


def test_kill_and_resume_gives_the_uninterrupted_data(tmp_path):
    home = tmp_path / "home"
    env = dict(os.environ, CORL_BENCH_HOME=str(home), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "corl_bench.collect.cli", "--env", "reach-v3", "--episodes", "16",
           "--chunk-size", "2", "--no-progress"]
    partial = home / "datasets" / "reach-v3" / ".partial-expert"
    target = home / "datasets" / "reach-v3" / "expert.hdf5"
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while time.time() < deadline and not list(partial.glob("chunk-*.npz")):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    saved = sorted(partial.glob("chunk-*.npz"))
    assert 1 <= len(saved) < 8, "the run must be killed mid-collection"
    assert not target.exists()  # nothing under the final name
    with pytest.raises(RuntimeError, match="other settings"):  # a different run must not mix into it
        collect_dataset("reach-v3", "expert", episodes=16, chunk_size=2, seed=1, root=home / "datasets",
                        progress=False)
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "resuming reach-v3/expert" in done.stderr
    assert not partial.exists()
    resumed = read_dataset(target)
    assert resumed.num_episodes == 16
    fresh = collect_dataset("reach-v3", "expert", episodes=16, chunk_size=4, progress=False, root=tmp_path / "ref")
    _same_data(resumed, read_dataset(fresh))


SMALL_SAC = {"sac_learning_starts": 100, "sac_checkpoint_every": 250,
             "sac_hyperparameters": {"batch_size": 32, "policy_kwargs": {"net_arch": [32, 32]}}}


def test_short_sac_run_dataset_policy_resume_and_medium(monkeypatch, isolated_cache):
    import torch
    from stable_baselines3 import SAC

    from corl_bench.collect.sac import list_checkpoints, train_sac

    p = collect_dataset("cheetah-dir-forward", "expert", episodes=2, sac_steps=500, progress=False, **SMALL_SAC)
    ds = read_dataset(p)
    assert ds.num_episodes == 2 and ds.obs_dim == 17 and ds.act_dim == 6
    meta = ds.metadata
    assert meta["policy"]["kind"] == "sac" and meta["sac_training"]["steps_done"] == 500
    # the recorded command names the SAC's hyperparameters, quoted so the shell gives them back
    args = build_parser().parse_args(shlex.split(meta["command"])[1:])
    hp = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.sac_hp)}
    assert hp == meta["sac_training"]["hyperparameters"]
    assert hp["batch_size"] == 32 and hp["policy_kwargs"]["net_arch"] == [32, 32] and hp["learning_starts"] == 100
    policy_file = p.with_name("expert.policy.zip")
    assert meta["policy_file"] == policy_file.name and policy_file.exists()
    model = SAC.load(policy_file, device="cpu")
    assert model.num_timesteps == 500
    sac_dir = isolated_cache / "datasets" / "cheetah-dir-forward" / "sac"
    assert [s for s, _ in list_checkpoints(sac_dir)] == [250, 500]
    assert (sac_dir / "replay_buffer.pkl").exists()
    # resuming: the latest checkpoint and its replay buffer are loaded, the step count continues
    loaded = []
    orig = SAC.load_replay_buffer

    def spy(self, path, *a, **k):
        orig(self, path, *a, **k)
        loaded.append(self.replay_buffer.size())

    monkeypatch.setattr(SAC, "load_replay_buffer", spy)
    train_sac(["cheetah-dir-forward"], isolated_cache / "datasets", steps=750, checkpoint_every=250,
              learning_starts=100, progress=False, hyperparameters=SMALL_SAC["sac_hyperparameters"])
    assert loaded == [500]
    assert SAC.load(sac_dir / "final.zip", device="cpu").num_timesteps == 750
    assert [s for s, _ in list_checkpoints(sac_dir)] == [250, 500, 750]
    # the learning curve: one point per checkpoint, kept across the resume
    curve = json.loads((sac_dir / "train.json").read_text())["curve"]
    assert [c["step"] for c in curve] == [250, 500, 750]
    assert all(c["episodes"] >= 1 and np.isfinite(c["mean_return"]) for c in curve[1:])
    # medium: checkpoints from the middle to the end of training
    pm = collect_dataset("cheetah-dir-forward", "medium", episodes=2, sac_steps=750, progress=False, policy="sac",
                         **SMALL_SAC)
    pool = read_metadata(pm)["behaviour_pool"]["checkpoints"]
    assert pool == ["step_000000500.zip", "step_000000750.zip"]
    assert read_metadata(pm)["policy"]["action_selection"].startswith("stochastic")
    # an earlier window (for a SAC whose second half is already expert): named in the command and settings
    pe = collect_dataset("cheetah-dir-forward", "medium", episodes=2, sac_steps=750, progress=False, policy="sac",
                         sac_medium_pool=(0.0, 0.4), force=True, **SMALL_SAC)
    early = read_metadata(pe)
    assert early["behaviour_pool"]["checkpoints"] == ["step_000000250.zip"]
    assert early["behaviour_pool"]["window"] == [0.0, 0.4] and early["settings"]["sac_medium_pool"] == [0.0, 0.4]
    args = build_parser().parse_args(shlex.split(early["command"])[1:])
    assert args.sac_medium_pool == "0:0.4"
    assert [c["step"] for c in early["sac_training"]["curve"]] == [250, 500, 750]
    from corl_bench.data.cards import write_card

    write_card(pe, isolated_cache / "cards")
    card = (isolated_cache / "cards" / "cheetah-dir-forward" / "medium.md").read_text()
    assert "Learning curve" in card and "medium_sac_curve.png" in card
    assert (isolated_cache / "cards" / "cheetah-dir-forward" / "medium_sac_curve.png").stat().st_size > 1000
    # the committed actors (no critics) re-make the same arrays without the SAC: stochastic pool and expert
    cards = isolated_cache / "cards" / "cheetah-dir-forward"
    assert early["actors_file"] == "medium.actors.pt" and (cards / "medium_actors.pt").exists()
    again = collect_dataset("cheetah-dir-forward", "medium", episodes=2, progress=False, policy="sac",
                            sac_actors=str(cards / "medium_actors.pt"), out=isolated_cache / "from-actors")
    assert read_metadata(again)["sha256"] == early["sha256"]
    assert (cards / "medium_actors.pt").stat().st_size < pe.with_name("medium.policy.zip").stat().st_size / 2
    write_card(p, isolated_cache / "cards")
    expert_again = collect_dataset("cheetah-dir-forward", "expert", episodes=2, progress=False, policy="sac",
                                   sac_actors=str(cards / "expert_actors.pt"), out=isolated_cache / "from-actors")
    assert read_metadata(expert_again)["sha256"] == meta["sha256"]
    assert collect_main(["--env", "cheetah-dir-forward", "--sac-actors", str(p), "--no-progress"]) == 1
    # corl-data reproduce on a machine without the SAC uses the card's actors
    from corl_bench.collect.reproduce import reproduce
    from corl_bench.data.cards import write_cards

    write_cards([pe], isolated_cache / "cards2")
    res = reproduce("cheetah-dir-forward", "medium", isolated_cache / "cards2" / "manifest.json",
                    cache_root=isolated_cache / "elsewhere")
    assert res.matches and "committed SAC actors" in res.note
    # a checkpoint without its replay buffer (committed, continued elsewhere): the buffer is refilled
    # with the loaded policy's own actions for as long as the first warm-up, with no updates (its
    # weights are compared before and after), then learning continues
    (sac_dir / "replay_buffer.pkl").unlink()
    train_sac(["cheetah-dir-forward"], isolated_cache / "datasets", steps=1000, checkpoint_every=50,
              learning_starts=100, progress=False, hyperparameters=SMALL_SAC["sac_hyperparameters"])
    info = json.loads((sac_dir / "train.json").read_text())
    assert info["refilled_from"] == [750] and info["resumed_from"] == [500, 750] and info["steps_done"] == 1000
    assert info["refills"] == [{"step": 750, "steps": 100, "actions": "policy", "policy_changed": False}]
    refill_points = [c["step"] for c in info["curve"] if c.get("refill")]
    assert refill_points and all(750 < s <= 850 for s in refill_points)
    assert not any(c.get("random_actions") for c in info["curve"] if c["step"] > 750)
    final = SAC.load(sac_dir / "final.zip", device="cpu")
    assert final.learning_starts == 100 and final.gradient_steps == SAC.load(
        sac_dir / "checkpoints" / "step_000000750.zip", device="cpu").gradient_steps
    with pytest.raises(ValueError, match="sac_medium_pool"):
        collect_dataset("cheetah-dir-forward", "expert", episodes=2, sac_steps=750, progress=False,
                        sac_medium_pool=(0.0, 0.4), force=True, **SMALL_SAC)
    # a checkpoint left by the old random refill carries a learning_starts moved past its own
    # start: the refill still lasts the recorded first warm-up, not that many steps
    ck = sac_dir / "checkpoints" / "step_000001000.zip"
    moved = SAC.load(ck, device="cpu")
    moved.learning_starts = 900
    moved.save(ck)
    (sac_dir / "replay_buffer.pkl").unlink(missing_ok=True)
    train_sac(["cheetah-dir-forward"], isolated_cache / "datasets", steps=1300, checkpoint_every=50,
              learning_starts=100, progress=False, hyperparameters=SMALL_SAC["sac_hyperparameters"])
    info = json.loads((sac_dir / "train.json").read_text())
    assert info["refills"][-1] == {"step": 1000, "steps": 100, "actions": "policy", "policy_changed": False}
    assert info["steps_done"] == 1300
    # a training stopped at a checkpoint (its later checkpoints and buffer gone, no final.zip): asking
    # for that checkpoint's steps uses it as it is, with no refill recorded
    for s, ck in list_checkpoints(sac_dir):
        if s > 1200:
            ck.unlink()
    (sac_dir / "final.zip").unlink()
    (sac_dir / "replay_buffer.pkl").unlink(missing_ok=True)
    train_sac(["cheetah-dir-forward"], isolated_cache / "datasets", steps=1200, checkpoint_every=50,
              learning_starts=100, progress=False, hyperparameters=SMALL_SAC["sac_hyperparameters"])
    stopped = json.loads((sac_dir / "train.json").read_text())
    assert stopped["steps_done"] == 1200 and stopped["refilled_from"] == info["refilled_from"]
    a = SAC.load(sac_dir / "final.zip", device="cpu").policy.actor.state_dict()
    b = SAC.load(sac_dir / "checkpoints" / "step_000001200.zip", device="cpu").policy.actor.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("argv, message", [
    (["--quality", "medium", "--sac-medium-pool", "0.4"], "expected START:END"),
    (["--quality", "medium", "--sac-medium-pool", "0.6:0.2"], "0 <= START < END <= 1"),
    (["--quality", "expert", "--sac-medium-pool", "0.1:0.4"], "add --quality medium"),
])
def test_sac_medium_pool_refuses_bad_windows_in_one_line(argv, message, capsys):
    assert collect_main(["--env", "cheetah-dir-forward", "--policy", "sac", "--no-progress", *argv]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and err[0].startswith("corl-collect: --sac-medium-pool")


def test_a_shared_sac_over_many_tasks_gets_a_short_directory_name(tmp_path):
    """40 Ant-dir goals joined by '+' exceed a file name's 255 bytes: the directory is named by
    the first and last task, the count and a hash of the list, so it can be created."""
    from corl_bench.collect.sac import sac_dir_for
    from corl_bench.tasks import get_task

    names = [t for t in (f"ant-dir-{g}" for g in range(50)) if _is_task(t)]
    assert len(names) == 40
    d = sac_dir_for(names, tmp_path)
    assert len(d.name) <= 120 and d.name.startswith(f"{names[0]}+...+{names[-1]}-40-tasks-")
    d.mkdir(parents=True)
    assert sac_dir_for(names[:-1], tmp_path) != d  # another list, another directory
    four = ["ant-dir-10", "ant-dir-15", "ant-dir-19", "ant-dir-25"]
    assert sac_dir_for(four, tmp_path).name == "+".join(four)  # short lists keep their readable name
    assert get_task(names[0]).suite == "ant-dir"


def _is_task(name: str) -> bool:
    from corl_bench.tasks import get_task

    try:
        get_task(name)
    except (KeyError, ValueError):
        return False
    return True


def test_sac_goals_rates_each_goal_of_a_shared_sac_against_the_paper(isolated_cache, capsys):
    """benchmarks/sac_goals.py: one row per goal with the paper's return beside it, the same
    returns when run twice (deterministic actions, fixed seeds), and a one-line refusal of a
    step that was never saved."""
    import helpers

    from corl_bench.collect.sac import train_sac

    train_sac(["cheetah-dir-forward", "cheetah-dir-backward"], isolated_cache / "datasets", steps=300,
              checkpoint_every=150, learning_starts=100, progress=False,
              hyperparameters=SMALL_SAC["sac_hyperparameters"])
    goals = helpers.benchmark("sac_goals")
    argv = ["--suite", "cheetah-dir", "--episodes", "1"]
    assert goals.main(argv) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["step"] == 300 and first["goals"] == 2
    assert [r["task"] for r in first["per_goal"]] == ["cheetah-dir-forward", "cheetah-dir-backward"]
    for row in first["per_goal"]:
        assert row["paper"] > 600 and row["ratio"] == round(row["return"] / row["paper"], 3)
    assert first["goals_at_least_0.8"] + len(first["below_expert"]) == 2
    assert goals.main(argv + ["--step", "150"]) == 0
    early = json.loads(capsys.readouterr().out)
    assert early["step"] == 150
    assert goals.main(argv) == 0
    assert json.loads(capsys.readouterr().out)["per_goal"] == first["per_goal"]
    assert goals.main(argv + ["--step", "200"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("sac_goals: no checkpoint at step 200")
    # the actors alone (an actors file, as committed) act as the checkpoints did
    from corl_bench.collect.sac import export_actors, list_checkpoints, sac_dir_for

    sac_dir = sac_dir_for(["cheetah-dir-forward", "cheetah-dir-backward"], isolated_cache / "datasets")
    actors = export_actors([p for _, p in list_checkpoints(sac_dir)], isolated_cache / "history.pt",
                           json.loads((sac_dir / "train.json").read_text()))
    # a history grown by merging (older entries kept, newer appended) is the whole export
    import torch

    from corl_bench.collect.sac import merge_actors, read_actors

    ckpts = [p for _, p in list_checkpoints(sac_dir)]
    train = json.loads((sac_dir / "train.json").read_text())
    parts = [read_actors(export_actors(ckpts[:1], isolated_cache / "a.pt", dict(train, steps_done=150))),
             read_actors(export_actors(ckpts[::-1], isolated_cache / "b.pt", train))]
    merged, whole = read_actors(merge_actors(parts, isolated_cache / "m.pt")), read_actors(actors)
    # the bytes depend on the contents alone (the same actors exported for 40 goals are one git blob)
    again = export_actors(ckpts, isolated_cache / "other-name.pt", train)
    assert again.read_bytes() == actors.read_bytes()
    assert merged["checkpoints"] == whole["checkpoints"] and merged["train"] == whole["train"]
    assert all(torch.equal(m[k], w[k]) for m, w in zip(merged["actors"], whole["actors"]) for k in w)
    with pytest.raises(ValueError, match="different SAC trainings"):
        merge_actors([parts[0], dict(parts[1], train=dict(train, tasks=["cheetah-dir-forward"]))],
                     isolated_cache / "x.pt")
    assert goals.main(argv + ["--actors", str(actors)]) == 0
    entries = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [e["step"] for e in entries] == [150, 300]
    assert entries[0]["per_goal"] == early["per_goal"] and entries[1]["per_goal"] == first["per_goal"]
    records = isolated_cache / "goals.jsonl"
    assert goals.main(argv + ["--actors", str(actors), "--out", str(records)]) == 0
    png = isolated_cache / "goals.png"
    assert goals.main(["--plot", str(records), str(png)]) == 0 and png.stat().st_size > 5000
    # a shared SAC's card command (--sac-tasks) with committed actors rolls them out: no SAC trained
    final = export_actors([sac_dir / "final.zip"], isolated_cache / "final.pt", train)
    elsewhere = isolated_cache / "elsewhere"
    assert collect_main(["--env", "cheetah-dir-forward", "--quality", "expert", "--episodes", "1", "--policy", "sac",
                         "--sac-steps", "1000000", "--sac-tasks", "cheetah-dir-forward,cheetah-dir-backward",
                         "--sac-actors", str(final), "--out", str(elsewhere), "--no-progress"]) in (0, None)
    assert "rolling out the actors of final.pt" in capsys.readouterr().out
    assert (elsewhere / "cheetah-dir-forward" / "expert.hdf5").exists() and not (elsewhere / "_sac").exists()


def test_sac_medium_band_draws_from_the_checkpoints_whose_own_return_lies_in_it(monkeypatch, isolated_cache, capsys):
    """--sac-medium-band: each checkpoint is rolled out on the data's first episode seeds, those whose
    mean return lies in the band of the paper's expert return form the pool; the record names every
    evaluation, the command re-makes the bytes, and a band nothing reaches is a one-line error."""
    import corl_bench.data.cards as cards
    from corl_bench.collect.medium import band_checkpoints
    from corl_bench.collect.sac import list_checkpoints, train_sac

    sac_dir = train_sac(["cheetah-dir-backward"], isolated_cache / "datasets", steps=600, checkpoint_every=200,
                        learning_starts=100, progress=False, hyperparameters=SMALL_SAC["sac_hyperparameters"])
    ckpts = [str(p) for _, p in list_checkpoints(sac_dir)]
    env = get_task("cheetah-dir-backward").make_env(0)
    wide = band_checkpoints(env, "cheetah-dir-backward", ckpts, None, 0, (-1e9, 1e9), episodes=2)
    means = {e["checkpoint"]: e["mean_return"] for e in wide["evaluated"]}
    assert list(means) == ["step_000000200.zip", "step_000000400.zip", "step_000000600.zip"]
    assert wide["chosen"] == list(means)
    best = max(means, key=means.get)
    # a paper return that puts the band [0.4, 0.6] x R around the best checkpoint's own return
    ref = means[best] / 0.5
    real_reference = cards.paper_reference  # restored by setattr, not undo(): undo() would also drop the
    # isolated CORL_BENCH_HOME, and the rest of the test would read and write the user's own cache
    monkeypatch.setattr(cards, "paper_reference",
                        lambda task, quality: {"locomotion": {"mean_return": ref, "task": "stand-in", "episodes": 1}})
    p = collect_dataset("cheetah-dir-backward", "medium", episodes=3, sac_steps=600, progress=False, policy="sac",
                        sac_medium_band=(0.4, 0.6), sac_band_episodes=2, **SMALL_SAC)
    meta = read_metadata(p)
    pool = meta["behaviour_pool"]
    lo, hi = sorted((0.4 * ref, 0.6 * ref))
    assert best in pool["checkpoints"]
    assert pool["checkpoints"] == [n for n, r in means.items() if lo - 1e-3 <= r <= hi + 1e-3]
    assert pool["band"]["evaluated"] == wide["evaluated"] and pool["band"]["reference_return"] == ref
    assert meta["settings"]["sac_medium_band"] == [0.4, 0.6] and meta["settings"]["sac_band_episodes"] == 2
    args = build_parser().parse_args(shlex.split(meta["command"])[1:])
    assert args.sac_medium_band == "0.4:0.6" and args.sac_band_episodes == 2
    again = collect_dataset("cheetah-dir-backward", "medium", episodes=3, sac_steps=600, progress=False,
                            policy="sac", sac_medium_band=(0.4, 0.6), sac_band_episodes=2, force=True, **SMALL_SAC)
    assert read_metadata(again)["sha256"] == meta["sha256"]
    # the same band over an actors file (a SAC's committed history, its checkpoints gone): the same
    # pool and bytes, and the card's own actors file holds just the pool
    from corl_bench.collect.sac import export_actors, read_actors

    history = export_actors(ckpts, isolated_cache / "history.pt", json.loads((sac_dir / "train.json").read_text()))
    h = collect_dataset("cheetah-dir-backward", "medium", episodes=3, progress=False, policy="sac",
                        sac_actors=str(history), sac_medium_band=(0.4, 0.6), sac_band_episodes=2,
                        out=isolated_cache / "from-history")
    hmeta = read_metadata(h)
    assert hmeta["sha256"] == meta["sha256"] and hmeta["behaviour_pool"]["checkpoints"] == pool["checkpoints"]
    own = h.with_name(hmeta["actors_file"])
    assert read_actors(own)["checkpoints"] == pool["checkpoints"]
    h2 = collect_dataset("cheetah-dir-backward", "medium", episodes=3, progress=False, policy="sac",
                         sac_actors=str(own), sac_medium_band=(0.4, 0.6), sac_band_episodes=2,
                         out=isolated_cache / "from-own")
    assert read_metadata(h2)["sha256"] == meta["sha256"]
    # a history committed among the cards: the card names its entries in it instead of copying them,
    # and reproduce re-chooses the same pool from it
    import shutil

    from corl_bench.collect.reproduce import reproduce
    from corl_bench.data.cards import write_cards

    shared = isolated_cache / "cards3" / "_sac" / "history.pt"
    shared.parent.mkdir(parents=True)
    shutil.copyfile(history, shared)
    h3 = collect_dataset("cheetah-dir-backward", "medium", episodes=3, progress=False, policy="sac",
                         sac_actors=str(shared), sac_medium_band=(0.4, 0.6), sac_band_episodes=2,
                         out=isolated_cache / "from-shared")
    write_cards([h3], isolated_cache / "cards3")
    entry = json.loads((isolated_cache / "cards3" / "manifest.json").read_text())["datasets"]
    assert entry["cheetah-dir-backward/medium"]["actors"] == "_sac/history.pt"
    assert not (isolated_cache / "cards3" / "cheetah-dir-backward" / "medium_actors.pt").exists()
    text = (isolated_cache / "cards3" / "cheetah-dir-backward" / "medium.md").read_text()
    assert f"entries {', '.join(pool['checkpoints'])} of the committed `_sac/history.pt`" in text
    res = reproduce("cheetah-dir-backward", "medium", isolated_cache / "cards3" / "manifest.json",
                    cache_root=isolated_cache / "nowhere")
    assert res.matches and "committed SAC actors history.pt" in res.note
    from corl_bench.data.cards import write_card

    monkeypatch.setattr(cards, "paper_reference", real_reference)  # the card shows the real paper table
    write_card(p, isolated_cache / "cards")
    card = (isolated_cache / "cards" / "cheetah-dir-backward" / "medium.md").read_text()
    assert "| checkpoint | mean return | in the pool |" in card
    assert f"| {best} | {means[best]:.1f} | yes |" in card
    # a band no checkpoint reaches names the closest one
    monkeypatch.setattr(cards, "paper_reference",
                        lambda task, quality: {"locomotion": {"mean_return": abs(ref) * 1e6 + 1e6, "task": "x"}})
    with pytest.raises(ValueError, match=r"no SAC checkpoint of cheetah-dir-backward returns within .*closest: step_"):
        collect_dataset("cheetah-dir-backward", "medium", episodes=3, sac_steps=600, progress=False, policy="sac",
                        sac_medium_band=(0.4, 0.6), sac_band_episodes=2, force=True, **SMALL_SAC)
    monkeypatch.setattr(cards, "paper_reference", real_reference)
    # expert data and a task without a paper return refuse the option; the CLI checks the band's form
    with pytest.raises(ValueError, match="sac_medium_band chooses the checkpoints of medium data"):
        collect_dataset("cheetah-dir-backward", "expert", episodes=2, sac_steps=600, progress=False,
                        sac_medium_band=(0.3, 0.7), force=True, **SMALL_SAC)
    with pytest.raises(ValueError, match="the paper has none for hammer-v3"):
        collect_dataset("hammer-v3", "medium", episodes=2, sac_steps=600, progress=False, policy="sac",
                        sac_medium_band=(0.3, 0.7), **SMALL_SAC)
    for argv, message in [(["--quality", "medium", "--sac-medium-band", "0.7:0.3"], "0 <= LO < HI"),
                          (["--quality", "expert", "--sac-medium-band", "0.3:0.7"], "add --quality medium"),
                          (["--quality", "medium", "--sac-band-episodes", "0"], "at least 1")]:
        assert collect_main(["--env", "cheetah-dir-backward", *argv]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0]


def test_bench_sac_plain_reference_has_sb3s_networks():
    """bench_sac's plain-torch SAC update is a fair reference: its actor and twin critics have exactly
    the parameters of SB3's MlpPolicy SAC on the same task, and its update runs."""
    import helpers
    from stable_baselines3 import SAC

    bench = helpers.benchmark("bench_sac")
    spec = get_task("ant-dir-10")
    actor, q1, q2 = bench.lean_networks(spec.obs_dim, spec.act_dim)
    model = SAC("MlpPolicy", spec.make_env(0), device="cpu", buffer_size=10)
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(actor) == count(model.actor)
    assert count(q1) + count(q2) == count(model.critic)
    assert bench.lean_update_rate(spec.obs_dim, spec.act_dim, updates=5, seed=0)[0] > 0
