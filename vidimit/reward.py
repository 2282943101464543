"""The heuristic reward of the paper's eq. (1): how closely the explorer's next phi matches the expert's predicted one.

    r_t = k * exp(-|phi_hat_{t+1} - phi(s_{t+1})|^2 / (2 sigma^2))

`phi_hat` comes from the next-phi predictor (vidimit.predictor) run on the explorer's own history, and
`phi(s_{t+1})` from the SAME detector the expert videos went through, run on the env's rendered frame:
never from the env's true state, which a video would not give us either.

The distance is taken over the phi components named in `RewardConfig.dims` (default: the positions x, y, in
pixels). With phi = (x, y, vx, vy) and backward-difference velocities, an error in vy_{t+1} equals the error in
y_{t+1} once y_t is known, so adding the velocities would only count the same miss twice.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RewardConfig:
    """k: gain (the reward's maximum). sigma: the miss, in phi units (px for positions), at which r = k*exp(-1/2).

    The expert's next position is predictable to a few pixels (see predictor/val_error_px), so sigma of that
    order rewards "moving like the expert" while still ranking near misses above far ones.
    """

    k: float = 1.0
    sigma: float = 4.0
    dims: tuple[str, ...] | None = ("x", "y")  # phi names the distance is taken over; None = all of them

    def __post_init__(self) -> None:
        if not (self.k > 0 and self.sigma > 0):
            raise ValueError(f"RewardConfig needs k > 0 and sigma > 0, got k={self.k}, sigma={self.sigma}")


def heuristic_reward(pred_phi: np.ndarray, actual_phi: np.ndarray, cfg: RewardConfig) -> np.ndarray | float:
    """Eq. (1) on arrays [..., D] (already restricted to the reward's dims); returns [...] (a float for [D])."""
    pred = np.asarray(pred_phi, np.float64)
    actual = np.asarray(actual_phi, np.float64)
    if pred.shape != actual.shape:
        raise ValueError(f"heuristic_reward: pred {pred.shape} and actual {actual.shape} differ")
    sq = np.sum((pred - actual) ** 2, axis=-1)
    r = cfg.k * np.exp(-sq / (2.0 * cfg.sigma**2))
    return float(r) if np.ndim(r) == 0 else r.astype(np.float32)


def reward_dims(names: Sequence[str], cfg: RewardConfig) -> np.ndarray:
    """Indices of `cfg.dims` in the phi `names` (all of them when cfg.dims is None or none of them exist)."""
    if cfg.dims is None:
        return np.arange(len(names))
    idx = [i for i, n in enumerate(names) if n in cfg.dims]
    return np.asarray(idx if idx else range(len(names)), dtype=np.int64)
