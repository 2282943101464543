"""The heuristic reward of eq. (1), on values worked out by hand."""

import math

import numpy as np
import pytest

from vidimit.reward import RewardConfig, heuristic_reward, reward_dims


def test_formula_known_values():
    cfg = RewardConfig(k=2.0, sigma=3.0)
    assert heuristic_reward(np.array([10.0, 20.0]), np.array([10.0, 20.0]), cfg) == pytest.approx(2.0)
    # |d|^2 = 3^2 + 4^2 = 25 -> 2 * exp(-25 / 18)
    assert heuristic_reward(np.array([0.0, 0.0]), np.array([3.0, 4.0]), cfg) == pytest.approx(2 * math.exp(-25 / 18))
    # a miss of exactly sigma along one axis: k * exp(-1/2)
    assert heuristic_reward(np.array([0.0]), np.array([3.0]), cfg) == pytest.approx(2 * math.exp(-0.5))


def test_batched_and_monotone():
    cfg = RewardConfig()
    pred = np.zeros((5, 2))
    actual = np.stack([np.arange(5.0), np.zeros(5)], axis=1)
    r = heuristic_reward(pred, actual, cfg)
    assert r.shape == (5,) and r.dtype == np.float32
    assert np.all(np.diff(r) < 0) and r[0] == pytest.approx(cfg.k)


def test_dims_and_validation():
    assert list(reward_dims(("x", "y", "vx", "vy"), RewardConfig())) == [0, 1]
    assert list(reward_dims(("a", "b"), RewardConfig())) == [0, 1]  # no x/y: all dims
    assert list(reward_dims(("x", "y", "vx"), RewardConfig(dims=None))) == [0, 1, 2]
    with pytest.raises(ValueError):
        RewardConfig(sigma=0)
    with pytest.raises(ValueError):
        heuristic_reward(np.zeros(2), np.zeros(3), RewardConfig())
