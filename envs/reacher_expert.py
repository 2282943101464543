"""An analytic expert for gymnasium's MuJoCo `Reacher-v5` (paper 3.1 uses roboschool's reacher; this is its stand-in).

Inverse kinematics gives the joint angles that put the fingertip on the target; a PD controller on the joint
torques drives the arm there. No learning, so the expert's state trajectories cost nothing to make and are
reproducible. Reads only the observation (gymnasium style `heuristic(env, obs)`):

    obs = [cos q1, cos q2, sin q1, sin q2, target x, target y, dq1, dq2, fingertip-target x, y]

Two-link IK (link lengths `LINK1`, `LINK2`, from reacher.xml): with d = |target|,
cos q2 = (d^2 - l1^2 - l2^2) / (2 l1 l2) and q1 = atan2(ty, tx) - atan2(l2 sin q2, l1 + l2 cos q2); of the two
elbow solutions the one nearer the current q2 is taken (shorter path, no flipping). Torque
`clip(KP * wrap(q* - q) - KD * dq, -MAX_TORQUE, MAX_TORQUE)`. Reacher-v5's reward charges |a|^2 per step as much
as the fingertip distance, so a gentle reach earns more than a fast one: the gains and the torque bound were chosen
by a grid search (KP 0.2-0.7, KD 0.02-0.15, bound 0.2-1) on the true return of 30 episodes with reset seeds
20000-20029, which no demo (seeds 0+) or test episode (10000+) uses. That took the expert from -5.24 (KP 0.5,
KD 0.1, bound 1) to -4.16 there; over 50 other episodes (seeds 30000+) it scores -3.87.
"""

from __future__ import annotations

import math

import numpy as np

LINK1 = 0.1
LINK2 = 0.11
KP = 0.3  # action units per radian of angle error
KD = 0.05  # action units per rad/s
MAX_TORQUE = 0.35  # |action| bound the expert keeps to (the env allows 1): torque is charged in the reward
Q2_LIMIT = 3.0  # reacher.xml joint1 range
PHI_SLICE = (0, 1, 2, 3, 6, 7)  # phi = the joint angles (as cos, sin) and joint velocities: what torque moves
PHI_NAMES = ("cos_q1", "cos_q2", "sin_q1", "sin_q2", "dq1", "dq2")
DEMO_STEPS = 100  # the paper's demos are 100 steps long (Reacher-v5's own episodes are 50)


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def joint_target(obs: np.ndarray) -> np.ndarray:
    """The joint angles (q1*, q2*) that put the fingertip on the target (nearest elbow solution)."""
    q2_now = math.atan2(obs[3], obs[1])
    tx, ty = float(obs[4]), float(obs[5])
    d2 = tx * tx + ty * ty
    c2 = np.clip((d2 - LINK1**2 - LINK2**2) / (2 * LINK1 * LINK2), -1.0, 1.0)
    best = None
    for q2 in (math.acos(c2), -math.acos(c2)):
        q2 = float(np.clip(q2, -Q2_LIMIT, Q2_LIMIT))
        q1 = math.atan2(ty, tx) - math.atan2(LINK2 * math.sin(q2), LINK1 + LINK2 * math.cos(q2))
        cost = abs(q2 - q2_now)
        if best is None or cost < best[0]:
            best = (cost, q1, q2)
    return np.array(best[1:])


def heuristic(env, obs: np.ndarray) -> np.ndarray:
    """PD torques [2] in [-MAX_TORQUE, MAX_TORQUE] towards the IK solution; `env` is unused (gymnasium signature)."""
    obs = np.asarray(obs, np.float64)
    q = np.array([math.atan2(obs[2], obs[0]), math.atan2(obs[3], obs[1])])
    q_star = joint_target(obs)
    err = np.array([_wrap(q_star[0] - q[0]), q_star[1] - q[1]])  # q2 is a bounded hinge: no wrapping
    return np.clip(KP * err - KD * obs[6:8], -MAX_TORQUE, MAX_TORQUE).astype(np.float32)


class ReacherExpert:
    """`heuristic` behind the expert registry's interface: `reset()` and `act(obs, info) -> action`."""

    def __init__(self, env=None):
        self.env = env

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray, info: dict | None = None) -> np.ndarray:
        return heuristic(self.env, obs)
