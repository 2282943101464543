"""The scripted Flapper expert: it survives, it is stateless, and its rule does what it says."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from vidimit.envs import FLAPPER_ID
from vidimit.envs.experts import FlapperExpert, get_expert
from vidimit.errors import InputError


def _play(expert: FlapperExpert, seed: int, steps: int = 1000) -> tuple[bool, float, float]:
    env = gym.make(FLAPPER_ID)
    obs, info = env.reset(seed=seed)
    expert.reset()
    ret, flaps = 0.0, 0
    for _ in range(steps):
        a = expert.act(obs, info)
        flaps += a
        obs, r, term, _, info = env.step(a)
        ret += r
        if term:
            return False, ret, flaps / steps
    return True, ret, flaps / steps


@pytest.mark.parametrize("seed", [100, 101, 102])
def test_expert_survives_1000_steps(seed):
    alive, ret, flap_rate = _play(FlapperExpert(), seed)
    assert alive
    assert ret >= 120  # 0.1 x 1000 steps + one point per pipe (about 25 in 1000 steps)
    assert 0.03 < flap_rate < 0.15  # flaps now and then, not every step


def test_get_expert():
    assert isinstance(get_expert(FLAPPER_ID), FlapperExpert)
    assert isinstance(get_expert("flapper"), FlapperExpert)
    with pytest.raises(InputError, match="no scripted expert"):
        get_expert("CartPole-v1", gym.make("CartPole-v1"))


def test_register_expert_for_another_env(monkeypatch):
    from vidimit.envs import experts

    monkeypatch.setattr(experts, "EXPERTS", dict(experts.EXPERTS))
    experts.register_expert("CartPole-v1", lambda: FlapperExpert(name="stand-in"))
    assert get_expert("CartPole-v1").name == "stand-in"


def _info(y: float, vy: float, pipes: list[tuple[float, float]]) -> dict:
    return {"bird_y": y, "bird_vy": vy,
            "pipes": np.array([[x, g, g + 100] for x, g in pipes], np.float32).reshape(-1, 3)}


def test_rule_before_any_pipe_holds_a_fixed_height():
    ex = FlapperExpert(lookahead_steps=0)
    far = [(488, 100), (632, 200)]  # not yet in view: the gaps must not matter
    assert ex.target_y(_info(200, 0, far)) == ex.idle_target_px
    # the rule compares next step's height without a flap, y + (vy + 1), with the target
    assert ex.act(None, _info(228, 1, far)) == 0  # next step 230: not below the target
    assert ex.act(None, _info(228, 2, far)) == 1  # next step 231: below
    assert ex.act(None, _info(260, -9, far)) == 1  # rising, but next step (252) is still below: flap again


def test_rule_follows_the_visible_gap():
    ex = FlapperExpert(lookahead_steps=0)
    pipes = [(200, 150)]  # in view, gap rows 150..249
    floor = ex.target_y(_info(0, 0, pipes))
    assert floor == 250 - 13 - ex.gap_margin_px
    assert ex.act(None, _info(floor - 5, 4, pipes)) == 0
    assert ex.act(None, _info(floor - 5, 5, pipes)) == 1


def test_exit_timing_inside_a_pipe():
    ex = FlapperExpert(lookahead_steps=0)
    # inside a pipe at x=40 (9 steps to clear it), gap 120..219: floor 197, ceiling 120 + 12 + 6 = 138
    lower, higher = [(40, 120), (184, 200)], [(40, 120), (184, 50)]
    # next gap lower: the floor alone would wait (next step 189 <= 197), but a flap is needed before the
    # exit anyway and one now keeps the bird inside until it clears the pipe, so it comes back down falling
    assert ex.rule(_info(190, 3, [(200, 120)])) == 0  # (outside any pipe: the floor rule)
    assert ex.rule(_info(185, 3, lower)) == 1
    # ... and where not flapping stays clear until the exit, it leaves the pipe falling
    assert ex.rule(_info(150, -2, lower)) == 0
    # next gap higher: flap whenever the arc stays under this gap's top until the exit (leave high, rising)
    assert ex.rule(_info(185, 0, higher)) == 1  # (the floor alone would wait: next step 186 <= 197)
    assert ex.rule(_info(170, 0, higher)) == 0  # the arc would touch the ceiling: the floor decides


def test_expert_is_stateless_and_deterministic():
    ex = FlapperExpert()
    info = _info(230, 3, [(150, 120), (294, 200)])
    first = [ex.act(None, info) for _ in range(3)]
    ex.reset()
    assert [ex.act(None, info) for _ in range(3)] == first


def test_lookahead_only_overrides_a_doomed_rule():
    rule = FlapperExpert(lookahead_steps=0)
    ex = FlapperExpert()
    # falling fast toward a pipe whose gap is far above: no action can save it, so the rule stands
    doomed = _info(300, 10, [(95, 90)])
    assert ex.act(None, doomed) == rule.act(None, doomed)
    # free flight, rule safe: identical
    easy = _info(200, 0, [(250, 150)])
    assert ex.act(None, easy) == rule.act(None, easy)


def test_reacher_expert_reaches_gently_and_beats_its_old_gains(monkeypatch):
    """The analytic Reacher-v5 expert keeps |torque| <= MAX_TORQUE, ends with the fingertip on the target, and its
    tuned gains earn more of the env's reward (distance + torque^2) than the first hand-set ones (KP 0.5, KD 0.1,
    bound 1) on episodes the tuning never saw (seeds 40000+)."""
    pytest.importorskip("mujoco")
    from vidimit import continuous as C  # noqa: N812
    from vidimit.envs import reacher_expert as R  # noqa: N812

    env = C.make_env("Reacher-v5", {})
    for seed in range(40000, 40003):
        obs, _ = env.reset(seed=seed)
        for _ in range(50):
            a = R.heuristic(env, obs)
            assert np.all(np.abs(a) <= R.MAX_TORQUE + 1e-6)
            obs, _, _, _, info = env.step(a)
        assert -info["reward_dist"] < 0.005  # within 5 mm of the target after one episode
    env.close()
    tuned = C.rollout_returns(R.heuristic, "Reacher-v5", {}, 10, seed=40000)["mean_return"]
    monkeypatch.setattr(R, "KP", 0.5)
    monkeypatch.setattr(R, "KD", 0.1)
    monkeypatch.setattr(R, "MAX_TORQUE", 1.0)
    old = C.rollout_returns(R.heuristic, "Reacher-v5", {}, 10, seed=40000)["mean_return"]
    assert tuned > old + 0.5, (tuned, old)
