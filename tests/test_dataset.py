"""OfflineDataset views and samplers on a hand-made 3-episode dataset; loaders; importers."""

from __future__ import annotations

import pickle

import h5py
import numpy as np
import pytest

import corl_bench
from corl_bench.data.dataset import OfflineDataset
from corl_bench.data.format import DatasetNotFoundError, write_dataset
from corl_bench.data.importers import import_cod_pickle, import_d4rl_hdf5


def test_episode_index(three_episodes):
    ep = three_episodes.episode_index
    assert ep["start"].tolist() == [0, 5, 8] and ep["length"].tolist() == [5, 3, 4]
    assert ep["return"].tolist() == [5.0, 6.0, 12.0]
    assert three_episodes.timesteps.tolist() == [0, 1, 2, 3, 4, 0, 1, 2, 0, 1, 2, 3]
    assert three_episodes.returns_to_go[:5].tolist() == [5, 4, 3, 2, 1]


def test_qlearning_never_crosses_boundaries(three_episodes):
    q = three_episodes.qlearning_dataset()
    assert len(q["observations"]) == 12  # final observations stored: nothing dropped
    same_episode = q["next_observations"][:, 0] == q["observations"][:, 0]
    assert same_episode.all()
    # s' is the next step inside the episode, or the stored final observation
    assert np.array_equal(q["next_observations"][:, 1], q["observations"][:, 1] + 1)
    # episode 1 ends in a terminal, episodes 0 and 2 time out: timeouts are not terminals
    assert q["terminals"].tolist() == [False] * 7 + [True] + [False] * 4
    assert q["timeouts"][[4, 11]].all() and not q["terminals"][[4, 11]].any()


def test_qlearning_without_final_observations_drops_last_step(three_episodes):
    ep = {k: v for k, v in three_episodes.episode_index.items() if k != "final_observations"}
    ds = OfflineDataset(three_episodes.get_dataset(), ep)
    q = ds.qlearning_dataset()
    assert len(q["observations"]) == 9
    assert (q["next_observations"][:, 0] == q["observations"][:, 0]).all()
    assert np.array_equal(q["next_observations"][:, 1], q["observations"][:, 1] + 1)


def test_sequence_windows_stay_inside_episodes(three_episodes):
    rng = np.random.default_rng(0)
    b = three_episodes.sample_sequences(500, 3, rng)
    assert b["observations"].shape == (500, 3, 3) and b["actions"].shape == (500, 3, 2)
    ep_id = b["observations"][:, :, 0]
    assert (ep_id == ep_id[:, :1]).all()
    assert np.array_equal(np.diff(b["observations"][:, :, 1], axis=1), np.ones((500, 2)))
    starts = set(three_episodes.window_starts(3).tolist())
    assert starts == {0, 1, 2, 5, 8, 9}
    assert set(b["start_rows"].tolist()) == starts  # every window is reachable
    with pytest.raises(ValueError, match="at least 6 steps"):
        three_episodes.sample_sequences(2, 6, rng)


def test_sample_sequences_reproducible(three_episodes):
    a = three_episodes.sample_sequences(8, 2, np.random.default_rng(3))
    b = three_episodes.sample_sequences(8, 2, np.random.default_rng(3))
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_select_episodes(three_episodes):
    sub = three_episodes.select_episodes([2, 0])
    assert sub.num_episodes == 2 and sub.num_transitions == 9
    assert sub.observations[:, 0].tolist() == [2] * 4 + [0] * 5
    assert sub.episode_index["seed"].tolist() == [102, 100]
    tail = three_episodes.select_episodes(fraction=0.34, where="tail")
    assert tail.episode_index["seed"].tolist() == [101, 102]
    rnd = three_episodes.select_episodes(fraction=0.3, rng=np.random.default_rng(0))
    assert rnd.num_episodes == 1


def test_normalizer_and_noise(three_episodes):
    n = three_episodes.normalizer()
    z = n.normalize_obs(three_episodes.observations)
    assert np.allclose(z.mean(0), 0, atol=1e-5) and np.allclose(z.std(0), 1, atol=1e-4)
    const = OfflineDataset({"observations": np.ones((4, 2)), "actions": np.zeros((4, 1)), "rewards": np.zeros(4)})
    assert (const.normalizer().obs_std == 1).all()
    noisy = three_episodes.with_observation_noise(0.5, 1.0, seed=0)
    d = noisy.observations - three_episodes.observations
    assert np.abs(d).max() <= 1.0 + 1e-6 and np.abs(d).max() > 0
    assert np.array_equal(noisy.actions, three_episodes.actions)


def test_load_dataset_from_cache_and_missing(isolated_cache, three_episodes):
    with pytest.raises(DatasetNotFoundError, match="corl-collect --env push-wall-v3 --quality medium"):
        corl_bench.load_dataset("push-wall-v3", "medium")
    write_dataset(three_episodes, isolated_cache / "datasets" / "push-v3" / "expert.hdf5")
    with pytest.warns(UserWarning):
        ds = corl_bench.load_dataset("push-v1")
    assert ds.num_episodes == 3 and ds.task == "push-v3"


def test_load_dataset_finds_what_plain_corl_collect_made(isolated_cache, three_episodes):
    """Before: plain corl-collect wrote the paper version, and load_dataset's error named that same command."""
    with pytest.raises(DatasetNotFoundError, match="--quality expert --data-version small"):
        corl_bench.load_dataset("push-v3")
    write_dataset(three_episodes, isolated_cache / "versions" / "paper" / "datasets" / "push-v3" / "expert.hdf5")
    with pytest.raises(DatasetNotFoundError, match="data_version=\"paper\""):
        corl_bench.load_dataset("push-v3")
    assert corl_bench.load_dataset("push-v3", data_version="paper").num_episodes == 3
    with pytest.raises(DatasetNotFoundError, match="--quality medium --data-version paper"):
        corl_bench.load_dataset("push-v3", "medium", data_version="paper")


def test_import_d4rl(tmp_path, three_episodes):
    p = tmp_path / "d4rl.hdf5"
    q = three_episodes.qlearning_dataset()
    with h5py.File(p, "w") as f:
        for k in ("observations", "actions", "rewards", "next_observations", "timeouts"):
            f[k] = q[k]
        f["dones"] = q["terminals"]
    ds = import_d4rl_hdf5(p, task="push-v3", quality="expert", out=tmp_path / "out.hdf5")
    assert ds.episode_index["length"].tolist() == [5, 3, 4]
    assert np.array_equal(ds.qlearning_dataset()["next_observations"], q["next_observations"])
    assert corl_bench.load_dataset("push-v3", path=tmp_path / "out.hdf5").num_transitions == 12


def test_import_cod_pickle_requires_trust(tmp_path, three_episodes):
    eps = [{"observations": e["observations"], "actions": e["actions"], "rewards": e["rewards"],
            "terminals": e["terminals"]} for e in three_episodes.episodes()]
    p = tmp_path / "cod.pkl"
    p.write_bytes(pickle.dumps(eps))
    with pytest.raises(PermissionError, match="trusted=True"):
        import_cod_pickle(p)
    ds = import_cod_pickle(p, trusted=True)
    assert ds.num_episodes == 3 and np.array_equal(ds.observations, three_episodes.observations)
    assert ds.timeouts[[4, 11]].all() and ds.terminals[7]
