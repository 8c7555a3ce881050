"""Minari interop on small real datasets: export -> Minari -> import gives back the same bytes
(episode boundaries, seeds, success, returns, metadata); foreign Minari datasets import too."""

from __future__ import annotations

import numpy as np
import pytest

minari = pytest.importorskip("minari", reason='Minari is optional: pip install "corl-bench[minari]"')

from corl_bench.collect import collect_dataset  # noqa: E402
from corl_bench.data.format import read_dataset  # noqa: E402
from corl_bench.data.minari_io import METADATA_KEY, export_minari, import_minari  # noqa: E402
from corl_bench.data_cli import main as data_main  # noqa: E402
from corl_bench.envs import episode_seed  # noqa: E402


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Real datasets: reach expert (scripted, successes) and ant-dir random (returns, no success)."""
    root = tmp_path_factory.mktemp("datasets")
    collect_dataset("reach-v3", "expert", episodes=3, root=root, progress=False, seed=4)
    collect_dataset("ant-dir-10", "random", episodes=2, root=root, progress=False)
    return root


def _same(a, b):
    for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert a.infos.keys() == b.infos.keys()
    for k in a.infos:
        np.testing.assert_array_equal(a.infos[k], b.infos[k])
    assert a.episode_index.keys() == b.episode_index.keys()
    for k in a.episode_index:
        np.testing.assert_array_equal(a.episode_index[k], b.episode_index[k])


@pytest.mark.parametrize("task,quality", [("reach-v3", "expert"), ("ant-dir-10", "random")])
def test_round_trip_gives_back_the_same_dataset(data, tmp_path, task, quality):
    src = data / task / f"{quality}.hdf5"
    orig = read_dataset(src)
    mroot = tmp_path / "minari"
    where = export_minari(src, root=mroot)
    assert where == mroot / "corl-bench" / task / f"{quality}-v0"
    # what a Minari user sees: one episode per corl-bench episode, T+1 observations, seeds, success
    mds = minari.MinariDataset(where / "data")
    ep = orig.episode_index
    assert mds.total_episodes == orig.num_episodes and mds.total_steps == orig.num_transitions
    seeds = [m.get("seed") for m in mds.storage.get_episode_metadata(range(orig.num_episodes))]
    assert seeds == ep["seed"].tolist()
    if task == "reach-v3":
        assert seeds == [episode_seed(4, k) for k in range(3)]
    for k, episode in enumerate(mds.iterate_episodes()):
        s, n = int(ep["start"][k]), int(ep["length"][k])
        assert len(episode.observations) == n + 1 and len(episode.actions) == n
        np.testing.assert_array_equal(episode.observations[:-1], orig.observations[s:s + n])
        np.testing.assert_array_equal(episode.observations[-1], ep["final_observations"][k])
        np.testing.assert_array_equal(episode.terminations, orig.terminals[s:s + n])
        np.testing.assert_array_equal(episode.truncations, orig.timeouts[s:s + n])
        np.testing.assert_array_equal(episode.infos["success"][1:], orig.infos["success"][s:s + n])
    env = mds.recover_environment()  # the stored spec builds the task's env where corl-bench is installed
    assert env.observation_space.shape == (orig.obs_dim,)
    env.close()

    back = import_minari(f"corl-bench/{task}/{quality}-v0", root=mroot, out=tmp_path / "back.hdf5")
    _same(orig, back)
    again = read_dataset(tmp_path / "back.hdf5")  # a verified corl-bench file with the same data checksum
    assert again.metadata["sha256"] == orig.metadata["sha256"]
    assert (again.metadata["task"], again.metadata["quality"]) == (task, quality)
    assert again.metadata["importer"] == "minari" and again.metadata["command"] == orig.metadata["command"]
    if task == "reach-v3":
        assert ep["success"].all() and back.episode_index["success"].all()


@pytest.mark.filterwarnings("ignore:.*:UserWarning:minari")  # Minari's advice on a bare dataset's metadata
def test_foreign_minari_dataset_keeps_boundaries_seeds_and_success(tmp_path, monkeypatch):
    """A Minari dataset written by Minari itself (no corl-bench metadata, one terminated episode)."""
    from gymnasium.spaces import Box
    from minari.data_collector.episode_buffer import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "m"))
    rng = np.random.default_rng(0)
    bufs = []
    for k, (t, term) in enumerate(((4, True), (6, False))):
        succ = np.zeros(t + 1, bool)
        succ[-1] = term
        bufs.append(EpisodeBuffer(id=k, seed=100 + k, observations=rng.normal(size=(t + 1, 3)).astype(np.float32),
                                  actions=rng.uniform(-1, 1, (t, 2)).astype(np.float32),
                                  rewards=rng.normal(size=t).astype(np.float32),
                                  terminations=np.eye(1, t, t - 1, dtype=bool)[0] if term else np.zeros(t, bool),
                                  truncations=np.zeros(t, bool) if term else np.eye(1, t, t - 1, dtype=bool)[0],
                                  infos={"success": succ}))
    minari.create_dataset_from_buffers("toy/tiny-v0", bufs, observation_space=Box(-np.inf, np.inf, (3,), np.float32),
                                       action_space=Box(-1, 1, (2,), np.float32), author="test",
                                       author_email="t@example.org", code_permalink="none")
    assert METADATA_KEY not in minari.load_dataset("toy/tiny-v0").storage.metadata
    ds = import_minari("toy/tiny-v0", task="tiny", quality="expert")
    ep = ds.episode_index
    assert ep["start"].tolist() == [0, 4] and ep["length"].tolist() == [4, 6] and ep["seed"].tolist() == [100, 101]
    assert ds.terminals.tolist() == [False] * 3 + [True] + [False] * 6
    assert ds.timeouts.tolist() == [False] * 9 + [True]
    assert ep["success"].tolist() == [True, False] and ds.infos["success"].sum() == 1
    np.testing.assert_array_equal(ep["final_observations"][0], bufs[0].observations[-1])
    np.testing.assert_allclose(ep["return"], [np.sum(b.rewards, dtype=np.float64) for b in bufs])
    assert ds.metadata["task"] == "tiny" and ds.metadata["imported_from"] == "minari:toy/tiny-v0"


def test_cli_export_import_and_errors(data, tmp_path, monkeypatch, capsys):
    mroot, home = tmp_path / "minari", tmp_path / "home"
    monkeypatch.setenv("CORL_BENCH_HOME", str(home))
    args = ["--root", str(data), "--minari-root", str(mroot)]
    assert data_main(["export", "reach-v3", "--quality", "expert", *args]) == 0
    assert "corl-bench/reach-v3/expert-v0" in capsys.readouterr().out
    assert data_main(["export", "reach-v3", "--quality", "expert", *args]) == 2  # Minari never overwrites
    assert "--dataset-id corl-bench/reach-v3/expert-v1" in capsys.readouterr().err
    # import into the cache: the task and quality come from the exported metadata
    assert data_main(["import", "corl-bench/reach-v3/expert-v0", "--format", "minari", "--minari-root",
                      str(mroot)]) == 0
    target = home / "datasets" / "reach-v3" / "expert.hdf5"
    assert read_dataset(target).metadata["sha256"] == read_dataset(data / "reach-v3" / "expert.hdf5").metadata["sha256"]
    capsys.readouterr()
    assert data_main(["import", "corl-bench/reach-v3/expert-v0", "--format", "minari", "--minari-root",
                      str(mroot)]) == 1
    assert "exists; pass --force" in capsys.readouterr().err
    assert data_main(["import", "corl-bench/reach-v3/expertt-v0", "--format", "minari", "--minari-root",
                      str(mroot)]) == 2
    assert "Did you mean: corl-bench/reach-v3/expert-v0" in capsys.readouterr().err
    assert data_main(["import", "corl-bench/reach-v3/expert-v0", "--format", "minari", "--minari-root", str(mroot),
                      "--task", "push-v3", "--out", str(tmp_path / "x.hdf5")]) == 2
    assert "not 'push-v3'" in capsys.readouterr().err
