"""The Ant's body symmetries, used to carry a fast gait from one Ant-dir goal to others.

Gymnasium's `Ant-v5` has four identical legs at 45, 135, 225 and 315 degrees on a round torso, on a
flat floor under vertical gravity. So a quarter turn about the vertical axis, and a mirror image in
the x axis, map a motion of the Ant onto another motion of the Ant: the 8 elements of the square's
symmetry group (4 turns, each with or without the mirror). Each maps the observation and the action
by a signed permutation (legs relabelled, x/y components of vectors turned or mirrored), the goal
direction `g` to `k * 90 deg + g` (or `-g` first, with the mirror), and leaves the reward of the
mapped goal equal to the reward of the original one. An actor trained for one direction therefore
becomes, with both maps folded into its first and last layers, an exact actor for 7 other
directions; `check_on_env` verifies the maps against MuJoCo itself before anything relies on them.

Observation (27): z, quaternion (w, x, y, z), 8 joint angles (hip_1, ankle_1, ..., hip_4, ankle_4),
torso linear velocity (world frame), torso angular velocity (body frame), 8 joint velocities.
Action (8): the motors in the XML's order (hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

# leg k (0-based) sits at body direction 45 + 90 k degrees: front-left, front-right, back, right-back
_TURN = (1, 2, 3, 0)  # a quarter turn (counter-clockwise) carries leg k onto leg _TURN[k]
_MIRROR = (3, 2, 1, 0)  # the mirror y -> -y swaps front-left with right-back and front-right with back
_ANKLE_SIGN = (1.0, -1.0, -1.0, 1.0)  # ankle k's axis is this sign times the leg's direction turned by 90 deg
_MOTOR_JOINT = (6, 7, 0, 1, 2, 3, 4, 5)  # motor m drives joint _MOTOR_JOINT[m] (joints in qpos order)
OBS_DIM, ACT_DIM = 27, 8


_QUARTER = np.array([[0.0, -1.0], [1.0, 0.0]])  # a counter-clockwise quarter turn of (x, y), exact in floats


@dataclass(frozen=True)
class AntSymmetry:
    """One element of the Ant's symmetry group: first the mirror y -> -y (if `mirror`), then
    `quarter_turns` counter-clockwise quarter turns about the vertical axis."""

    quarter_turns: int = 0
    mirror: bool = False

    def __post_init__(self) -> None:
        if self.quarter_turns not in range(4):
            raise ValueError(f"quarter_turns must be 0, 1, 2 or 3, not {self.quarter_turns}")

    @property
    def name(self) -> str:
        """A short label: `turn 90`, `mirror, turn 180`, `identity`."""
        turn = [f"turn {90 * self.quarter_turns}"] if self.quarter_turns else []
        parts = (["mirror"] if self.mirror else []) + turn
        return ", ".join(parts) or "identity"

    def angle(self, goal: float) -> float:
        """The goal direction (radians) that direction `goal` maps to, in [0, 2 pi)."""
        g = -goal if self.mirror else goal
        return (g + self.quarter_turns * math.pi / 2) % (2 * math.pi)

    def _plane(self) -> np.ndarray:
        """The map of horizontal (x, y) vector components."""
        m = np.diag([1.0, -1.0]) if self.mirror else np.eye(2)
        return np.linalg.matrix_power(_QUARTER, self.quarter_turns) @ m

    def _legs(self) -> np.ndarray:
        """The 8 x 8 signed permutation of the joints (qpos order): legs relabelled, hips and ankles signed."""
        perm = list(range(4))
        if self.mirror:
            perm = [_MIRROR[k] for k in perm]
        for _ in range(self.quarter_turns):
            perm = [_TURN[k] for k in perm]
        j = np.zeros((8, 8))
        for k, dst in enumerate(perm):
            j[2 * dst, 2 * k] = -1.0 if self.mirror else 1.0  # a hip turns about the vertical: the mirror flips it
            j[2 * dst + 1, 2 * k + 1] = _ANKLE_SIGN[dst] * _ANKLE_SIGN[k]  # an ankle keeps its angle to its axis
        return j

    def obs_matrix(self) -> np.ndarray:
        """The 27 x 27 signed permutation taking an observation to the mapped state's observation."""
        p, j = self._plane(), self._legs()
        out = np.zeros((OBS_DIM, OBS_DIM))
        out[0, 0] = 1.0  # height
        out[1, 1] = 1.0  # quaternion w
        # the torso's orientation R becomes P R P^T; for a mirror (det -1) the rotation axis is -P times the old one
        det = -1.0 if self.mirror else 1.0
        out[2:4, 2:4] = det * p
        out[4, 4] = det
        out[5:13, 5:13] = j
        out[13:15, 13:15] = p  # linear velocity (world frame)
        out[15, 15] = 1.0
        out[16:18, 16:18] = det * p  # angular velocity (body frame; a pseudovector)
        out[18, 18] = det
        out[19:27, 19:27] = j
        return out

    def act_matrix(self) -> np.ndarray:
        """The 8 x 8 signed permutation taking an action (motor order) to the mapped state's action."""
        j = self._legs()
        order = list(_MOTOR_JOINT)
        return j[np.ix_(order, order)]

    def state(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo's full state (with the torso's x, y) of the mapped motion."""
        p = self._plane()
        obs = self.obs_matrix()
        body = np.concatenate([qpos[2:], qvel])
        mapped = obs @ body
        xy = p @ qpos[:2]
        return np.concatenate([xy, mapped[:13]]), mapped[13:]


ELEMENTS: tuple[AntSymmetry, ...] = tuple(AntSymmetry(k, m) for m in (False, True) for k in range(4))


def _angle_gap(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def nearest_images(source: float, target: float) -> list[tuple[float, AntSymmetry]]:
    """Every element with the gap (degrees) between its image of `source` and `target`, nearest first."""
    return sorted(((math.degrees(_angle_gap(g.angle(source), target)), g) for g in ELEMENTS),
                  key=lambda t: (t[0], t[1].mirror, t[1].quarter_turns))


def check_on_env(element: AntSymmetry, steps: int = 50, seed: int = 0) -> dict[str, float]:
    """Run two Ant-v5 envs side by side, the second in the mapped state with mapped actions, and
    return the largest gaps between the mapped observation and the second env's, between the
    reward terms (control, contact, healthy), and between the mapped and measured torso velocities."""
    from corl_bench.suites.locomotion import ant_v5

    a_env, b_env = ant_v5(), ant_v5()
    a_env.reset(seed=seed)
    b_env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    obs_m, act_m, plane = element.obs_matrix(), element.act_matrix(), element._plane()
    worst = {"observation": 0.0, "reward_terms": 0.0, "velocity": 0.0}
    for _ in range(steps):
        # both envs start each step from a freshly set state, so that Gymnasium's velocity (torso
        # displacement over the step, from positions MuJoCo computes at the step's start) is comparable
        here = a_env.data.qpos.copy(), a_env.data.qvel.copy()
        a_env.set_state(*here)
        b_env.set_state(*element.state(*here))
        act = rng.uniform(-1, 1, ACT_DIM)
        oa, _, _, _, ia = a_env.step(act)
        ob, _, _, _, ib = b_env.step(act_m @ act)
        worst["observation"] = max(worst["observation"], float(np.abs(obs_m @ oa - ob).max()))
        worst["reward_terms"] = max(worst["reward_terms"], max(abs(ia[k] - ib[k]) for k in
                                                               ("reward_ctrl", "reward_contact", "reward_survive")))
        v = plane @ np.array([ia["x_velocity"], ia["y_velocity"]])
        worst["velocity"] = max(worst["velocity"], float(np.abs(v - [ib["x_velocity"], ib["y_velocity"]]).max()))
    a_env.close()
    b_env.close()
    return worst


def _fold_first_layer(w: Any, b: Any, element: AntSymmetry, cond: Any, with_action: bool) -> tuple[Any, Any]:
    """A first layer reading [observation, condition(, action)] turned into one reading the mapped
    observation (and action): the inverse maps (transposes: signed permutations) go into the
    weights, the fixed source condition into the bias, and the condition inputs get zero weights."""
    import torch

    w64 = w.double()
    c = slice(OBS_DIM, OBS_DIM + len(cond))
    bias = b.double() + w64[:, c] @ cond
    new_w = torch.zeros_like(w64)
    new_w[:, :OBS_DIM] = w64[:, :OBS_DIM] @ torch.from_numpy(element.obs_matrix().T)
    if with_action:
        new_w[:, c.stop:] = w64[:, c.stop:] @ torch.from_numpy(element.act_matrix().T)
    return new_w.to(w.dtype), bias.to(b.dtype)


def _condition(source_condition: np.ndarray) -> Any:
    import torch

    return torch.as_tensor(np.asarray(source_condition, np.float64))


def map_actor(state: dict[str, Any], element: AntSymmetry, source_condition: np.ndarray) -> dict[str, Any]:
    """An SB3 SAC actor's weights (`actor.state_dict()`) turned into the actor of the mapped task:
    it reads an observation of the mapped task, acts as the original would in the unmapped state with
    the source task's condition, and returns the mapped action. The observation map goes into the
    first layer; the condition inputs (if any) get zero weights, the source condition going into the
    bias; the action map permutes and signs the mean's rows and permutes the log-std's rows (a tanh
    squashed Gaussian is odd in its mean, so sampling maps too)."""
    import torch

    out = {k: v.detach().clone() for k, v in state.items()}
    w = out["latent_pi.0.weight"]
    extra = w.shape[1] - OBS_DIM
    if extra != len(source_condition):
        raise ValueError(f"the actor reads {w.shape[1]} inputs: {OBS_DIM} observations and {extra} condition "
                         f"values, but the source condition has {len(source_condition)}")
    out["latent_pi.0.weight"], out["latent_pi.0.bias"] = _fold_first_layer(
        w, out["latent_pi.0.bias"], element, _condition(source_condition), with_action=False)
    act = torch.from_numpy(element.act_matrix())
    for name, m in (("mu", act), ("log_std", act.abs())):
        out[f"{name}.weight"] = (m @ out[f"{name}.weight"].double()).to(w.dtype)
        out[f"{name}.bias"] = (m @ out[f"{name}.bias"].double()).to(w.dtype)
    return out


def map_critic(state: dict[str, Any], element: AntSymmetry, source_condition: np.ndarray) -> dict[str, Any]:
    """An SB3 SAC critic's weights (`critic.state_dict()`, each Q network reading the observation with
    its condition, then the action) turned into the mapped task's critic: Q'(s, a) = Q(g^-1 s, c, g^-1 a)
    for the source condition c, the same folding as `map_actor`'s first layer."""
    out = {k: v.detach().clone() for k, v in state.items()}
    firsts = sorted(k[: -len(".0.weight")] for k in out if k.endswith(".0.weight"))
    if not firsts:
        raise ValueError("no Q network found in this critic's weights (expected keys like qf0.0.weight)")
    cond = _condition(source_condition)
    for q in firsts:
        w = out[f"{q}.0.weight"]
        if w.shape[1] != OBS_DIM + len(source_condition) + ACT_DIM:
            raise ValueError(f"{q} reads {w.shape[1]} inputs, not {OBS_DIM} + {len(source_condition)} + {ACT_DIM}")
        out[f"{q}.0.weight"], out[f"{q}.0.bias"] = _fold_first_layer(w, out[f"{q}.0.bias"], element, cond,
                                                                      with_action=True)
    return out


def map_model(model: Any, element: AntSymmetry, source_condition: np.ndarray) -> None:
    """Map a loaded SB3 SAC model (actor, critic, target critic) in place, to warm-start the mapped
    task from it; the optimizers' moments belong to the old layout, so they start afresh."""
    pol = model.policy
    pol.actor.load_state_dict(map_actor(pol.actor.state_dict(), element, source_condition))
    for net in (pol.critic, pol.critic_target):
        net.load_state_dict(map_critic(net.state_dict(), element, source_condition))
    for opt in (pol.actor.optimizer, pol.critic.optimizer):
        opt.state.clear()
