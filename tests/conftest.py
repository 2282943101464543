"""Shared test set-up: headless pygame and one torch thread, so tests behave the same on CI's 2 cores."""

import os

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.pop("DISPLAY", None)  # tests run as on a headless CI machine, even from a desktop
os.environ.pop("WAYLAND_DISPLAY", None)

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass
