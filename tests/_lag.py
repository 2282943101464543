"""State trajectories from the real built-in envs (phi from the env's true position, no detector): known answers
for the action-history dynamics and sequence inference, on two games (Catcher lags, Flapper does not)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vidimit.envs import make_env
from vidimit.types import Phi, Transitions

NAMES = ("x", "y", "vx", "vy")


class DuplicateAction:
    """The env with one more action that does exactly what action `copy_of` does (an 'unused button')."""

    def __init__(self, env, copy_of: int = 0):
        import gymnasium as gym

        self.env, self.copy_of = env, copy_of
        self.n = int(env.action_space.n) + 1
        self.action_space = gym.spaces.Discrete(self.n)

    def reset(self, **kw):
        return self.env.reset(**kw)

    def step(self, a: int):
        return self.env.step(self.copy_of if a == self.n - 1 else a)


def _pos(info: dict) -> tuple[float, float]:
    if "pos_px" in info:
        return float(info["pos_px"][0]), float(info["pos_px"][1])
    return float(info["bird_x"]), float(info["bird_y"])


def play(game: str, policy: Callable[[dict, np.random.Generator], int], seed: int, steps: int,
         duplicate: bool = False, pixels: bool = False) -> tuple[Phi, np.ndarray]:
    """(phi [T+1] from the true positions, with v[0] = 0 as vidimit.phi defines it; actions [T]); `pixels`:
    the positions rounded to whole pixels, as a detector that finds the sprite's pixel sees them."""
    env = make_env(game, render_mode=None)
    if duplicate:
        env = DuplicateAction(env)
    rng = np.random.default_rng(seed)
    _, info = env.reset(seed=seed)
    pos, acts = [_pos(info)], []
    for _ in range(steps):
        a = int(policy(info, rng))
        _, _, term, trunc, info = env.step(a)
        acts.append(a)
        pos.append(_pos(info))
        if term or trunc:
            break
    p = np.asarray(pos, np.float32)
    if pixels:
        p = np.round(p)
    v = np.diff(p, axis=0, prepend=p[:1])
    filled = np.zeros(len(p), bool)
    filled[0] = True
    return Phi(values=np.concatenate([p, v], axis=1), filled=filled, names=NAMES), np.asarray(acts, np.int64)


def random_policy(n: int, p_noop: float = 0.5) -> Callable[[dict, np.random.Generator], int]:
    def act(info: dict, rng: np.random.Generator) -> int:
        return 0 if rng.random() < p_noop else int(rng.integers(1, n))
    return act


def expert_policy(game: str) -> Callable[[dict, np.random.Generator], int]:
    from vidimit.envs.experts import get_expert

    ex = get_expert(game)
    return lambda info, rng: int(ex.act(None, info))


def explorer_transitions(game: str, n_episodes: int, steps: int, seed: int, history: int = 2,
                         duplicate: bool = False, p_noop: float = 0.5, pixels: bool = False) -> Transitions:
    """(phi, a, phi', prev actions) of random play, skipping each episode's first step as the explorer does."""
    P, A, N, H = [], [], [], []
    n = 3 if game == "catcher" else 2
    n += int(duplicate)
    for e in range(n_episodes):
        phi, acts = play(game, random_policy(n, p_noop), seed + e, steps, duplicate, pixels)
        v = phi.values
        prev = np.full((len(acts), history), -1, np.int64)
        for k in range(1, history + 1):
            prev[k:, k - 1] = acts[:-k]
        P.append(v[1:-1])
        A.append(acts[1:])
        N.append(v[2:])
        H.append(prev[1:])
    return Transitions(phi=np.concatenate(P), actions=np.concatenate(A), next_phi=np.concatenate(N),
                       reward=np.ones(sum(len(a) for a in A), np.float32), prev_actions=np.concatenate(H))
