"""Scripted experts: they play from the env's true state (`info`), to make the expert videos.

An expert here has a second job beyond playing well: a CNN must later be able to clone it from four
stacked 80x80 frames, without the actions. So the Flapper expert decides only from what those frames
show (the bird's height, its velocity as the displacement between frames, the gaps of the pipes
on screen), with one simple, consistent rule and no hidden clock or memory; a short search over the
env's physics overrides the rule only where the rule would lead into a crash.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from vidimit.envs import FLAPPER_ID, resolve_env_id
from vidimit.envs import flapper as F  # noqa: N812  (F.CONSTANT reads like the spec)
from vidimit.errors import InputError


class Expert(Protocol):
    """What `vidimit record` drives: `reset()` at each episode start, then `act(obs, info)` each step."""

    name: str

    def reset(self) -> None: ...

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int: ...


@dataclass
class FlapperExpert:
    """Flap when the bird would otherwise sink below a floor set by the gap ahead.

    The rule: flap iff `y + vy_next > floor`, where `y + vy_next` is where the bird centre will be
    next step without a flap. The floor is `gap_bottom - 13 - gap_margin_px` of the first pipe the
    bird has not yet cleared, once that pipe's left edge is within `view_x_px` (plainly visible at
    80x80); before any such pipe, a fixed `idle_target_px`. While the bird is inside a pipe, the floor
    moves toward the next pipe's floor as far as this gap allows (`band_top_px` below its top),
    because the free stretch between two pipes is only ~14 steps.

    The override (`lookahead_steps` > 0): if the rule's action leaves no way to survive the next
    `lookahead_steps` steps (a depth-first search over the env's physics and the pipes on screen)
    and the other action does, take the other one.
    """

    gap_margin_px: float = 10.0
    idle_target_px: float = 230.0
    view_x_px: float = 230.0
    band_top_px: float = 70.0
    lookahead_steps: int = 45
    name: str = "FlapperExpert"

    def reset(self) -> None:
        """Stateless: the decision uses only the current state."""

    def target_y(self, info: dict[str, Any]) -> float:
        """The lowest the bird centre may be next step (frame row); the bird flaps rather than sink below it."""
        pipes = np.asarray(info["pipes"], np.float32).reshape(-1, 3)
        ahead = [p for p in pipes if p[0] + F.PIPE_W > F.BIRD_LEFT and p[0] < self.view_x_px]
        if not ahead:
            return self.idle_target_px
        floor = float(ahead[0][2]) - F.BIRD_H // 2 - 1 - self.gap_margin_px
        if len(ahead) > 1 and ahead[0][0] <= F.BIRD_LEFT + F.BIRD_W:
            nxt = float(ahead[1][2]) - F.BIRD_H // 2 - 1 - self.gap_margin_px
            floor = min(max(nxt, float(ahead[0][1]) + self.band_top_px), floor)
        return floor

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        y, vy = float(info["bird_y"]), float(info["bird_vy"])
        y_next = y + min(vy + F.GRAVITY, F.MAX_VY)
        flap = int(y_next > self.target_y(info))
        if self.lookahead_steps > 0:
            plan = _Lookahead(info, self.lookahead_steps, self)
            if not plan.survives(0, int(y) - F.BIRD_H // 2, int(vy), flap):
                other = 1 - flap
                if plan.survives(0, int(y) - F.BIRD_H // 2, int(vy), other):
                    flap = other
        return flap


class _Lookahead:
    """Is there a way to survive the next `horizon` steps? Depth-first search over flap / no flap.

    Uses only the pipes on screen and the env's own physics and pixel hitmasks (every wing frame at
    once, so it is a little cautious). Tries the expert's own rule first, so in the common case the
    search is a single rollout.
    """

    def __init__(self, info: dict[str, Any], horizon: int, expert: FlapperExpert):
        pipes = np.asarray(info["pipes"], np.float32).reshape(-1, 3)
        self.pipes = [(int(x), int(gt), int(gb)) for x, gt, gb in pipes if x < F.SCREEN_W]
        self.horizon = horizon
        self.expert = expert
        self.info = info
        self.seen: set[tuple[int, int, int]] = set()
        self.col_top, self.col_bottom = _bird_extent()

    def crashed(self, k: int, top: int, vy: int) -> bool:
        if top + F.BIRD_H >= F.BASE_Y - 1:
            return True
        for x0, gt, gb in self.pipes:
            x = x0 + F.PIPE_VX * k
            c0, c1 = max(F.BIRD_LEFT, x), min(F.BIRD_LEFT + F.BIRD_W, x + F.PIPE_W)
            if c0 < c1:
                cs = slice(c0 - F.BIRD_LEFT, c1 - F.BIRD_LEFT)
                if top + self.col_top[cs].min() < gt or top + self.col_bottom[cs].max() >= gb:
                    return True
        return False

    def rule(self, k: int, top: int, vy: int) -> int:
        moved = dict(self.info)
        moved["bird_y"] = top + F.BIRD_H // 2
        moved["pipes"] = np.array([(x + F.PIPE_VX * k, gt, gb) for x, gt, gb in self.pipes], np.float32)
        y_next = top + F.BIRD_H // 2 + min(vy + F.GRAVITY, F.MAX_VY)
        return int(y_next > self.expert.target_y(moved))

    def survives(self, k: int, top: int, vy: int, action: int) -> bool:
        """Does taking `action` at lookahead step k from (top, vy) leave a way to live to the horizon?"""
        if action:
            vy = F.FLAP_VY
        elif vy < F.MAX_VY:
            vy += F.GRAVITY
        top += min(vy, F.BASE_Y - top - F.BIRD_H)
        if top < 0:
            top, vy = 0, 0
        k += 1
        if self.crashed(k, top, vy):
            return False
        if k >= self.horizon:
            return True
        key = (k, top, vy)
        if key in self.seen:
            return False  # already explored from here and found no way out
        self.seen.add(key)
        first = self.rule(k, top, vy)
        return self.survives(k, top, vy, first) or self.survives(k, top, vy, 1 - first)


@functools.lru_cache(maxsize=1)
def _bird_extent() -> tuple[np.ndarray, np.ndarray]:
    """Per sprite column, the topmost and bottommost hitmask row over all wing frames (union)."""
    mask = np.zeros((F.BIRD_H, F.BIRD_W), bool)
    for sp in F.bird_sprites():
        mask |= sp[..., 3] > 0
    rows = np.arange(F.BIRD_H)[:, None]
    top = np.where(mask, rows, F.BIRD_H).min(axis=0)
    bottom = np.where(mask, rows, -1).max(axis=0)
    top[~mask.any(axis=0)] = F.BIRD_H  # an empty column can never touch
    bottom[~mask.any(axis=0)] = -1
    return top, bottom


EXPERTS: dict[str, Callable[[], Expert]] = {FLAPPER_ID: FlapperExpert}


def register_expert(env_id: str, factory: Callable[[], Expert]) -> None:
    """Make `get_expert(env_id)` (and so `vidimit record --env env_id`) use `factory()`; for envs defined elsewhere."""
    EXPERTS[resolve_env_id(env_id)] = factory


def get_expert(env_id: str, env: Any = None) -> Expert:
    """The scripted expert for `env_id`; InputError if there is none.

    Falls back to an env that offers one itself: `env.unwrapped.expert()` (for envs defined elsewhere).
    """
    env_id = resolve_env_id(env_id)
    if env_id in EXPERTS:
        return EXPERTS[env_id]()
    unwrapped = getattr(env, "unwrapped", None)
    if unwrapped is not None and callable(getattr(unwrapped, "expert", None)):
        return unwrapped.expert()
    raise InputError(f"no scripted expert for env {env_id!r}; experts exist for: {', '.join(sorted(EXPERTS))}")
