"""A Flappy game vidimit has never seen: a stand-in for "a Flappy implementation you have not seen".

Written the way the classic FlapPyBird is, not the way vidimit's own env is: pygame draws every frame,
the bird sprite is rotated with `pygame.transform.rotate` and blitted by the ROTATED surface's top-left
corner at (x, y) (so the sprite's centre moves when it turns), other colours, another frame size
(256x448), its own scripted expert (`expert()`, which `vidimit record` finds). Used by tests as
`--env classic_flappy:Classic-v0` with `tests/` on PYTHONPATH; nothing in vidimit imports it.
"""

from __future__ import annotations

import os
from typing import ClassVar

import gymnasium as gym
import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

W, H = 256, 448
BASE_Y = int(H * 0.79)
PIPE_W, GAP, PIPE_VX = 52, 110, -4
BIRD_X = 50
FLAP_VY, MAX_VY, GRAVITY = -9, 10, 1


def sprite(wing: int, outline=(25, 10, 40), body=(150, 70, 210), beak=(240, 120, 40),
           wing_colour=(230, 210, 250)) -> np.ndarray:
    """[24, 34, 4] RGBA: a bird of our own drawing, even-sized as FlapPyBird's (alpha = mask); wing 0..2."""
    import pygame

    s = pygame.Surface((34, 24), pygame.SRCALPHA)
    s.fill((0, 0, 0, 0))
    pygame.draw.ellipse(s, outline, (0, 1, 32, 22))
    pygame.draw.ellipse(s, body, (2, 3, 28, 18))
    pygame.draw.circle(s, (255, 255, 255), (23, 8), 5)
    pygame.draw.rect(s, (0, 0, 0), (24, 6, 2, 4))
    pygame.draw.polygon(s, beak, [(27, 13), (33, 16), (27, 19)])
    pygame.draw.ellipse(s, wing_colour, (3, (4, 9, 13)[wing], 12, 7))
    return np.frombuffer(pygame.image.tobytes(s, "RGBA"), np.uint8).reshape(24, 34, 4).copy()


class ClassicFlappyEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = "rgb_array"):
        self.render_mode = render_mode
        self.action_space = gym.spaces.Discrete(2)
        self.observation_space = gym.spaces.Box(0, 255, (H, W, 3), np.uint8)
        self._imgs = None

    def _gap_y(self) -> int:
        return int(self.np_random.integers(int(BASE_Y * 0.25), int(BASE_Y * 0.75) - GAP))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.y, self.vy, self.rot, self.t, self.score = float(H * 0.4), -9.0, 45.0, 0, 0
        self.pipes = [[W + 100.0, self._gap_y()], [W + 100.0 + W * 0.6, self._gap_y()]]
        return self._frame(), self._info()

    def step(self, action):
        flap = int(action) == 1 and self.y > -24
        if flap:
            self.vy, self.rot = float(FLAP_VY), 45.0
        else:
            self.vy = min(self.vy + GRAVITY, MAX_VY)
            self.rot = max(self.rot - 3.0, -90.0)
        self.y = max(self.y + self.vy, 0.0)
        reward = 0.1
        for p in self.pipes:
            p[0] += PIPE_VX
            mid = p[0] + PIPE_W / 2
            if mid <= BIRD_X + 17 < mid + 4:
                self.score += 1
                reward += 1.0
        if self.pipes[0][0] < -PIPE_W:
            self.pipes.pop(0)
            self.pipes.append([self.pipes[-1][0] + W * 0.6, self._gap_y()])
        self.t += 1
        crashed = self.y + 24 >= BASE_Y or any(
            p[0] < BIRD_X + 30 and p[0] + PIPE_W > BIRD_X + 4 and not (p[1] < self.y + 2 and self.y + 22 < p[1] + GAP)
            for p in self.pipes)
        return self._frame(), (0.0 if crashed else reward), crashed, False, self._info()

    def _info(self):
        return {"pos_px": (float(BIRD_X), float(self.y)), "bird_vy": self.vy, "score": self.score,
                "pipes": [tuple(p) for p in self.pipes]}

    def _frame(self) -> np.ndarray:
        import pygame

        if self._imgs is None:
            self._imgs = [pygame.image.frombuffer(sprite(w).tobytes(), (34, 24), "RGBA").copy() for w in range(3)]
        surf = pygame.Surface((W, H))
        surf.fill((250, 220, 180))
        for k in range(0, H, 16):  # a textured sky that scrolls
            pygame.draw.line(surf, (235, 200, 160), (0, (k + self.t) % H), (W, (k + self.t) % H), 3)
        for x, gy in self.pipes:
            pygame.draw.rect(surf, (60, 60, 160), (int(x), 0, PIPE_W, int(gy)))
            pygame.draw.rect(surf, (60, 60, 160), (int(x), int(gy) + GAP, PIPE_W, BASE_Y - int(gy) - GAP))
        pygame.draw.rect(surf, (120, 90, 60), (0, BASE_Y, W, H - BASE_Y))
        img = self._imgs[(self.t // 3) % 3]
        surf.blit(pygame.transform.rotate(img, min(self.rot, 20.0)), (BIRD_X, int(self.y)))
        return np.frombuffer(pygame.image.tobytes(surf, "RGB"), np.uint8).reshape(H, W, 3).copy()

    def render(self):
        return self._frame()

    def expert(self) -> ClassicExpert:
        return ClassicExpert()


class ClassicExpert:
    """Flap when the bird sinks below the middle of the next gap and is not rising."""

    def reset(self) -> None:
        pass

    def act(self, obs, info) -> int:
        y, vy = info["pos_px"][1], info["bird_vy"]
        ahead = [p for p in info["pipes"] if p[0] + PIPE_W > BIRD_X]
        target = (ahead[0][1] + GAP * 0.65) if ahead else H * 0.45
        return int(y + 12 + vy > target and vy >= 0)


if "Classic-v0" not in gym.registry:
    gym.register(id="Classic-v0", entry_point=ClassicFlappyEnv, max_episode_steps=1000)
