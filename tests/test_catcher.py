"""The Catcher env and its expert: gymnasium's checker, the one-step input lag, determinism, the expert's play."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from vidimit.envs import CATCHER_ID, make_env
from vidimit.envs import catcher as C  # noqa: N812
from vidimit.envs.experts import CatcherExpert, get_expert


def make() -> gym.Env:
    return gym.make(CATCHER_ID, render_mode="rgb_array")


def test_check_env_and_registration():
    env = make()
    check_env(env.unwrapped, skip_render_check=False)
    assert env.spec.max_episode_steps == 1000
    assert make_env("catcher").spec.id == CATCHER_ID
    assert env.action_space.n == 3
    assert env.observation_space.shape == (210, 160, 3)  # smaller than Flapper's 512 x 288


def _moves(actions: list[int], x0: int = 70) -> list[float]:
    """The paddle's x after each of `actions`, from left column x0 with nothing falling."""
    env = make()
    _, info = env.reset(seed=0, options={"paddle_x": x0})
    xs = [float(info["pos_px"][0])]
    for a in actions:
        _, _, _, _, info = env.step(a)
        xs.append(float(info["pos_px"][0]))
    return xs


def test_a_press_moves_half_now_and_half_one_step_later():
    R, L, N = C.RIGHT, C.LEFT, C.NOOP
    half = C.PADDLE_SPEED // 2
    # one press: half on its own step, the other half on the NEXT step, nothing after
    assert np.diff(_moves([R, N, N, N])).tolist() == [half, half, 0, 0]
    assert np.diff(_moves([L, N, N])).tolist() == [-half, -half, 0]
    # held: full speed from the second step; a reversal cancels the lagging half (so (phi_t, phi_t+1) alone
    # cannot tell R after L from L after R or from NOOP after NOOP)
    assert np.diff(_moves([R, R, R, N])).tolist() == [half, 2 * half, 2 * half, half]
    assert np.diff(_moves([R, L, N])).tolist() == [half, 0, -half]
    # the lag in its plainest form: the step after an action differs by which action it was
    after = {a: np.diff(_moves([a, N]))[1] for a in (N, R, L)}
    assert after == {N: 0, R: half, L: -half}


def test_paddle_touches_both_walls_and_is_clipped_there():
    left = _moves([C.LEFT] * 40, x0=10)
    right = _moves([C.RIGHT] * 40, x0=100)
    assert min(left) == (C.PADDLE_W - 1) / 2  # left column 0: the sprite reaches the frame's edge
    assert max(right) == C.PADDLE_X_MAX + (C.PADDLE_W - 1) / 2  # right column 159
    env = make()
    obs, _ = env.reset(seed=0, options={"paddle_x": 0})
    rows = obs[C.PADDLE_Y:C.PADDLE_Y + C.PADDLE_H]
    assert (rows[:, :C.PADDLE_W] == C.PADDLE_COLOR).all()
    # the paddle's colour also fills the floor band: a static look-alike
    assert (obs[C.FLOOR_Y:] == C.PADDLE_COLOR).all()


def test_catch_and_miss_and_lives():
    env = make()
    x = 60
    # an object right above the paddle is caught; one far to the side is missed and costs a life
    env.reset(seed=0, options={"paddle_x": x, "objects": [(x + 4, C.PADDLE_Y - 8), (x + 60, C.PADDLE_Y - 8)]})
    total, lives = 0.0, []
    for _ in range(6):
        _, r, term, _, info = env.step(C.NOOP)
        total += r
        lives.append(info["lives"])
    assert total == 1.0 and lives[-1] == C.LIVES - 1 and not term
    # three misses end the episode
    env.reset(seed=0, options={"paddle_x": 0, "objects": [(150, C.PADDLE_Y - 4 * k) for k in range(3)]})
    for _ in range(20):
        _, _, term, _, info = env.step(C.NOOP)
        if term:
            break
    assert term and info["lives"] == 0


def test_objects_are_2x4_pixels():
    env = make()
    obs0, _ = env.reset(seed=0, options={"paddle_x": 0, "objects": [(80, 100)]})
    bg = C._background()
    diff = np.any(obs0 != bg, axis=2)
    diff[C.PADDLE_Y:C.PADDLE_Y + C.PADDLE_H] = False
    diff[:C.HUD_H] = False
    ys, xs = np.nonzero(diff)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (80, 81, 100, 103)


