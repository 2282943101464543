"""Flapper: a Flappy-Bird-style env with the classic game's physics, our own art, and a fast renderer.

The physics follow the classic FlapPyBird (sourabhv/FlapPyBird, the "python reimplementation" the
paper uses) step for step; the art is drawn with pygame primitives once per theme, and every frame is
then composed in numpy (background copy, pipe columns by slicing, a pre-drawn ground strip, and a
pre-rotated bird alpha-blended into a small region), which is what makes ~10x the speed of a
pygame-blitting clone possible.

Coordinates: frame pixels, x = column, y = row, as array indices (row 0 at the top). An object that
covers columns a..b has its centre at (a + b) / 2. The bird sprite is 35 x 25 px (odd sizes, so its
centre is a whole pixel); its rotated images are drawn centred on the bird centre, so `bird_x, bird_y`
does not move when the bird turns.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vidimit.envs._window import FrameWindow

# --- the classic game's constants ------------------------------------------------------------
SCREEN_W = 288
SCREEN_H = 512
BASE_Y = int(SCREEN_H * 0.79)  # 404: first row of the ground
FPS = 30

PIPE_W = 52
PIPE_GAP = 100
PIPE_VX = -4  # px/step, pipes and ground
PIPE_SPAWN_X = SCREEN_W + 10  # a new pipe appears here when the first one reaches the left edge
FIRST_PIPE_X = SCREEN_W + 200
PIPE_SPACING = SCREEN_W // 2  # between the two pipes at reset
GAP_Y_MIN = int(BASE_Y * 0.2)  # 80: the smallest gap top
GAP_Y_RANGE = int(BASE_Y * 0.6 - PIPE_GAP)  # 142: gap top in [80, 80 + 142)
LIP_H = 24  # the pipe's cap (drawn only; the pipe collides over its full 52 px width)

BIRD_W = 35
BIRD_H = 25
BIRD_LEFT = int(SCREEN_W * 0.2)  # 57
BIRD_X = BIRD_LEFT + BIRD_W // 2  # 74: bird centre column, constant
BIRD_START_TOP = (SCREEN_H - BIRD_H) // 2  # 243
START_JITTER = 8  # the classic starts anywhere on its +-8 px "welcome" bob

GRAVITY = 1  # px/step^2, applied only on steps without a flap
MAX_VY = 10  # terminal fall speed, px/step
FLAP_VY = -9  # a flap sets the vertical speed to this
START_VY = -9  # the classic starts the game as if the bird had just flapped

ROT_FLAP = 45  # a flap sets the rotation (degrees, positive = nose up)
ROT_STEP = 3  # then it drops this much per step
ROT_MIN = -90
ROT_SHOWN_MAX = 20  # displayed angle = min(rotation, 20)
WING_CYCLE = (0, 1, 2, 1)  # sprite index sequence: up, mid, down, mid
WING_PERIOD = 3  # the wing advances every 3 steps

GROUND_PERIOD = 48  # the ground pattern repeats every 48 px (the classic's base shift)

REWARD_ALIVE = 0.1
REWARD_PIPE = 1.0

ROT_CANVAS = 45  # rotated sprites live on a 45 x 45 canvas centred on the bird (diagonal of 35 x 25 is 43)
ANGLES = np.arange(ROT_MIN, ROT_SHOWN_MAX + 1)  # every displayed angle is a whole degree: 45 - 3k, clipped

Color = tuple[int, int, int]


@dataclass(frozen=True)
class FlapperTheme:
    """The colours of everything drawn, and an optional texture behind the scene.

    Hashable (art is built once per theme and cached) and JSON-friendly: `FlapperTheme(**d)` accepts
    the dict that `dataclasses.asdict` gives, with colours as lists. `background_texture` is None (a
    plain sky with clouds, a skyline and bushes), "noise", "checker", "stripes", or the path of an
    image file (resized to fill the sky); `texture_strength` in [0, 1] is how much of it shows.
    """

    sky: Color = (78, 192, 202)
    cloud: Color = (233, 252, 217)
    city: Color = (168, 222, 204)
    bush: Color = (94, 196, 104)
    ground: Color = (222, 216, 149)
    ground_stripe: Color = (157, 225, 89)
    ground_stripe_dark: Color = (115, 191, 46)
    ground_edge: Color = (84, 56, 71)
    pipe: Color = (80, 150, 30)  # darker than the classic's green: in grayscale the classic pipe (151) is
    pipe_light: Color = (110, 175, 50)  # nearly the sky's grey (159); this one is 115, so gaps stand out at 80x80
    pipe_dark: Color = (55, 100, 20)
    outline: Color = (84, 56, 71)
    bird_body: Color = (250, 200, 40)
    bird_belly: Color = (250, 240, 170)
    bird_wing: Color = (255, 255, 235)
    bird_beak: Color = (240, 96, 40)
    bird_eye: Color = (255, 255, 255)
    bird_pupil: Color = (20, 20, 20)
    background_texture: str | None = None
    texture_strength: float = 0.5
    texture_seed: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "Color" or isinstance(v, list):
                c = tuple(int(x) for x in v)
                if len(c) != 3 or not all(0 <= x <= 255 for x in c):
                    raise ValueError(f"FlapperTheme.{f.name} must be an (r, g, b) triple in 0..255, got {v!r}")
                object.__setattr__(self, f.name, c)
        if not 0.0 <= self.texture_strength <= 1.0:
            raise ValueError(f"FlapperTheme.texture_strength must be in [0, 1], got {self.texture_strength}")
        tex = self.background_texture
        if tex is not None and tex not in ("noise", "checker", "stripes") and not Path(tex).is_file():
            raise ValueError(f"FlapperTheme.background_texture: {tex!r} is not noise|checker|stripes or an image file")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


THEMES: dict[str, FlapperTheme] = {
    "day": FlapperTheme(),
    "night": FlapperTheme(
        sky=(0, 135, 147), cloud=(30, 80, 110), city=(20, 110, 130), bush=(20, 120, 70),
        pipe=(200, 90, 60), pipe_light=(240, 140, 100), pipe_dark=(130, 50, 30),
        bird_body=(80, 160, 250), bird_belly=(190, 225, 255), bird_wing=(230, 240, 255), bird_beak=(250, 170, 30),
    ),
}


def resolve_theme(theme: FlapperTheme | dict[str, Any] | str | None) -> FlapperTheme:
    """A theme object, the dict form of one (e.g. from a checkpoint's env_kwargs), a preset name, or None."""
    if theme is None:
        return THEMES["day"]
    if isinstance(theme, FlapperTheme):
        return theme
    if isinstance(theme, str):
        if theme not in THEMES:
            raise ValueError(f"unknown Flapper theme {theme!r}; presets: {', '.join(THEMES)}")
        return THEMES[theme]
    if isinstance(theme, dict):
        return FlapperTheme(**theme)
    raise TypeError(f"theme must be a FlapperTheme, a dict, a preset name or None, got {type(theme).__name__}")


# --- art: drawn with pygame once per theme, then kept as numpy arrays ------------------------------


@dataclass(frozen=True)
class _Art:
    background: np.ndarray  # [SCREEN_H, SCREEN_W, 3] uint8: sky and scenery (rows >= BASE_Y overwritten by ground)
    ground: np.ndarray  # [SCREEN_H - BASE_Y, SCREEN_W + GROUND_PERIOD, 3] uint8
    pipe_up: np.ndarray  # [BASE_Y, PIPE_W, 3] upper pipe, lip at the bottom: rows [BASE_Y - gap_top:] are drawn
    pipe_down: np.ndarray  # [BASE_Y, PIPE_W, 3] lower pipe, lip at the top: rows [:BASE_Y - gap_bottom] are drawn
    sprites: tuple[np.ndarray, ...]  # 3 x [BIRD_H, BIRD_W, 4] uint8 RGBA, unrotated wing frames
    hitmasks: tuple[np.ndarray, ...]  # 3 x [BIRD_H, BIRD_W] bool
    # fixed point (x 256) so the per-frame blend is integer arithmetic: out = (roi * inv + rgb + 128) >> 8
    rot_rgb: np.ndarray  # [3, len(ANGLES), C, C, 3] uint16, 256 x premultiplied colour of the rotated sprite
    rot_inv_alpha: np.ndarray  # [3, len(ANGLES), C, C, 1] uint16, 256 x (1 - alpha)


def _surface_to_array(surf: Any, alpha: bool = False) -> np.ndarray:
    import pygame

    w, h = surf.get_size()
    mode = "RGBA" if alpha else "RGB"
    return np.frombuffer(pygame.image.tobytes(surf, mode), np.uint8).reshape(h, w, len(mode)).copy()


def _draw_bird(theme: FlapperTheme, wing: int) -> np.ndarray:
    """One wing frame (0 up, 1 mid, 2 down) as RGBA [25, 35, 4]; alpha is 0 or 255 (the hitmask)."""
    import pygame

    s = pygame.Surface((BIRD_W, BIRD_H), pygame.SRCALPHA)
    s.fill((0, 0, 0, 0))
    ol = theme.outline
    pygame.draw.ellipse(s, ol, (1, 1, 30, 23))
    pygame.draw.ellipse(s, theme.bird_body, (3, 3, 26, 19))
    pygame.draw.ellipse(s, theme.bird_belly, (8, 13, 18, 8))
    # eye (upper right) and beak (right, below the eye)
    pygame.draw.circle(s, ol, (23, 8), 6)
    pygame.draw.circle(s, theme.bird_eye, (23, 8), 5)
    pygame.draw.rect(s, theme.bird_pupil, (24, 6, 3, 5))
    pygame.draw.ellipse(s, ol, (20, 12, 15, 10))
    pygame.draw.ellipse(s, theme.bird_beak, (21, 13, 13, 8))
    pygame.draw.line(s, ol, (22, 17), (33, 17))
    # the wing, on the left half, at three heights
    wy = (3, 8, 12)[wing]
    wh = (9, 7, 9)[wing]
    pygame.draw.ellipse(s, ol, (0, wy, 15, wh + 2))
    pygame.draw.ellipse(s, theme.bird_wing, (1, wy + 1, 13, wh))
    return _surface_to_array(s, alpha=True)


def _texture(theme: FlapperTheme, h: int, w: int) -> np.ndarray | None:
    """[h, w, 3] float32 in [0, 255], or None."""
    tex = theme.background_texture
    if tex is None:
        return None
    yy, xx = np.mgrid[0:h, 0:w]
    if tex == "noise":
        rng = np.random.default_rng(theme.texture_seed)
        small = rng.uniform(0, 255, size=(h // 8 + 1, w // 8 + 1, 3)).astype(np.float32)
        return np.repeat(np.repeat(small, 8, axis=0), 8, axis=1)[:h, :w]
    if tex == "checker":
        v = (((yy // 16) + (xx // 16)) % 2 * 255).astype(np.float32)
        return np.repeat(v[:, :, None], 3, axis=2)
    if tex == "stripes":
        v = ((((yy + xx) // 12) % 2) * 255).astype(np.float32)
        return np.repeat(v[:, :, None], 3, axis=2)
    import cv2

    img = cv2.imread(tex, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"FlapperTheme.background_texture: cannot read image {tex}")
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32)


def _draw_background(theme: FlapperTheme) -> np.ndarray:
    import pygame

    s = pygame.Surface((SCREEN_W, SCREEN_H))
    s.fill(theme.sky)
    # clouds, a skyline and bushes along the horizon, as in the classic's backdrop
    for cx, cy, r in ((10, 318, 26), (50, 308, 30), (95, 318, 24), (140, 306, 32), (190, 316, 26),
                      (235, 306, 30), (280, 316, 28)):
        pygame.draw.circle(s, theme.cloud, (cx, cy), r)
    pygame.draw.rect(s, theme.cloud, (0, 318, SCREEN_W, 30))
    for i, (bw, bh) in enumerate(((22, 46), (16, 62), (26, 38), (18, 70), (24, 50), (14, 58), (28, 42),
                                   (20, 66), (22, 48), (16, 56), (26, 60), (20, 44), (18, 52))):
        x = i * 23 - 4
        pygame.draw.rect(s, theme.city, (x, 372 - bh, bw, bh + 4))  # plain blocks: fine detail costs video size
    for cx in range(-8, SCREEN_W + 20, 22):
        pygame.draw.circle(s, theme.bush, (cx, 392), 16)
    pygame.draw.rect(s, theme.bush, (0, 388, SCREEN_W, BASE_Y - 388))
    bg = _surface_to_array(s)
    tex = _texture(theme, BASE_Y, SCREEN_W)
    if tex is not None:
        a = theme.texture_strength
        bg[:BASE_Y] = np.clip(bg[:BASE_Y].astype(np.float32) * (1 - a) + tex * a, 0, 255).astype(np.uint8)
    return bg


def _draw_ground(theme: FlapperTheme) -> np.ndarray:
    import pygame

    w, h = SCREEN_W + GROUND_PERIOD, SCREEN_H - BASE_Y
    s = pygame.Surface((w, h))
    s.fill(theme.ground)
    pygame.draw.rect(s, theme.ground_edge, (0, 0, w, 2))
    pygame.draw.rect(s, theme.ground_stripe, (0, 2, w, 14))
    for x0 in range(-24, w + 24, 12):  # diagonal stripes, period 12 (divides GROUND_PERIOD)
        pygame.draw.polygon(s, theme.ground_stripe_dark, [(x0, 16), (x0 + 6, 16), (x0 + 14, 2), (x0 + 8, 2)])
    pygame.draw.rect(s, theme.ground_edge, (0, 16, w, 2))
    pygame.draw.rect(s, tuple(int(c * 0.9) for c in theme.ground), (0, 18, w, 4))
    for x0 in range(0, w, 24):  # speckles in the sand, period 24
        pygame.draw.rect(s, tuple(int(c * 0.93) for c in theme.ground), (x0 + 5, 40, 6, 3))
        pygame.draw.rect(s, tuple(int(c * 0.93) for c in theme.ground), (x0 + 17, 70, 5, 3))
    return _surface_to_array(s)


def _draw_pipes(theme: FlapperTheme) -> tuple[np.ndarray, np.ndarray]:
    import pygame

    s = pygame.Surface((PIPE_W, BASE_Y))  # the lower pipe: lip on top
    s.fill(theme.outline)
    pygame.draw.rect(s, theme.pipe, (2, LIP_H, PIPE_W - 4, BASE_Y - LIP_H))
    pygame.draw.rect(s, theme.pipe_light, (6, LIP_H, 6, BASE_Y - LIP_H))
    pygame.draw.rect(s, theme.pipe_dark, (PIPE_W - 12, LIP_H, 8, BASE_Y - LIP_H))
    pygame.draw.rect(s, theme.outline, (0, LIP_H - 2, PIPE_W, 2))
    pygame.draw.rect(s, theme.pipe, (2, 2, PIPE_W - 4, LIP_H - 4))
    pygame.draw.rect(s, theme.pipe_light, (5, 2, 6, LIP_H - 4))
    pygame.draw.rect(s, theme.pipe_dark, (PIPE_W - 10, 2, 7, LIP_H - 4))
    down = _surface_to_array(s)
    return down[::-1].copy(), down


def _rotate_premultiplied(sprite: np.ndarray, angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate an RGBA sprite about its centre onto the ROT_CANVAS square; premultiplied, so edges blend cleanly."""
    import cv2

    C = ROT_CANVAS
    canvas = np.zeros((C, C, 4), np.float32)
    oy, ox = C // 2 - BIRD_H // 2, C // 2 - BIRD_W // 2
    a = sprite[..., 3:4].astype(np.float32) / 255.0
    canvas[oy:oy + BIRD_H, ox:ox + BIRD_W, :3] = sprite[..., :3].astype(np.float32) * a
    canvas[oy:oy + BIRD_H, ox:ox + BIRD_W, 3:] = a
    if angle_deg != 0:
        M = cv2.getRotationMatrix2D((C // 2, C // 2), float(angle_deg), 1.0)  # positive = counter-clockwise
        canvas = cv2.warpAffine(canvas, M, (C, C), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=(0, 0, 0, 0))
    return canvas[..., :3].copy(), 1.0 - canvas[..., 3:4]


@functools.lru_cache(maxsize=8)
def _art(theme: FlapperTheme) -> _Art:
    import vidimit  # noqa: F401  (sets the headless SDL variables before pygame is imported)

    sprites = tuple(_draw_bird(theme, w) for w in range(3))
    rot = [[_rotate_premultiplied(sp, a) for a in ANGLES] for sp in sprites]
    pipe_up, pipe_down = _draw_pipes(theme)
    art = _Art(
        background=_draw_background(theme),
        ground=_draw_ground(theme),
        pipe_up=pipe_up,
        pipe_down=pipe_down,
        sprites=sprites,
        hitmasks=tuple(sp[..., 3] > 0 for sp in sprites),
        rot_rgb=np.rint(256 * np.stack([np.stack([r[0] for r in row]) for row in rot])).astype(np.uint16),
        rot_inv_alpha=np.rint(256 * np.stack([np.stack([r[1] for r in row]) for row in rot])).astype(np.uint16),
    )
    for arr in (art.background, art.ground, art.pipe_up, art.pipe_down, art.rot_rgb, art.rot_inv_alpha, *sprites):
        arr.setflags(write=False)
    return art


def bird_sprites(theme: FlapperTheme | dict[str, Any] | str | None = None) -> list[np.ndarray]:
    """The unrotated wing-animation sprites (index = info["bird_frame"]): RGBA uint8 [25, 35, 4], alpha = mask."""
    return [sp.copy() for sp in _art(resolve_theme(theme)).sprites]


# --- the env ---------------------------------------------------------------------------------------


class FlapperEnv(FrameWindow, gym.Env):
    """Fly a bird through gaps between pipes, as in the classic Flappy Bird.

    ## Action space
    `Discrete(2)`: 0 = do nothing, 1 = flap.

    ## Observation space
    The rendered RGB frame, `Box(0, 255, (512, 288, 3), uint8)` (height, width, channel), whatever
    `render_mode` is; `render()` in "rgb_array" mode returns the same frame. The true state goes to
    `info`, for experts, tests and truth files only (a learner must not read it):
    `bird_x`, `bird_y` (float, the bird's centre in frame pixels; the sprite is drawn rotated about it),
    `bird_vy` (px/step, positive = down), `bird_angle_deg` (the displayed angle, positive = nose up),
    `bird_rot_deg` (the classic's internal rotation before the display clip), `bird_frame` (wing
    sprite index 0..2), `pipes` (float32 [n, 3]: x_left, gap_top, gap_bottom for every pipe in play,
    including ones not yet on screen; free rows of a gap are gap_top..gap_bottom-1), `score`, `step`.

    ## Dynamics (per step, the classic's order)
    A flap sets vy = -9 and the rotation to +45; on a step without a flap, gravity adds +1 to vy up
    to a terminal 10 px/step, and the rotation drops by 3 down to -90 (shown: min(rotation, 20)).
    The bird moves by vy but never below resting on the ground. **Top of the frame:** the classic lets
    the bird fly off the top; here, if the move would put the sprite's top row above row 0, it is
    placed at row 0 and vy is set to 0 (it bumps the ceiling and starts falling). Pipes and ground move
    4 px/step left. A new pipe (gap top uniform in 80..221, gap 100 px) appears at x = 298 when the
    first pipe's left edge is in 1..4; a pipe is dropped once fully off the left edge. The wing
    sprite follows 0, 1, 2, 1, advancing every 3 steps.

    ## Rewards
    +0.1 for every step survived, +1 when the bird's centre passes a pipe's centre, 0 on the crash step.

    ## Starting state
    Bird centre at x = 74, y = 255 + U{-8..8}, vy = -9 (the classic starts as after a flap), rotation
    45; two pipes at x = 488 and 632 with random gaps; ground scroll and wing phase at zero.

    ## Episode end
    Terminated when the bird's (unrotated, pixel-exact) hitmask touches a pipe, or its bottom reaches
    the ground (bottom row >= 403, the classic's test). Truncation at 1000 steps comes from the
    registered TimeLimit (`gymnasium.make("vidimit/Flapper-v0")`).

    ## Arguments
    `render_mode`: None, "rgb_array" or "human" (a window opens on the first `render()`).
    `theme`: a `FlapperTheme`, its dict form, a preset name ("day", "night") or None (= "day").

    `reset(options=...)` accepts `bird_y`, `bird_vy` and `pipes` (a list of (x_left, gap_top)) to
    start from a chosen state, for tests and demonstrations.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": FPS}
    window_caption: ClassVar[str] = "vidimit Flapper"

    def __init__(self, render_mode: str | None = None, theme: FlapperTheme | dict[str, Any] | str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self.theme = resolve_theme(theme)
        self._art = _art(self.theme)
        self.action_space = spaces.Discrete(2)
        self.observation_space = spaces.Box(0, 255, (SCREEN_H, SCREEN_W, 3), np.uint8)
        self._window: Any = None
        self._clock: Any = None
        self._init_state(np.random.default_rng(0))

    @staticmethod
    def agent_sprites(variant: str = "") -> list[np.ndarray]:
        """The agent's look for the env's own detector (vidimit.detectors): the bird's wing frames; `variant` is
        a theme preset name ("" = the default)."""
        if variant and variant not in THEMES:
            raise ValueError(f"unknown theme {variant!r}; presets: {', '.join(THEMES)}")
        return bird_sprites(variant or None)

    # -- state ---------------------------------------------------------------------------------
    def _new_gap_top(self, rng: np.random.Generator) -> int:
        return GAP_Y_MIN + int(rng.integers(0, GAP_Y_RANGE))

    def _init_state(self, rng: np.random.Generator, options: dict[str, Any] | None = None) -> None:
        options = options or {}
        top = BIRD_START_TOP + int(rng.integers(-START_JITTER, START_JITTER + 1))
        if "bird_y" in options:
            top = round(float(options["bird_y"])) - BIRD_H // 2
        self._top = top  # row of the sprite's top edge; centre y = top + 12
        self._vy = int(options.get("bird_vy", START_VY))
        self._rot = ROT_FLAP
        self._loop = 0  # the classic's loopIter
        self._wing_i = 0  # index into WING_CYCLE
        self._ground_off = 0
        if "pipes" in options:
            self._pipes = [[int(x), int(g)] for x, g in options["pipes"]]
        else:
            self._pipes = [[FIRST_PIPE_X, self._new_gap_top(rng)],
                           [FIRST_PIPE_X + PIPE_SPACING, self._new_gap_top(rng)]]
        self._score = 0
        self._steps = 0
        self._crashed = False
        self._frame = self._compose()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._init_state(self.np_random, options)
        if self.render_mode == "human":
            self.render()
        return self._frame, self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0 (no flap) or 1 (flap), got {action!r}")
        if self._crashed:  # stepping past the end: nothing moves any more
            return self._frame, 0.0, True, False, self._info()
        flap = int(action) == 1
        if flap:
            self._vy = FLAP_VY
        # animation and ground (the classic advances them before moving the bird)
        if (self._loop + 1) % WING_PERIOD == 0:
            self._wing_i = (self._wing_i + 1) % len(WING_CYCLE)
        self._loop = (self._loop + 1) % 30
        self._ground_off = (self._ground_off - PIPE_VX) % GROUND_PERIOD
        if self._rot > ROT_MIN:
            self._rot -= ROT_STEP
        if self._vy < MAX_VY and not flap:
            self._vy += GRAVITY
        if flap:
            self._rot = ROT_FLAP
        self._top += min(self._vy, BASE_Y - self._top - BIRD_H)
        if self._top < 0:  # the ceiling: see "Top of the frame" in the class docstring
            self._top = 0
            self._vy = 0
        # pipes
        passed = 0
        for p in self._pipes:
            before = p[0] + (PIPE_W - 1) / 2
            p[0] += PIPE_VX
            if before > BIRD_X >= p[0] + (PIPE_W - 1) / 2:
                passed += 1
        if 0 < len(self._pipes) < 3 and 0 < self._pipes[0][0] < 5:
            self._pipes.append([PIPE_SPAWN_X, self._new_gap_top(self.np_random)])
        if self._pipes and self._pipes[0][0] < -PIPE_W:
            self._pipes.pop(0)
        self._score += passed
        self._steps += 1
        self._crashed = self._collides()
        reward = REWARD_PIPE * passed + (0.0 if self._crashed else REWARD_ALIVE)
        self._frame = self._compose()
        if self.render_mode == "human":
            self.render()
        return self._frame, float(reward), self._crashed, False, self._info()

    def _collides(self) -> bool:
        top, bottom = self._top, self._top + BIRD_H  # rows [top, bottom)
        if bottom >= BASE_Y - 1:
            return True
        mask = self._art.hitmasks[WING_CYCLE[self._wing_i]]
        for x, gap_top in self._pipes:
            c0, c1 = max(BIRD_LEFT, x), min(BIRD_LEFT + BIRD_W, x + PIPE_W)
            if c0 >= c1:
                continue
            cols = slice(c0 - BIRD_LEFT, c1 - BIRD_LEFT)
            if top < gap_top and mask[0:min(bottom, gap_top) - top, cols].any():
                return True
            gap_bottom = gap_top + PIPE_GAP
            if bottom > gap_bottom and mask[max(top, gap_bottom) - top:, cols].any():
                return True
        return False

    def _info(self) -> dict[str, Any]:
        pipes = np.array([[x, g, g + PIPE_GAP] for x, g in self._pipes], np.float32).reshape(-1, 3)
        return {
            "bird_x": float(BIRD_X),
            "bird_y": float(self._top + BIRD_H // 2),
            "bird_vy": float(self._vy),
            "bird_angle_deg": float(min(self._rot, ROT_SHOWN_MAX)),
            "bird_rot_deg": float(self._rot),
            "bird_frame": int(WING_CYCLE[self._wing_i]),
            "pipes": pipes,
            "score": int(self._score),
            "step": int(self._steps),
        }

    # -- rendering -------------------------------------------------------------------------------
    def _compose(self) -> np.ndarray:
        return self._draw_bird(self._compose_scene())

    def _compose_scene(self) -> np.ndarray:
        """Everything but the bird: background copy, pipe columns by slicing, the ground strip at its scroll."""
        art = self._art
        frame = art.background.copy()
        for x, gap_top in self._pipes:
            c0, c1 = max(0, x), min(SCREEN_W, x + PIPE_W)
            if c0 >= c1:
                continue
            pc = slice(c0 - x, c1 - x)
            frame[0:gap_top, c0:c1] = art.pipe_up[BASE_Y - gap_top:, pc]
            gb = gap_top + PIPE_GAP
            frame[gb:BASE_Y, c0:c1] = art.pipe_down[:BASE_Y - gb, pc]
        frame[BASE_Y:] = art.ground[:, self._ground_off:self._ground_off + SCREEN_W]
        return frame

    def _draw_bird(self, frame: np.ndarray) -> np.ndarray:
        """The pre-rotated sprite, centred on the bird centre, alpha-blended into its 45 x 45 region (clipped)."""
        art = self._art
        k = min(self._rot, ROT_SHOWN_MAX) - ROT_MIN
        w = WING_CYCLE[self._wing_i]
        half = ROT_CANVAS // 2
        y0, x0 = self._top + BIRD_H // 2 - half, BIRD_X - half
        r0, r1 = max(0, y0), min(SCREEN_H, y0 + ROT_CANVAS)
        roi = frame[r0:r1, x0:x0 + ROT_CANVAS]
        rgb = art.rot_rgb[w, k, r0 - y0:r1 - y0]
        inv = art.rot_inv_alpha[w, k, r0 - y0:r1 - y0]
        roi[...] = (roi * inv + rgb + 128) >> 8  # uint16: at most 255 * 256 + 129, no overflow
        return frame

