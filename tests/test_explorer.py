"""The estimated-reward wrapper in the real Flapper env with the real detector: what it records, and its reward.

The test reads the env's `info` to check the wrapper's phi against the truth; the wrapper itself never does.
"""

import tempfile

import numpy as np
import pytest
import torch

import vidimit.envs  # noqa: F401  (registers vidimit/Flapper-v0)
from vidimit.detectors import make_detector
from vidimit.explorer import EstimatedRewardEnv, Explorer, ExplorerConfig, check_env, epsilon, render_rgb
from vidimit.phi import OnlinePhi, PhiConfig
from vidimit.predictor import PredictorConfig, train_predictor
from vidimit.replay import ReplayBuffer
from vidimit.reward import RewardConfig, heuristic_reward

torch.set_num_threads(1)
ENV_ID = "vidimit/Flapper-v0"
NAMES = PhiConfig().names


@pytest.fixture(scope="module")
def predictor():
    # A quickly fitted predictor (on made-up ballistic tracks): the wrapper only needs one that runs online.
    rng = np.random.default_rng(0)
    phis, frames = [], []
    for _ in range(2):
        y = 250 + np.cumsum(rng.integers(-3, 4, 120)).astype(np.float32)
        v = np.diff(y, prepend=y[0])
        phis.append(np.stack([np.full(120, 74.0), y, np.zeros(120), v], 1).astype(np.float32))
        frames.append(rng.integers(0, 255, (120, 80, 80), dtype=np.uint8))
    return train_predictor(phis, frames, PredictorConfig(steps=5, eval_every=5, hidden=8), 0, names=NAMES)


def _wrapped(predictor, buffer, reward_cfg=None):
    import gymnasium as gym

    env = gym.make(ENV_ID, render_mode="rgb_array")
    return EstimatedRewardEnv(env, make_detector(None, ENV_ID), OnlinePhi(PhiConfig(anchor="centre")), predictor,
                              reward_cfg or RewardConfig(), buffer, NAMES, env_id=ENV_ID)


def test_records_true_transitions_and_the_eq1_reward(predictor):
    buf = ReplayBuffer()
    w = _wrapped(predictor, buf)
    assert w.observation_space.shape == (4, 80, 80)
    stack, info = w.reset(seed=0)
    assert stack.shape == (4, 80, 80) and stack.dtype == np.uint8
    ys = [info["bird_y"]]
    acts, rewards, terms = [], [], []
    rng = np.random.default_rng(0)
    for _ in range(60):
        a = int(ys[-1] > 260) if rng.random() < 0.8 else int(rng.random() < 0.5)  # hover, with some noise
        pred_before = w._pred_next.copy()
        stack, r, term, trunc, info = w.step(a)
        phi_next = w._phi
        assert r == pytest.approx(float(heuristic_reward(pred_before[:2], phi_next[:2], w.reward_cfg)), rel=1e-5)
        assert 0.0 <= r <= w.reward_cfg.k and "env_reward" in info
        acts.append(a)
        rewards.append(r)
        terms.append(term)
        ys.append(info["bird_y"])
        if term or trunc:
            break
    tr = buf.as_transitions()
    # the first step has no measured velocity; nothing is recorded for it, nor for a crash step
    expected = len(acts) - 1 - int(terms[-1])
    assert len(tr) == expected
    # recorded steps 1..: phi = (x, y, vx, vy) measured by the detector matches the env's truth
    true_y = np.asarray(ys, np.float32)
    assert np.allclose(tr.phi[:, 1], true_y[1:1 + len(tr)], atol=0.5)
    assert np.allclose(tr.next_phi[:, 1], true_y[2:2 + len(tr)], atol=0.5)
    assert np.allclose(tr.next_phi[:, 3], np.diff(true_y)[1:1 + len(tr)], atol=0.5)
    assert np.array_equal(tr.actions, np.asarray(acts[1:1 + len(tr)]))
    assert np.allclose(tr.reward, rewards[1:1 + len(tr)])
    # with each transition, the actions before it (a_{t-1} first; -1 before the episode's start), for f's history
    assert tr.prev_actions is not None and tr.prev_actions.shape == (len(tr), 2)
    assert np.array_equal(tr.prev_actions[:, 0], np.asarray(acts[:len(tr)]))
    assert tr.prev_actions[0, 1] == -1 and np.array_equal(tr.prev_actions[1:, 1], np.asarray(acts[:len(tr) - 1]))


def test_epsilon_schedule_and_env_checks():
    cfg = ExplorerConfig(eps_start=1.0, eps_end=0.1, eps_decay_steps=100)
    assert epsilon(0, cfg) == 1.0 and epsilon(50, cfg) == pytest.approx(0.55)
    assert epsilon(10_000, cfg) == pytest.approx(0.1)
    import gymnasium as gym

    from vidimit.errors import InputError

    with pytest.raises(InputError, match="Discrete"):
        check_env(gym.make("Pendulum-v1", render_mode="rgb_array"), "Pendulum-v1")
    with pytest.raises(InputError, match="render_mode"):
        check_env(gym.make(ENV_ID), ENV_ID)
    with pytest.raises(InputError, match="rgb_array"):
        render_rgb(type("E", (), {"render": lambda self: None})(), "x")


def test_dqn_explores_continues_across_calls_and_saves(predictor, tmp_path, monkeypatch):
    # SB3's default logger makes an empty SB3-<date> folder in the temp dir at every learn call: none may appear
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    buf = ReplayBuffer()
    cfg = ExplorerConfig(learning_starts=40, buffer_size=500, train_freq=8, eps_decay_steps=200,
                         target_update_interval=50)
    ex = Explorer(_wrapped(predictor, buf), cfg, seed=0)
    logs = []
    ex.explore(80, log=lambda m, s, v: logs.append(m), progress=False)
    assert ex.steps == 80 and len(buf) > 0
    ex.explore(176, log=lambda m, s, v: logs.append(m), progress=False)
    assert ex.steps == 256
    assert ex.model.exploration_rate == pytest.approx(epsilon(256, cfg), abs=0.03)  # not restarted per call
    assert "explorer/td_loss" in logs  # the quiet logger still holds SB3's TD loss (step 250)
    ex.save(tmp_path / "explorer.zip")
    back = Explorer(_wrapped(predictor, ReplayBuffer()), cfg, seed=0, model_path=tmp_path / "explorer.zip")
    assert back.steps == 256
    obs = np.zeros((4, 80, 80), np.uint8)
    assert back.model.predict(obs, deterministic=True)[0] == ex.model.predict(obs, deterministic=True)[0]
    back.explore(24, progress=False)  # a loaded model gets the quiet logger too
    assert back.steps == 280
    assert not list(tmp.glob("SB3-*")), sorted(p.name for p in tmp.iterdir())


def test_episode_ends_when_the_agent_is_lost(predictor):
    # A detector for another look of the bird (the night theme's colours) does not find the day bird: the episode
    # ends after `lost_patience` misses, long before the bird could crash.
    buf = ReplayBuffer()
    w = _wrapped(predictor, buf)
    w.detector = make_detector("flapper:night")
    w.lost_patience = 3
    w.reset(seed=1)
    misses, info, term, steps = 0, {}, False, 0
    for steps in range(1, 200):
        _, r, term, trunc, info = w.step(steps % 8 == 0)
        misses = misses + 1 if not w.detector_found else 0
        if term or trunc:
            break
    assert term and info["agent_lost"] and misses == 3 and r == 0.0 and steps <= 20
    assert w.lost_episodes == 1
