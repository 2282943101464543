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

from vidimit.envs import CATCHER_ID, FLAPPER_ID, resolve_env_id
from vidimit.envs import catcher as C  # noqa: N812
from vidimit.envs import flapper as F  # noqa: N812  (F.CONSTANT reads like the spec)
from vidimit.errors import InputError


class Expert(Protocol):
    """What `vidimit record` drives: `reset()` at each episode start, then `act(obs, info)` each step."""

    name: str

    def reset(self) -> None: ...

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int: ...


@dataclass
class FlapperExpert:
    """Flap when the bird would otherwise sink below the gap ahead; time the last flaps in a pipe for the next gap.

    The rule, from what the frames show (bird height y and speed vy, the pipes on screen):

    - **Floor.** Flap iff `y + vy_next > floor`, i.e. the bird centre would be below the floor next
      step without a flap. The floor is `gap_bottom - 13 - gap_margin_px` of the first pipe the bird
      has not yet cleared, once that pipe's left edge is within `view_x_px` (plainly visible at 80x80);
      before any such pipe, a fixed `idle_target_px`.
    - **Exit timing.** Inside a pipe, with the next pipe in view (left edge within `view_next_px`),
      the bird plays out the k steps left until it clears this pipe both ways (flap now, or not): a
      way is *clear* if it stays between this gap's ceiling (`top_margin_px` below the gap top) and
      floor for those k steps without another flap. If the next
      gap is lower, it does not flap when not flapping is clear (it leaves the pipe falling), else it
      flaps now when that is clear (the earliest flap, so it comes back down before the exit); if the
      next gap is higher, the other way round (it leaves high and rising). Otherwise the floor decides.
      This matters because only ~14 steps separate two pipes, and gaps differ by up to 141 px.

    The override (`lookahead_steps` > 0): if the rule's action leaves no way to survive the next
    `lookahead_steps` steps (a depth-first search over the env's physics and the pipes on screen)
    and the other action does, take the other one. Over seeds 0-99 the rule alone survives 74 of 100
    episodes and the override changes 117 of 100,000 actions (BENCHMARKS.md): what a cloner sees is the rule.
    `top_margin_px` trades the two: at 2 px the rule alone survives 92 / 100, but a cloned policy that flaps
    one step early inside a pipe hits its top; 6 px cloned measurably better (BENCHMARKS.md).
    """

    gap_margin_px: float = 10.0
    top_margin_px: float = 6.0
    idle_target_px: float = 230.0
    view_x_px: float = 230.0
    view_next_px: float = 260.0
    lookahead_steps: int = 45
    name: str = "FlapperExpert"

    def reset(self) -> None:
        """Stateless: the decision uses only the current state."""

    def _ahead(self, info: dict[str, Any], view_px: float | None = None) -> list[np.ndarray]:
        """The pipes not yet cleared whose left edge is within view_px (default view_x_px), nearest first."""
        pipes = np.asarray(info["pipes"], np.float32).reshape(-1, 3)
        view = self.view_x_px if view_px is None else view_px
        return [p for p in pipes if p[0] + F.PIPE_W > F.BIRD_LEFT and p[0] < view]

    def _floor(self, gap_bottom: float) -> float:
        return gap_bottom - F.BIRD_H // 2 - 1 - self.gap_margin_px

    def target_y(self, info: dict[str, Any]) -> float:
        """The floor: the lowest the bird centre may be next step (frame row) before the rule flaps."""
        ahead = self._ahead(info)
        return self._floor(float(ahead[0][2])) if ahead else self.idle_target_px

    def rule(self, info: dict[str, Any]) -> int:
        """The visible rule alone (no search)."""
        y, vy = float(info["bird_y"]), float(info["bird_vy"])
        floor = self.target_y(info)
        by_floor = int(y + min(vy + F.GRAVITY, F.MAX_VY) > floor)
        ahead = self._ahead(info, self.view_next_px)
        if len(ahead) < 2 or ahead[0][0] > F.BIRD_LEFT + F.BIRD_W - 1:
            return by_floor  # not inside a pipe, or the next one not yet in view
        x1, gap_top, _ = (float(v) for v in ahead[0])
        k = int(np.ceil((x1 + F.PIPE_W - F.BIRD_LEFT) / -F.PIPE_VX))  # steps until the bird clears this pipe
        ceiling = gap_top + F.BIRD_H // 2 + self.top_margin_px
        clear = [_stays_between(y, vy, flap, k, ceiling, floor) for flap in (0, 1)]
        prefer = 0 if self._floor(float(ahead[1][2])) >= floor else 1  # next gap lower: leave falling
        if clear[prefer]:
            return prefer
        if clear[1 - prefer]:
            return 1 - prefer
        return by_floor

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        flap = self.rule(info)
        if self.lookahead_steps > 0:
            y, vy = int(info["bird_y"]), int(info["bird_vy"])
            plan = _Lookahead(info, self.lookahead_steps, self)
            if not plan.survives(0, y - F.BIRD_H // 2, vy, flap):
                other = 1 - flap
                if plan.survives(0, y - F.BIRD_H // 2, vy, other):
                    flap = other
        return flap


def _stays_between(y: float, vy: float, flap: int, k: int, ceiling: float, floor: float) -> bool:
    """Does the bird centre stay in [ceiling, floor] for k steps after this action and no further flap?"""
    for j in range(k):
        vy = F.FLAP_VY if (flap and j == 0) else min(vy + F.GRAVITY, F.MAX_VY)
        y += vy
        if y < ceiling or y > floor:
            return False
    return True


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
        moved = {"bird_y": top + F.BIRD_H // 2, "bird_vy": vy,
                 "pipes": np.array([(x + F.PIPE_VX * k, gt, gb) for x, gt, gb in self.pipes], np.float32)}
        return self.expert.rule(moved)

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


_REACH_PX = (C.PADDLE_W + C.OBJ_W) / 2 - 1  # 8: the paddle catches an object whose centre is this close to its own


def _settled_centre(info: dict[str, Any]) -> float:
    """Where the paddle centre will be once the last press has finished (the walls stop it too)."""
    x = min(max(float(info["paddle_x"]) + float(info["pending_dx"]), 0.0), float(C.PADDLE_X_MAX))
    return x + (C.PADDLE_W - 1) / 2


@dataclass
class CatcherExpert:
    """Put the paddle under the object that lands first, leaning towards the one after it.

    The rule, from what the frames show (the paddle, its motion, the falling objects):

    - **Which object.** The objects still above the paddle's bottom row, lowest (= landing soonest)
      first; one that the paddle can no longer reach at full speed before it lands is given up.
    - **Where.** The paddle centre's target is the first object's centre, moved towards the second
      object's centre by up to `lean_px` (the first stays caught: the paddle overlaps an object whose
      centre is within 8 px of its own), so the paddle is already on its way to the next one.
    - **How.** The controls lag (a press moves 3 px now and 3 px on the next step), so the rule
      compares the target with where the paddle will be once the last press has finished
      (`paddle_x + pending_dx`): RIGHT if the target is more than `dead_px` (half a press) to the
      right, LEFT if more than `dead_px` to the left, else NOOP (unless the first object would not be caught from
      there, which happens when it falls at a wall). No object: NOOP. The target is clipped to where
      the paddle can be, so a press almost never pushes into a wall (where it would do nothing).

    Why half a press: a smaller dead zone overshoots and then dithers (RIGHT, LEFT, RIGHT, ...), and with
    the lag a reversal cancels the previous press's second half, so dithering looks like standing still:
    with 2 px, 12% of the recorded steps were reversals. Deterministic and stateless: the decision uses only the
    current state.
    """

    lean_px: float = 4.0
    dead_px: float = C.PADDLE_SPEED / 2
    name: str = "CatcherExpert"

    def reset(self) -> None:
        """Stateless: the decision uses only the current state."""

    def targets(self, info: dict[str, Any]) -> list[tuple[float, float]]:
        """(object centre x, steps until it reaches the paddle's rows) of the objects still catchable, soonest first."""
        objs = np.asarray(info["objects"], np.float32).reshape(-1, 2)
        out = []
        for x, y in objs:
            if y >= C.PADDLE_Y + C.PADDLE_H:
                continue  # below the paddle's bottom: it can only be missed now
            k = max(0.0, float(np.ceil((C.PADDLE_Y - C.OBJ_H + 1 - y) / C.OBJ_VY)))
            out.append((float(x) + (C.OBJ_W - 1) / 2, k))
        out.sort(key=lambda o: o[1])
        return out

    def _plan(self, info: dict[str, Any]) -> tuple[float, float] | None:
        """(target paddle centre, the first object's centre), or None without an object to catch."""
        centre = _settled_centre(info)
        objs = [(c, k) for c, k in self.targets(info) if abs(c - centre) - _REACH_PX <= C.PADDLE_SPEED * k]
        if not objs:
            return None
        first = objs[0][0]
        target = first
        if len(objs) > 1:
            target = float(np.clip(objs[1][0], first - self.lean_px, first + self.lean_px))
        lo, hi = (C.PADDLE_W - 1) / 2, C.PADDLE_X_MAX + (C.PADDLE_W - 1) / 2
        return float(np.clip(target, lo, hi)), first

    def target_x(self, info: dict[str, Any]) -> float | None:
        """Where the paddle centre should go (frame column), or None without an object to catch."""
        plan = self._plan(info)
        return None if plan is None else plan[0]

    def rule(self, info: dict[str, Any]) -> int:
        plan = self._plan(info)
        if plan is None:
            return C.NOOP
        target, first = plan
        centre = _settled_centre(info)
        d = target - centre
        # close enough: NOOP, unless the first object would not be caught from here (its centre at a wall)
        if abs(d) <= self.dead_px and abs(first - centre) < _REACH_PX:
            return C.NOOP
        if d > 0:
            return C.RIGHT
        if d < 0:
            return C.LEFT
        return C.NOOP

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        return self.rule(info)


EXPERTS: dict[str, Callable[[], Expert]] = {FLAPPER_ID: FlapperExpert, CATCHER_ID: CatcherExpert}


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


@dataclass(frozen=True)
class StateExpert:
    """A scripted expert for STATE demonstrations (`vidimit record --demos`): `act(env, obs) -> action` on the
    env's observation vector, and the phi the env declares (the slice of the state the action moves)."""

    act: Callable[[Any, np.ndarray], np.ndarray]
    phi_slice: tuple[int, ...]
    phi_names: tuple[str, ...]
    max_steps: int | None = None  # the demos' episode length when the env's own limit is not the experiment's


def _obstacles_expert() -> StateExpert:
    from vidimit.envs.obstacles import PHI_NAMES, PHI_SLICE, heuristic

    return StateExpert(heuristic, PHI_SLICE, PHI_NAMES)


def _reacher_expert() -> StateExpert:
    from vidimit.envs import reacher_expert as R  # noqa: N812

    return StateExpert(R.heuristic, R.PHI_SLICE, R.PHI_NAMES, max_steps=R.DEMO_STEPS)


STATE_EXPERTS: dict[str, Callable[[], StateExpert]] = {"vidimit/Obstacles-v0": _obstacles_expert,
                                                       "Reacher-v5": _reacher_expert}


def get_state_expert(env_id: str) -> StateExpert:
    """The state-demo expert for `env_id`; InputError if there is none."""
    env_id = resolve_env_id(env_id)
    if env_id not in STATE_EXPERTS:
        raise InputError(f"no state-demo expert for env {env_id!r}; there are: {', '.join(sorted(STATE_EXPERTS))} "
                         "(videos of an env with a frame expert: leave out --demos)")
    return STATE_EXPERTS[env_id]()
