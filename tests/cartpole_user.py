"""gymnasium's own CartPole as a user would hand it to vidimit: a third-party game with a one-step input delay.

CartPole integrates x with the old velocity before the push changes it, so the push of step t first moves the
cart at step t + 2, and by little: its velocity changes by under half a pixel a step at 125 px/m. This module
adds what `vidimit record` needs (info `pos_px`: the cart's centre in frame pixels; an `expert()`); the physics
and the art are gymnasium's. Used as `cartpole_user:Cart-v0` with tests/ on PYTHONPATH; nothing in vidimit
imports it.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

ENV_ID = "cartpole_user:Cart-v0"


def balance(state: np.ndarray) -> int:
    """Push towards where the pole falls (and back to the middle): balances 500 steps from gymnasium's starts."""
    x, xd, th, thd = (float(v) for v in state)
    return int(th * 10 + thd * 2 + x * 0.2 + xd * 0.5 > 0)


class _Expert:
    def reset(self) -> None:
        pass

    def act(self, obs: Any, info: dict[str, Any]) -> int:
        return balance(info["state"])


class Cart(CartPoleEnv):
    def _info(self) -> dict[str, Any]:
        scale = self.screen_width / (self.x_threshold * 2)
        x = float(self.state[0]) * scale + self.screen_width / 2
        return {"pos_px": np.array([x, self.screen_height - 100], np.float32), "state": np.array(self.state)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, _ = super().reset(seed=seed, options=options)
        return obs, self._info()

    def step(self, action):
        obs, reward, term, trunc, _ = super().step(action)
        return obs, reward, term, trunc, self._info()

    def expert(self) -> _Expert:
        return _Expert()


if "Cart-v0" not in gym.registry:
    gym.register("Cart-v0", entry_point=Cart, max_episode_steps=500)
