"""Catcher: move a paddle left and right to catch small falling objects; the controls lag by one step.

A second built-in game that is deliberately unlike Flapper in everything vidimit's stages might have
come to rely on: horizontal control with three actions, a press that takes effect over two steps
(input lag: phi_{t+1} - phi_t does not pin a_t on its own), a flat one-colour agent whose colour also
fills a large static band of the scene (the floor), an agent that touches both frame edges, native
frames of 160 x 210 (Atari's size, much smaller than Flapper's 288 x 512), and things the policy must
see that are 2 x 4 pixels big.

Coordinates: frame pixels, x = column, y = row, as array indices (row 0 at the top). An object that
covers columns a..b has its centre at (a + b) / 2, so the 16-px paddle's centre is a half pixel.
Frames are composed in numpy from a background drawn once with pygame, as in Flapper.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vidimit.envs._window import FrameWindow

# --- the game's constants --------------------------------------------------------------------------
SCREEN_W = 160
SCREEN_H = 210
FPS = 30

PADDLE_W = 16
PADDLE_H = 4
PADDLE_Y = 184  # the paddle's top row; it covers rows 184..187
PADDLE_X_MAX = SCREEN_W - PADDLE_W  # left edge in 0..144: the paddle touches both walls
PADDLE_SPEED = 6  # px a press moves the paddle in all: half on its own step, half on the next (the lag)

FLOOR_Y = 194  # the floor band (rows 194..209) is drawn in the paddle's colour
HUD_H = 14  # rows 0..13: the lives
SPAWN_Y = 22  # an object's top row when it appears

OBJ_W = 2
OBJ_H = 4
OBJ_VY = 3  # px/step, every object
SPAWN_FIRST = 8  # steps from reset to the first object
SPAWN_MIN = 24  # then one every SPAWN_MIN..SPAWN_MAX steps (uniform): far enough apart that the paddle can cross
SPAWN_MAX = 36

LIVES = 3
REWARD_CATCH = 1.0

NOOP, RIGHT, LEFT = 0, 1, 2
ACTION_DX = (0, PADDLE_SPEED, -PADDLE_SPEED)  # the full move of a press, by action
ACTION_NAMES = ("NOOP", "RIGHT", "LEFT")

Color = tuple[int, int, int]
PADDLE_COLOR: Color = (214, 92, 64)  # the floor's colour too (grey 125)
OBJECT_COLOR: Color = (250, 236, 120)  # grey 231
LIFE_COLOR: Color = (120, 210, 140)
SKY_TOP: Color = (12, 16, 44)
SKY_BOTTOM: Color = (34, 40, 92)
STAR_COLOR: Color = (70, 78, 130)
HUD_COLOR: Color = (6, 8, 24)


# --- art ---------------------------------------------------------------------------------------------


def _surface_to_array(surf: Any) -> np.ndarray:
    import pygame

    w, h = surf.get_size()
    return np.frombuffer(pygame.image.tobytes(surf, "RGB"), np.uint8).reshape(h, w, 3).copy()


@functools.lru_cache(maxsize=1)
def _background() -> np.ndarray:
    """[SCREEN_H, SCREEN_W, 3] uint8: the HUD strip, a night sky (vertical gradient, faint stars), the floor band."""
    import pygame

    import vidimit  # noqa: F401  (sets the headless SDL variables; imported before pygame draws anything)

    s = pygame.Surface((SCREEN_W, SCREEN_H))
    for y in range(SCREEN_H):
        f = y / (FLOOR_Y - 1)
        c = tuple(round(a + (b - a) * min(f, 1.0)) for a, b in zip(SKY_TOP, SKY_BOTTOM, strict=True))
        pygame.draw.line(s, c, (0, y), (SCREEN_W - 1, y))
    pygame.draw.rect(s, HUD_COLOR, (0, 0, SCREEN_W, HUD_H))
    rng = np.random.default_rng(1234)  # the art's own fixed stars, not the episode's randomness
    for _ in range(18):
        x, y = int(rng.integers(2, SCREEN_W - 2)), int(rng.integers(HUD_H + 4, PADDLE_Y - 30))
        pygame.draw.line(s, STAR_COLOR, (x - 1, y), (x + 1, y))
        pygame.draw.line(s, STAR_COLOR, (x, y - 1), (x, y + 1))
    pygame.draw.rect(s, PADDLE_COLOR, (0, FLOOR_Y, SCREEN_W, SCREEN_H - FLOOR_Y))
    bg = _surface_to_array(s)
    bg.setflags(write=False)
    return bg


def paddle_sprite() -> np.ndarray:
    """The paddle as RGBA uint8 [PADDLE_H, PADDLE_W, 4] (flat colour, fully opaque): what a detector looks for."""
    sp = np.empty((PADDLE_H, PADDLE_W, 4), np.uint8)
    sp[..., :3] = PADDLE_COLOR
    sp[..., 3] = 255
    return sp


# --- the env -----------------------------------------------------------------------------------------


class CatcherEnv(FrameWindow, gym.Env):
    """Catch the small objects that fall from the sky with a paddle that slides along the bottom.

    ## Action space
    `Discrete(3)`: 0 = NOOP, 1 = RIGHT, 2 = LEFT.

    ## Observation space
    The rendered RGB frame, `Box(0, 255, (210, 160, 3), uint8)` (height, width, channel), whatever
    `render_mode` is; `render()` in "rgb_array" mode returns the same frame. The true state goes to
    `info`, for experts, tests and truth files only (a learner must not read it): `pos_px` (the
    paddle's centre x, y in frame pixels), `paddle_x` (its left column, 0..144), `pending_dx` (the
    part of the last press still to come, px), `objects` (float32 [n, 2]: x_left, y_top of every
    falling object), `lives`, `score`, `step`.

    ## Dynamics (per step)
    **Input lag.** A press (RIGHT or LEFT) moves the paddle 6 px in all: 3 px on its own step and
    the other 3 px on the next step, so the move of step t is `dx(a_t) / 2 + dx(a_{t-1}) / 2` (0, 3
    or 6 px either way; holding a direction moves 6 px/step). The paddle's left edge is then clipped
    to 0..144: it touches both walls, and a press into a wall does nothing there. Every object
    falls 3 px. An object is *caught* when its 2 x 4 rectangle overlaps the paddle's 16 x 4
    rectangle (after both moved); it is *missed* when its top reaches the floor (row 194) uncaught.
    A new object appears with its top at row 22 and its left column uniform in 0..158, the first 8
    steps after reset, then every 24..36 steps (far enough apart for the paddle to cross the frame
    in time, so a good player misses nothing).

    ## Rewards
    +1 for every object caught, 0 otherwise.

    ## Starting state
    The paddle's left edge uniform in 0..144, nothing pending, no object, 3 lives.

    ## Episode end
    Terminated when the third object is missed (lives reach 0). Truncation at 1000 steps comes from
    the registered TimeLimit (`gymnasium.make("vidimit/Catcher-v0")`).

    ## Arguments
    `render_mode`: None, "rgb_array" or "human" (a window opens on the first `render()`).

    `reset(options=...)` accepts `paddle_x` (left column) and `objects` (a list of (x_left, y_top))
    to start from a chosen state, for tests.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": FPS}
    window_caption: ClassVar[str] = "vidimit Catcher"

    def __init__(self, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self.action_space = spaces.Discrete(3)
        self.observation_space = spaces.Box(0, 255, (SCREEN_H, SCREEN_W, 3), np.uint8)
        self._bg = _background()
        self._window: Any = None
        self._clock: Any = None
        self._init_state(np.random.default_rng(0))

    @staticmethod
    def agent_sprites(variant: str = "") -> list[np.ndarray]:
        """The agent's look for the env's own detector (vidimit.detectors): the paddle, one sprite."""
        if variant:
            raise ValueError(f"Catcher has no sprite variants (got {variant!r})")
        return [paddle_sprite()]

    # -- state ---------------------------------------------------------------------------------------
    def _init_state(self, rng: np.random.Generator, options: dict[str, Any] | None = None) -> None:
        options = options or {}
        self._x = int(options.get("paddle_x", rng.integers(0, PADDLE_X_MAX + 1)))
        if not 0 <= self._x <= PADDLE_X_MAX:
            raise ValueError(f"paddle_x must be in 0..{PADDLE_X_MAX}, got {self._x}")
        self._pending = 0  # px of the previous press still to come
        self._objects = [[int(x), int(y)] for x, y in options.get("objects", [])]
        self._spawn_in = SPAWN_FIRST
        self._lives = LIVES
        self._score = 0
        self._steps = 0
        self._frame = self._compose()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._init_state(self.np_random, options)
        if self.render_mode == "human":
            self.render()
        return self._frame, self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0 (NOOP), 1 (RIGHT) or 2 (LEFT), got {action!r}")
        if self._lives <= 0:  # stepping past the end: nothing moves any more
            return self._frame, 0.0, True, False, self._info()
        half = ACTION_DX[int(action)] // 2
        self._x = min(max(self._x + half + self._pending, 0), PADDLE_X_MAX)
        self._pending = half  # the press's second half comes on the next step (the lag)
        caught = 0
        kept = []
        for obj in self._objects:
            obj[1] += OBJ_VY
            x, y = obj
            overlaps_x = x < self._x + PADDLE_W and x + OBJ_W > self._x
            if overlaps_x and y < PADDLE_Y + PADDLE_H and y + OBJ_H > PADDLE_Y:
                caught += 1
            elif y >= FLOOR_Y:
                self._lives -= 1
            else:
                kept.append(obj)
        self._objects = kept
        self._spawn_in -= 1
        if self._spawn_in <= 0:
            self._objects.append([int(self.np_random.integers(0, SCREEN_W - OBJ_W + 1)), SPAWN_Y])
            self._spawn_in = int(self.np_random.integers(SPAWN_MIN, SPAWN_MAX + 1))
        self._score += caught
        self._steps += 1
        self._frame = self._compose()
        if self.render_mode == "human":
            self.render()
        return self._frame, REWARD_CATCH * caught, self._lives <= 0, False, self._info()

    def _info(self) -> dict[str, Any]:
        return {
            "pos_px": np.array([self._x + (PADDLE_W - 1) / 2, PADDLE_Y + (PADDLE_H - 1) / 2], np.float32),
            "paddle_x": int(self._x),
            "pending_dx": int(self._pending),
            "objects": np.array(self._objects, np.float32).reshape(-1, 2),
            "lives": int(self._lives),
            "score": int(self._score),
            "step": int(self._steps),
        }

    # -- rendering -----------------------------------------------------------------------------------
    def _compose(self) -> np.ndarray:
        frame = self._bg.copy()
        for i in range(self._lives):  # the lives, as pips in the HUD
            frame[5:9, 4 + 7 * i:8 + 7 * i] = LIFE_COLOR
        for x, y in self._objects:
            frame[y:y + OBJ_H, x:x + OBJ_W] = OBJECT_COLOR
        frame[PADDLE_Y:PADDLE_Y + PADDLE_H, self._x:self._x + PADDLE_W] = PADDLE_COLOR
        return frame

