"""Corrected scripted experts for the Meta-World v3 tasks whose shipped expert often fails.

Meta-World's own experts (`metaworld.policies`) succeed 0.63 on push-back, 0.73 on box-close,
0.83 on peg-insert-side and 0.90 on stick-pull (30 episodes, `benchmarks/scripted_success.py`).
For the first three the failures come from the grasp, not from the task:
- push-back: the fingers start closing before the hand is down and centred, so the puck slips;
  a second approach then lands the half-closed fingers on top of the puck and stays there;
- box-close: the gripper is held half-closed (effort 0.5) all the way down, so it lands on the
  lid's handle instead of around it, and loosens whenever the hand drifts 1 cm off the handle;
  a hand 1 cm off the handle's centre when the fingers close tips the lid;
- peg-insert-side: after the grasp, the hand-peg height gap flickers around the 2.5 cm threshold
  that decides "go to the peg" against "carry it", so the policy keeps putting the peg down.

The corrected experts for these three keep each task's waypoints and gains and change only the
grasp: approach with the fingers open (waiting above the object until they are), close while
holding still, and treat "near the object with the fingers closed" as holding it. Each is a
stateless function of the observation, like Meta-World's: whether the fingers are still closing is
read from the observation's previous-frame copy of the gripper opening (index 21), and whether the
hand moved from its previous-frame position (indices 18-20). Stick-pull's grasp is sound; its
expert fails in the pull, because it steers the hand, not the hooked handle, to the goal (see
`StickPullExpert`). All four are selected with `corl-collect --scripted-expert corrected`;
measured success is in `docs/collect.md`.
"""

from __future__ import annotations

import numpy as np


def _action(hand: np.ndarray, to: np.ndarray, grab: float, gain: float) -> np.ndarray:
    """Meta-World's proportional move (`gain` x the position error) plus a grip effort, clipped."""
    a = np.empty(4)
    a[:3] = gain * (np.asarray(to, np.float64) - hand)
    a[3] = grab
    return np.clip(a, -1.0, 1.0)


def _closing(obs: np.ndarray) -> bool:
    """The fingers are open or still closing (the opening shrank since the previous frame)."""
    return bool(obs[3] > 0.9 or obs[21] - obs[3] > 0.005)


class PushBackExpert:
    """Push-back: centre over the puck within 1 cm, descend open, close in place, carry to the goal."""

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float64)
        hand, grip, puck, goal = obs[:3], obs[3], obs[4:7], obs[-3:]
        xy, dz = float(np.linalg.norm(hand[:2] - puck[:2])), float(hand[2] - puck[2])
        if xy < 0.04 and dz <= 0.05:  # at the puck: close, then carry at this height
            if _closing(obs):
                return _action(hand, hand, 1.0, 10.0)
            return _action(hand, np.array([goal[0], goal[1], hand[2]]), 1.0, 10.0)
        if xy > 0.01:
            return _action(hand, puck + np.array([0.0, 0.0, 0.15]), -1.0, 10.0)
        if grip < 0.9 and dz > 0.1:  # wait above the puck until the fingers are open
            return _action(hand, hand, -1.0, 10.0)
        return _action(hand, puck, -1.0, 10.0)


