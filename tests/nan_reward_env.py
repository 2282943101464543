"""`NaNRewardFlapper-v0`: vidimit/Flapper-v0 with its reward replaced by NaN and its info emptied, for the test that
learn (explorer and refine) never reads either: `--env nan_reward_env:NaNRewardFlapper-v0` with tests/ on the path."""

from __future__ import annotations

import gymnasium as gym


class NaNReward(gym.Wrapper):
    def step(self, action):
        obs, _, terminated, truncated, _ = self.env.step(action)
        return obs, float("nan"), terminated, truncated, {}

    def reset(self, **kwargs):
        obs, _ = self.env.reset(**kwargs)
        return obs, {}


def _make(**kwargs):
    from vidimit.envs.flapper import FlapperEnv

    return NaNReward(FlapperEnv(**kwargs))


if "NaNRewardFlapper-v0" not in gym.registry:
    gym.register(id="NaNRewardFlapper-v0", entry_point=_make, max_episode_steps=1000)
