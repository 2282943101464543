"""vidimit.baselines' model-free baselines: the true-reward env the DQN learns in, its reproducibility, bad input."""

from __future__ import annotations

import numpy as np
import pytest

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.baselines import explorer_dqn, train_dqn_true_reward
from vidimit.errors import InputError
from vidimit.evaluate import rollouts
from vidimit.explorer import ExplorerConfig, TrueRewardEnv, make_env
from vidimit.frames import FrameStacker

FLAPPER = "vidimit/Flapper-v0"
TINY = ExplorerConfig(learning_starts=100, buffer_size=500, eps_decay_steps=200, target_update_interval=100,
                      train_freq=4, channels=(4, 8, 8), features=16)


def test_true_reward_env_is_the_explorers_observation_with_the_envs_reward():
    """Same seed and actions: the wrapper's reward is the raw env's, its observation the frame stack of the
    rendered frames (what the explorer and the policy see)."""
    rng = np.random.default_rng(0)
    actions = (rng.random(120) < 0.1).astype(int)
    raw, wrapped = make_env(FLAPPER, {}), TrueRewardEnv(make_env(FLAPPER, {}), FLAPPER)
    raw.reset(seed=4)
    stacker = FrameStacker()
    want = stacker.reset(raw.render())
    obs, _ = wrapped.reset(seed=4)
    assert obs.shape == (4, 80, 80) and obs.dtype == np.uint8 and wrapped.observation_space.contains(obs)
    np.testing.assert_array_equal(obs, want)
    rewards = []
    for a in actions:
        _, r_raw, t_raw, tr_raw, _ = raw.step(a)
        obs, r, term, trunc, _ = wrapped.step(a)
        np.testing.assert_array_equal(obs, stacker.push(raw.render()))
        assert r == pytest.approx(r_raw) and (term, trunc) == (t_raw, tr_raw)
        rewards.append(r)
        if term or trunc:
            break
    assert len(set(rewards)) > 1  # survival and the crash step differ: the reward really passes through
    raw.close()
    wrapped.close()


def test_dqn_true_reward_is_reproducible_and_reports_its_chunks():
    seen: list[int] = []
    a = train_dqn_true_reward(FLAPPER, {}, 300, TINY, seed=3, progress=False, chunk=120,
                              on_chunk=lambda actor: seen.append(actor.steps))
    assert seen == [120, 240, 300] and a.steps == 300
    b = train_dqn_true_reward(FLAPPER, {}, 300, TINY, seed=3, progress=False)
    c = train_dqn_true_reward(FLAPPER, {}, 300, TINY, seed=4, progress=False)
    stack = np.random.default_rng(1).integers(0, 255, (16, 4, 80, 80), dtype=np.uint8)
    import torch

    def q(actor):
        with torch.no_grad():
            return actor.model.q_net(torch.as_tensor(stack).float()).numpy()

    np.testing.assert_array_equal(q(a), q(b))  # chunked or not, same seed -> same network
    assert not np.allclose(q(a), q(c))
    ra = rollouts(a, 2, FLAPPER, {}, episodes=2, seed=7, max_steps=60, progress=False)
    rb = rollouts(b, 2, FLAPPER, {}, episodes=2, seed=7, max_steps=60, progress=False)
    np.testing.assert_array_equal(ra.lengths, rb.lengths)
    np.testing.assert_array_equal(ra.returns, rb.returns)


def test_bad_baseline_input_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="no explorer checkpoint"):
        explorer_dqn(tmp_path)
    (tmp_path / "checkpoint").mkdir()
    (tmp_path / "checkpoint" / "explorer.zip").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable explorer checkpoint"):
        explorer_dqn(tmp_path)
    with pytest.raises(InputError, match="steps"):
        train_dqn_true_reward(FLAPPER, {}, 0, TINY)


def test_bc_from_true_actions_sees_videos_of_another_resolution_as_learn_does(tmp_path, monkeypatch):
    """learn rescales a video of the env's shape at another size to the env's size; BC from the true actions,
    told the env, reads the frames the same way (and leaves a video of another shape alone)."""
    import vidimit.baselines as B  # noqa: N812
    from vidimit.explorer import env_render_size
    from vidimit.video import resize_to_match

    env_wh = env_render_size(FLAPPER)
    assert env_wh == (288, 512)
    assert resize_to_match((216, 384), env_wh) == (288, 512)
    assert resize_to_match((288, 512), env_wh) is None
    assert resize_to_match((300, 400), env_wh) is None  # another shape: a resize cannot undo a crop
    from vidimit.video import VideoWriter

    (tmp_path / "truth").mkdir()
    with VideoWriter(tmp_path / "v.mp4", 30, (216, 384)) as w:
        for k in range(5):
            w.write(np.full((384, 216, 3), 40 * k, np.uint8))
    np.savez(tmp_path / "truth" / "v.npz", actions=np.array([0, 1, 0, 1], np.int64))
    seen = []
    monkeypatch.setattr(B, "load_frames80", lambda v, resize=None: seen.append(resize) or np.zeros((5, 80, 80),
                                                                                                    np.uint8))
    monkeypatch.setattr(B, "train_policy", lambda *a, **k: "trained")
    assert B.bc_from_true_actions([tmp_path], env_id=FLAPPER) == "trained"
    assert B.bc_from_true_actions([tmp_path]) == "trained"
    assert seen == [(288, 512), None]