class BoxCloseExpert:
    """Box-close: centre over the lid's handle, descend open (lining up again just above it), close
    in place, lift to 0.15 and carry over the box."""

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float64)
        hand, grip = obs[:3], obs[3]
        handle = obs[4:7] + np.array([0.0, 0.0, 0.02])
        box = np.array([obs[-3], obs[-2], 0.15])
        xy, dz = float(np.linalg.norm(hand[:2] - handle[:2])), float(hand[2] - handle[2])
        if xy < 0.02 and abs(dz) <= 0.05:  # holding (or about to hold) the handle
            if grip > 0.9 or (grip > 0.6 and _closing(obs)):  # a firm grip before the lift
                return _action(hand, hand, 1.0, 25.0)
            if abs(hand[2] - box[2]) > 0.04 and np.linalg.norm(hand[:2] - box[:2]) > 0.02:
                return _action(hand, np.array([hand[0], hand[1], box[2]]), 1.0, 25.0)
            return _action(hand, box, 1.0, 25.0)
        if xy > 0.015:
            return _action(hand, np.array([handle[0], handle[1], 0.2]), -1.0, 25.0)
        if grip < 0.9 and dz > 0.1:
            return _action(hand, hand, -1.0, 25.0)
        # just above the handle, line up to 5 mm first, unless the hand cannot get closer (the
        # edge of its reach: it did not move since the previous frame, obs[18:20])
        if dz < 0.1 and xy > 0.005 and np.linalg.norm(hand[:2] - obs[18:20]) > 0.0005:
            return _action(hand, np.array([handle[0], handle[1], hand[2]]), -1.0, 25.0)
        return _action(hand, handle, -1.0, 25.0)


class PegInsertSideExpert:
    """Peg-insert-side: grasp as Meta-World's does, but once held keep carrying: line up, then insert."""

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float64)
        hand, grip, peg = obs[:3], obs[3], obs[4:7]
        hole = np.array([-0.35, obs[-2], 0.16])
        xy, dz = float(np.linalg.norm(hand[:2] - peg[:2])), float(hand[2] - peg[2])
        if xy < 0.04 and (dz <= 0.025 or (dz <= 0.045 and grip < 0.9)):  # at or holding the peg
            if _closing(obs):
                return _action(hand, hand, 1.0, 25.0)
            if np.linalg.norm(peg[1:] - hole[1:]) > 0.03:
                return _action(hand, hole + np.array([0.4, 0.0, 0.0]), 1.0, 25.0)
            return _action(hand, hole, 1.0, 25.0)
        if xy > 0.04:
            return _action(hand, peg + np.array([0.0, 0.0, 0.3]), -1.0, 25.0)
        if grip < 0.9 and dz > 0.1:
            return _action(hand, hand, -1.0, 25.0)
        return _action(hand, peg, -1.0, 25.0)


#: Where Meta-World's stick-pull expert holds the stick and hooks the handle, relative to each.
_STICK_PULL_GRIP = np.array([-0.015, 0.0, 0.03])


class StickPullExpert:
    """Stick-pull: grasp the stick and hook the thermos's handle as Meta-World's expert does, then
    pull so that the handle (not the hand) reaches the goal's x-y, at the hooking height.

    Meta-World's expert pulls the hand to 5 cm short of the goal and down towards the table. The
    handle is hooked 2-3 cm to the side of the hand, and the thermos's slide joint stops 20 cm from
    its start (handle x = 0.406), so on goals beyond that (x up to 0.45) the side offset alone leaves
    the handle outside the 12 cm success radius; on some near goals the hand, pressing down, stalls
    short of the goal's y instead.
    """

    def __init__(self) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        self._metaworld = ENV_POLICY_MAP["stick-pull-v3"]()  # its grasp, hooking moves and grip

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float64)
        action = np.asarray(self._metaworld.get_action(obs), np.float64)
        hand, handle, goal = obs[:3], obs[11:14], obs[-3:]
        stick, hook = obs[4:7] + _STICK_PULL_GRIP, handle + _STICK_PULL_GRIP  # Meta-World's two points
        if abs(stick[0] - hook[0]) > 0.04:  # not hooked yet: Meta-World's moves (its own test)
            return np.clip(action, -1.0, 1.0)
        # hooked: move the hand by the handle's error, at the hooking height
        to = np.array([hand[0] + goal[0] - handle[0], hand[1] + goal[1] - handle[1], hook[2]])
        return _action(hand, to, float(action[3]), 25.0)


#: Meta-World env name -> corrected expert class (the other 46 tasks keep Meta-World's expert).
CORRECTED_EXPERTS: dict[str, type] = {
    "push-back-v3": PushBackExpert,
    "box-close-v3": BoxCloseExpert,
    "peg-insert-side-v3": PegInsertSideExpert,
    "stick-pull-v3": StickPullExpert,
}
