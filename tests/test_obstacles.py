"""The obstacle avoider env and its hand-made expert (paper 3.2)."""

import numpy as np
import pytest

from vidimit.envs.obstacles import (
    AGENT_RADIUS,
    MAX_STEP,
    OBSTACLE_RADIUS,
    OBSTACLES_ID,
    ObstaclesEnv,
    ObstaclesExpert,
    heuristic,
)


@pytest.mark.parametrize("n", [1, 2])
def test_check_env(n):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    env = gym.make(OBSTACLES_ID, n_obstacles=n, render_mode="rgb_array")
    check_env(env.unwrapped)
    assert env.observation_space.shape == (8 + 4 * n,)
    assert env.spec.max_episode_steps == 200


def test_observation_layout_and_position_control():
    env = ObstaclesEnv(n_obstacles=2)
    obs, _ = env.reset(seed=3)
    agent, target = obs[0:2], obs[2:4]
    obst = obs[4:8].reshape(2, 2)
    np.testing.assert_allclose(obs[8:10], 0.0)  # no velocity yet
    np.testing.assert_allclose(obs[10:12], target - agent, atol=1e-5)
    np.testing.assert_allclose(obs[12:16], (obst - agent).ravel(), atol=1e-5)
    obs2, *_ = env.step(np.array([0.5, -1.0], np.float32))
    np.testing.assert_allclose(obs2[0:2] - agent, [0.5 * MAX_STEP, -MAX_STEP], atol=1e-5)
    np.testing.assert_allclose(obs2[8:10], [0.5 * MAX_STEP, -MAX_STEP], atol=1e-5)
    obs3, *_ = env.step(np.array([7.0, 0.0], np.float32))  # out-of-range actions are clipped to the bound
    np.testing.assert_allclose(obs3[0] - obs2[0], MAX_STEP, atol=1e-5)


def test_reward_progress_collision_arrival():
    env = ObstaclesEnv(n_obstacles=1)
    env.reset(seed=0)
    env.agent, env.target, env.obstacles = np.array([2.0, 2.0]), np.array([8.0, 2.0]), np.array([[5.0, 8.0]])
    _, r, term, _, _ = env.step(np.array([1.0, 0.0]))
    assert r == pytest.approx(10.0 * MAX_STEP) and not term
    env.obstacles = np.array([[2.25 + MAX_STEP + OBSTACLE_RADIUS + AGENT_RADIUS - 0.01, 2.0]])
    _, r, term, _, info = env.step(np.array([1.0, 0.0]))
    assert term and info["collided"] and r == pytest.approx(10.0 * MAX_STEP - 100.0)
    env.obstacles = np.array([[5.0, 8.0]])
    env.agent = np.array([7.9, 2.0])
    _, r, term, _, info = env.step(np.array([0.4, 0.0]))
    assert term and info["arrived"] and r == pytest.approx(100.0 + 10.0 * 0.1, abs=1e-6)


def test_seeded_reset_is_deterministic_and_obstacle_blocks_straight_line():
    env = ObstaclesEnv(n_obstacles=1)
    a, _ = env.reset(seed=11)
    b, _ = env.reset(seed=11)
    np.testing.assert_array_equal(a, b)
    collisions = 0
    for seed in range(30):  # going straight at the target hits the obstacle: avoidance is the task
        obs, _ = env.reset(seed=seed)
        for _ in range(200):
            d = obs[2:4] - obs[0:2]
            obs, _, term, _, info = env.step(d / max(np.abs(d).max(), 1e-9))
            if term:
                break
        collisions += info["collided"]
    assert collisions == 30


@pytest.mark.parametrize("n", [1, 2])
def test_expert_never_collides_and_arrives(n):
    env = ObstaclesEnv(n_obstacles=n)
    expert = ObstaclesExpert(env)
    for seed in range(200):
        obs, info = env.reset(seed=seed)
        expert.reset()
        for _ in range(200):
            action = expert.act(obs, info)
            assert env.action_space.contains(action)
            obs, _, term, _, info = env.step(action)
            assert not info["collided"], f"expert collided, seed {seed}"
            if term:
                break
        assert info["arrived"], f"expert did not arrive, seed {seed}"


def test_heuristic_is_a_pure_function_of_obs():
    env = ObstaclesEnv(n_obstacles=2)
    obs, _ = env.reset(seed=5)
    np.testing.assert_array_equal(heuristic(env, obs), heuristic(env, obs.copy()))


def test_rgb_array_render():
    env = ObstaclesEnv(n_obstacles=2, render_mode="rgb_array")
    env.reset(seed=1)
    frame = env.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    red = (frame[..., 0] > 180) & (frame[..., 1] < 90)
    ys, xs = np.nonzero(red)
    ax, ay = env.agent * 256 / 10.0
    assert abs(xs.mean() - ax) < 3 and abs(ys.mean() - (256 - ay)) < 3  # the agent is drawn where it is
