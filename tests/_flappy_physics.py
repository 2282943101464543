"""The classic Flappy Bird physics in a few lines of numpy: a known answer for dynamics and inference tests.

vy' = -9 if flap else min(vy + 1, 10);  y' = y + vy'  (x is constant). Positions start at y0 with vy0 = -9.
"""

from __future__ import annotations

import numpy as np

from vidimit.types import Phi, Transitions

X_PX = 60.0
FLAP_VY, MAX_VY, GRAVITY = -9.0, 10.0, 1.0


def step(y: float, vy: float, flap: int) -> tuple[float, float]:
    vy = FLAP_VY if flap else min(vy + GRAVITY, MAX_VY)
    return y + vy, vy


def rollout(policy, T: int, rng: np.random.Generator, y0: float = 250.0, floor_px: float = 480.0):
    """Positions [<=T+1] and actions [<=T] under policy(y, vy, rng) -> 0/1; stops when the bird hits the floor."""
    ys, acts = [y0], []
    y, vy = y0, FLAP_VY
    for _ in range(T):
        a = int(policy(y, vy, rng))
        y, vy = step(y, vy, a)
        acts.append(a)
        ys.append(y)
        if y >= floor_px:
            break
    return np.asarray(ys, np.float32), np.asarray(acts, np.int64)


def expert_policy(target_px: float):
    """Flap whenever the bird would fall below the target height; at the top of a climb it flaps again at vy=-9,
    which is the hard case for inference (flap -> vy' = -9, no flap -> vy' = -8: one pixel apart)."""
    def act(y, vy, rng):
        return int(y + min(vy + 1, MAX_VY) > target_px + rng.normal(0, 3))
    return act


def random_policy(p_flap: float = 0.2):
    return lambda y, vy, rng: int(rng.random() < p_flap)


def phi_of(ys: np.ndarray, rng: np.random.Generator | None = None, noise_px: float = 0.0) -> Phi:
    """(x, y, vx, vy) with backward differences and a first velocity of 0, as vidimit.phi defines them."""
    y = ys.astype(np.float64) + (rng.normal(0, noise_px, len(ys)) if noise_px and rng is not None else 0.0)
    x = np.full(len(ys), X_PX) + (rng.normal(0, noise_px, len(ys)) if noise_px and rng is not None else 0.0)
    vx = np.diff(x, prepend=x[0])
    vy = np.diff(y, prepend=y[0])
    vals = np.stack([x, y, vx, vy], axis=1).astype(np.float32)
    return Phi(values=vals, filled=np.zeros(len(ys), bool), names=("x", "y", "vx", "vy"))


def explorer_transitions(n_episodes: int, rng: np.random.Generator, noise_px: float = 0.0) -> Transitions:
    """(phi, a, phi') from random-flapping episodes, skipping each episode's first step (velocity unobserved)."""
    P, A, N = [], [], []
    for _ in range(n_episodes):
        ys, acts = rollout(random_policy(rng.uniform(0.05, 0.3)), 300, rng, y0=rng.uniform(100, 400))
        v = phi_of(ys, rng, noise_px).values
        P.append(v[1:-1])
        A.append(acts[1:])
        N.append(v[2:])
    phi, act, nxt = np.concatenate(P), np.concatenate(A), np.concatenate(N)
    return Transitions(phi=phi, actions=act, next_phi=nxt, reward=np.ones(len(phi), np.float32))


class TrueDynamics:
    """f exactly, on phi = (x, y, vx, vy): the known answer for inference."""

    n_actions = 2

    def predict_all(self, phi: np.ndarray) -> np.ndarray:
        out = np.repeat(phi[:, None, :].astype(np.float32), 2, axis=1)
        for a in (0, 1):
            vy = np.full(len(phi), FLAP_VY) if a else np.minimum(phi[:, 3] + GRAVITY, MAX_VY)
            out[:, a, 1] = phi[:, 1] + vy
            out[:, a, 2] = 0.0
            out[:, a, 3] = vy
        return out