def _rollout(seed: int, n: int) -> tuple[list[np.ndarray], list[dict]]:
    env = make()
    rng = np.random.default_rng(5)  # a fixed, action-only random sequence
    obs, info = env.reset(seed=seed)
    frames, infos = [obs], [info]
    for _ in range(n):
        obs, _, term, trunc, info = env.step(int(rng.integers(3)))
        frames.append(obs)
        infos.append(info)
        if term or trunc:
            break
    return frames, infos


def test_same_seed_same_frames_and_truth():
    (fa, ia), (fb, ib) = _rollout(3, 200), _rollout(3, 200)
    assert len(fa) == len(fb)
    for x, y in zip(fa, fb, strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(ia, ib, strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    fc, _ = _rollout(4, 200)
    assert not all(np.array_equal(x, y) for x, y in zip(fa, fc, strict=False))


def _play(seed: int) -> tuple[float, int, int, np.ndarray]:
    env = make()
    expert = get_expert(CATCHER_ID)
    obs, info = env.reset(seed=seed)
    expert.reset()
    ret, acts = 0.0, []
    while True:
        a = expert.act(obs, info)
        acts.append(a)
        obs, r, term, trunc, info = env.step(a)
        ret += r
        if term or trunc:
            return ret, len(acts), info["lives"], np.bincount(acts, minlength=3) / len(acts)


@pytest.mark.parametrize("seed", [100, 101, 102, 103])
def test_expert_catches_everything(seed):
    ret, n, lives, rates = _play(seed)
    assert n == 1000 and lives == C.LIVES  # not one miss in 1000 steps
    assert ret >= 28  # one object every 24..36 steps
    assert (rates[1:] > 0.1).all() and rates[0] > 0.3  # it moves both ways and waits


def test_expert_is_deterministic_and_far_better_than_chance():
    assert _play(7)[0] == _play(7)[0]
    env = make()
    env.reset(seed=7)
    rng = np.random.default_rng(0)
    ret = 0.0
    while True:
        _, r, term, trunc, _ = env.step(int(rng.integers(3)))
        ret += r
        if term or trunc:
            break
    assert ret <= 0.25 * _play(7)[0]


def test_expert_rule_leans_to_the_next_object_and_accounts_for_the_lag():
    ex = CatcherExpert()
    info = {"paddle_x": 60, "pending_dx": 0, "objects": np.array([[100.0, 150.0], [10.0, 60.0]], np.float32)}
    assert ex.target_x(info) == 100.5 - ex.lean_px  # the first object's centre, leaning towards the second
    assert ex.rule(info) == C.RIGHT
    # already moving towards the target: where the paddle will be once the press has finished decides
    at = {"paddle_x": 83, "pending_dx": 0, "objects": np.array([[90.0, 150.0]], np.float32)}
    assert ex.rule(at) == C.NOOP
    coming = {**at, "paddle_x": 80, "pending_dx": 3}
    assert ex.rule(coming) == C.NOOP
    assert ex.rule({**at, "objects": np.zeros((0, 2), np.float32)}) == C.NOOP


def test_env_declares_its_sprite_for_the_generic_detector():
    from vidimit.detectors import make_detector

    sp = C.CatcherEnv.agent_sprites()
    assert len(sp) == 1 and sp[0].shape == (C.PADDLE_H, C.PADDLE_W, 4)
    assert make_detector(None, CATCHER_ID).name == "catcher"
    assert make_detector("catcher").name == "catcher"
    assert make_detector(f"env:{CATCHER_ID}").name == f"env:{CATCHER_ID}"


def test_record_catcher_videos_with_truth(tmp_path):
    from vidimit.record import RecordConfig, record
    from vidimit.video import open_video

    man = record(tmp_path / "rec", RecordConfig(env_id="catcher", episodes=2, seed=5, max_steps=60), progress=False)
    assert man["env_id"] == CATCHER_ID and man["size"] == {"width": 160, "height": 210}
    assert man["expert"]["name"] == "CatcherExpert"
    truth = np.load(tmp_path / "rec" / "truth" / "catcher_s0005.npz")
    assert truth["actions"].shape == (60,) and truth["pos_px"].shape == (61, 2)
    assert set(np.unique(truth["actions"])) <= {0, 1, 2}
    frames = list(open_video(tmp_path / "rec" / "catcher_s0005.mp4"))
    assert len(frames) == 61 and frames[0].shape == (210, 160, 3)
