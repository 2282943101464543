"""Two games as a third party might ship them: their `Discrete` actions do not start at 0.

gymnasium allows `Discrete(n, start=s)`; vidimit's actions are the indices 0..n-1, and `vidimit.envs.make_env`
puts such an env behind `ActionIndex`. Registered here (import this module, or use `--env shifted_actions:ID`
with tests/ on PYTHONPATH); nothing in vidimit imports it.

- `Flapper-v0`: Flapper's actions as 1 = glide, 2 = flap (`Discrete(2, start=1)`); it OBSERVES the bird's (x, y),
  not the frame, so a video of it is what `render()` shows.
- `Catcher-v0`: Catcher's actions as -1 = left, 0 = stay, 1 = right (`Discrete(3, start=-1)`), the frame observed.

Each offers its game's scripted expert in its own action numbers (`expert()`, which `vidimit record` finds).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

FLAPPER_ID, CATCHER_ID = "shifted_actions:Flapper-v0", "shifted_actions:Catcher-v0"


class _Native:
    """A built-in expert that answers in the shifted game's own action numbers."""

    def __init__(self, expert: Any, to_native: dict[int, int]):
        self.expert, self.to_native = expert, to_native

    def reset(self) -> None:
        self.expert.reset()

    def act(self, obs: Any, info: dict[str, Any]) -> int:
        return self.to_native[int(self.expert.act(obs, info))]


class Shifted(gym.Env):
    """A built-in game whose own actions are `to_inner`'s keys (`Discrete(n, start=min)`)."""

    def __init__(self, inner: gym.Env, expert: Any, to_inner: dict[int, int], state_obs: bool):
        self.inner, self._expert, self.to_inner = inner, expert, to_inner
        self.render_mode, self.metadata = inner.render_mode, inner.metadata
        self.action_space = gym.spaces.Discrete(len(to_inner), start=min(to_inner))
        self.state_obs = state_obs
        self.observation_space = (gym.spaces.Box(-1e4, 1e4, (2,), np.float32) if state_obs
                                  else inner.observation_space)

    def _obs(self, frame: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return np.array([info["bird_x"], info["bird_y"]], np.float32) if self.state_obs else frame

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        frame, info = self.inner.reset(seed=seed, options=options)
        return self._obs(frame, info), info

    def step(self, action):
        if int(action) not in self.to_inner:  # an unshifted 0..n-1 would be wrong here without failing
            raise ValueError(f"action must be one of {sorted(self.to_inner)}, got {action!r}")
        frame, reward, term, trunc, info = self.inner.step(self.to_inner[int(action)])
        return self._obs(frame, info), reward, term, trunc, info

    def render(self):
        return self.inner.render()

    def close(self) -> None:
        self.inner.close()

    def expert(self) -> _Native:
        return _Native(self._expert(), {v: k for k, v in self.to_inner.items()})


def flapper(render_mode: str | None = None) -> Shifted:
    from vidimit.envs.experts import FlapperExpert
    from vidimit.envs.flapper import FlapperEnv

    return Shifted(FlapperEnv(render_mode=render_mode), FlapperExpert, {1: 0, 2: 1}, state_obs=True)


def catcher(render_mode: str | None = None) -> Shifted:
    from vidimit.envs.catcher import CatcherEnv
    from vidimit.envs.experts import CatcherExpert

    return Shifted(CatcherEnv(render_mode=render_mode), CatcherExpert, {-1: 2, 0: 0, 1: 1}, state_obs=False)


for _id, _entry in (("Flapper-v0", flapper), ("Catcher-v0", catcher)):
    if _id not in gym.registry:
        gym.register(_id, entry_point=_entry, max_episode_steps=1000)
