"""Prioritised sampling: frequencies follow (r + eps)^alpha."""

import numpy as np
import pytest

from vidimit.replay import ReplayBuffer, ReplayConfig


def _buffer(rewards, cfg):
    buf = ReplayBuffer(cfg)
    for i, r in enumerate(rewards):
        buf.add(np.array([i, 0.0]), i % 2, np.array([i + 1, 0.0]), r)
    return buf


def test_sampling_frequencies_match_priorities():
    rewards = [0.0, 0.1, 0.5, 1.0]
    cfg = ReplayConfig(alpha=0.6, eps=0.05)
    buf = _buffer(rewards, cfg)
    expected = (np.array(rewards) + 0.05) ** 0.6
    expected /= expected.sum()
    assert np.allclose(buf.probabilities(), expected)
    s = buf.sample(200_000, np.random.default_rng(0))
    freq = np.bincount(s.phi[:, 0].astype(int), minlength=4) / 200_000
    assert np.allclose(freq, expected, atol=0.005)
    # Each sampled row is a whole transition, not a mix of rows.
    assert np.array_equal(s.next_phi[:, 0], s.phi[:, 0] + 1)
    assert np.array_equal(s.actions, s.phi[:, 0].astype(int) % 2)


def test_alpha_zero_is_uniform_and_zero_reward_is_reachable():
    buf = _buffer([0.0, 0.0, 1.0, 1.0], ReplayConfig(alpha=0.0))
    assert np.allclose(buf.probabilities(), 0.25)
    buf = _buffer([0.0, 1.0], ReplayConfig(alpha=1.0, eps=0.05))
    assert buf.probabilities()[0] == pytest.approx(0.05 / 1.1)


def test_capacity_save_load(tmp_path):
    buf = _buffer([0.1 * i for i in range(10)], ReplayConfig(capacity=6))
    assert len(buf) == 6
    tr = buf.as_transitions()
    assert tr.phi[0, 0] == 4 and tr.actions.dtype == np.int64
    buf.save(tmp_path / "replay.npz")
    back = ReplayBuffer.load(tmp_path / "replay.npz")
    assert np.array_equal(back.as_transitions().phi, tr.phi)
    assert np.allclose(back.as_transitions().reward, tr.reward)
    ReplayBuffer().save(tmp_path / "empty.npz")
    assert len(ReplayBuffer.load(tmp_path / "empty.npz")) == 0
