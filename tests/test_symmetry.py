"""The Ant's body symmetries: exact against MuJoCo, a group, and folded into SAC networks exactly."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from corl_bench.collect.symmetry import ELEMENTS, AntSymmetry, check_on_env, map_actor, map_model, nearest_images


@pytest.mark.parametrize("element", ELEMENTS, ids=lambda g: g.name)
def test_each_symmetry_maps_ant_v5_steps_onto_ant_v5_steps(element: AntSymmetry) -> None:
    gaps = check_on_env(element, steps=25, seed=3)
    assert gaps["observation"] < 1e-9 and gaps["reward_terms"] < 1e-9 and gaps["velocity"] < 1e-9, gaps


def test_a_wrong_map_is_caught_by_the_env_check(monkeypatch: pytest.MonkeyPatch) -> None:
    """Swapping two legs without the rest of the map is not a symmetry: the check must say so."""
    element = ELEMENTS[1]
    good = element.act_matrix()
    monkeypatch.setattr(AntSymmetry, "act_matrix", lambda self: good[[1, 0, 2, 3, 4, 5, 6, 7]])
    assert check_on_env(element, steps=10, seed=0)["observation"] > 1e-3


def test_the_maps_are_signed_permutations_and_directions_form_the_square_group() -> None:
    for g in ELEMENTS:
        for m in (g.obs_matrix(), g.act_matrix()):
            ones = np.ones(len(m))
            assert np.array_equal(np.abs(m).sum(0), ones) and np.array_equal(np.abs(m).sum(1), ones)
            assert np.allclose(m @ m.T, np.eye(len(m)))
    images = {round(math.degrees(g.angle(math.radians(10.0))), 6) for g in ELEMENTS}
    assert images == {10.0, 100.0, 190.0, 280.0, 350.0, 80.0, 170.0, 260.0}
    gap, best = nearest_images(math.radians(128.81), math.radians(319.59))[0]
    assert best == AntSymmetry(1, True) and gap == pytest.approx(1.6, abs=0.01)
    with pytest.raises(ValueError, match="quarter_turns"):
        AntSymmetry(4)


def _tiny_sac() -> object:
    from stable_baselines3 import SAC

    class Box29(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (29,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (8,), np.float32)

    return SAC("MlpPolicy", Box29(), policy_kwargs={"net_arch": [16, 16]}, learning_starts=0, seed=0, device="cpu")


def test_a_mapped_actor_and_critic_act_as_the_original_in_the_unmapped_state() -> None:
    torch.manual_seed(0)
    model = _tiny_sac()
    pol = model.policy
    actor0 = {k: v.clone() for k, v in pol.actor.state_dict().items()}
    critic0 = [q.clone() for q in pol.critic.state_dict().values()]
    g, cond = AntSymmetry(3, True), np.array([0.6, -0.8])
    obs = np.random.default_rng(0).normal(size=(6, 27))
    act = np.random.default_rng(1).uniform(-1, 1, (6, 8))
    x_old = torch.tensor(np.hstack([obs, np.tile(cond, (6, 1))]), dtype=torch.float32)
    with torch.no_grad():
        a_old = pol.actor(x_old, deterministic=True).numpy()
        q_old = [q.numpy() for q in pol.critic(x_old, torch.tensor(act, dtype=torch.float32))]
    map_model(model, g, cond)
    x_new = torch.tensor(np.hstack([obs @ g.obs_matrix().T, np.zeros((6, 2))]), dtype=torch.float32)
    with torch.no_grad():
        a_new = pol.actor(x_new, deterministic=True).numpy()
        q_new = [q.numpy() for q in pol.critic(x_new, torch.tensor(act @ g.act_matrix().T, dtype=torch.float32))]
    assert np.allclose(a_new, a_old @ g.act_matrix().T, atol=1e-5)
    assert all(np.allclose(u, v, atol=1e-4) for u, v in zip(q_new, q_old, strict=True))
    assert not torch.equal(pol.actor.state_dict()["latent_pi.0.weight"], actor0["latent_pi.0.weight"])
    assert any(not torch.equal(a, b) for a, b in zip(pol.critic.state_dict().values(), critic0, strict=True))
    with pytest.raises(ValueError, match="condition"):
        map_actor(actor0, g, np.zeros(3))
