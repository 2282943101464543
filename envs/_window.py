"""The human render mode every built-in env shares: its last composed RGB frame shown in a pygame window."""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym


class FrameWindow:
    """Mixin for a gym.Env that composes `self._frame` ([H, W, 3] uint8) each step: `render()` returns it in
    rgb_array mode and shows it in a window in human mode; `close()` closes that window. pygame is imported only
    when a window opens, so headless use never touches a display."""

    window_caption: ClassVar[str] = "vidimit"
    _frame: Any
    _window: Any = None
    _clock: Any = None

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; use render_mode='rgb_array' or 'human'")
            return None
        if self.render_mode == "rgb_array":
            return self._frame
        import pygame

        import vidimit  # noqa: F401  (headless defaults unless the user set SDL_VIDEODRIVER)

        height, width = self._frame.shape[:2]
        if self._window is None:
            pygame.init()
            pygame.display.init()
            pygame.display.set_caption(self.window_caption)
            self._window = pygame.display.set_mode((width, height))
            self._clock = pygame.time.Clock()
        pygame.event.pump()
        surf = pygame.image.frombuffer(self._frame.tobytes(), (width, height), "RGB")
        self._window.blit(surf, (0, 0))
        pygame.display.flip()
        self._clock.tick(self.metadata["render_fps"])
        return None

    def close(self) -> None:
        if self._window is not None:
            import pygame

            pygame.display.quit()
            pygame.quit()
            self._window = None
            self._clock = None
