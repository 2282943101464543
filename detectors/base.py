"""The detector protocol: one RGB frame in, where the agent is (or that it was not found) out.

A detector is stateful on purpose: the agent moves a few pixels per frame, so searching near where
it was (and at the rotation it had) is both faster and more robust than searching the whole frame.
Call `reset()` at the start of every video or episode so one video's last position never leaks
into the next.

Anchors. `x, y` is the centre of the (unrotated) sprite, which is the rotation centre when a game
rotates its sprite about its centre (pygame's `rotate` keeps the centre fixed, our Flapper draws the
bird centred on its physical position). Some games instead blit the *rotated* surface with its
top-left corner at the physical position (the classic FlapPyBird), so there the physics follows the
top-left of the rotated bounding box and the centre wobbles as the sprite turns. Detectors that know
the matched rotation also report that corner (`x_tl, y_tl`, sized as `pygame.transform.rotate` sizes
the rotated surface); `vidimit.phi` picks the anchor whose motion is the most regular.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

NAN = float("nan")


class Detection(NamedTuple):
    """One frame's answer. Positions in frame pixels, array-index coordinates (pixel i's centre is at i).

    x, y:       sprite centre (the rotation-invariant anchor when the game rotates about the centre); NaN if not found
    found:      whether the agent was found
    angle_deg:  rotation the sprite was matched at, counter-clockwise on screen (pygame's sign); 0 if unknown
    sprite:     index of the matched animation frame (-1 if unknown)
    score:      confidence in [0, 1]; 0 if not found
    x_tl, y_tl: top-left corner of the rotated sprite's bounding box (NaN if unknown / not found)

    A NamedTuple, not a dataclass: it is made once per frame on the detector's hot path.
    """

    x: float = NAN
    y: float = NAN
    found: bool = False
    angle_deg: float = 0.0
    sprite: int = -1
    score: float = 0.0
    x_tl: float = NAN
    y_tl: float = NAN


NOT_FOUND = Detection()


@runtime_checkable
class Detector(Protocol):
    """What every detector provides. `name` is the spec string that rebuilds it (stored in tracks)."""

    name: str

    def reset(self) -> None:
        """Forget the previous frames: call at each new video / episode."""
        ...

    def detect(self, frame_rgb: np.ndarray) -> Detection:
        """Find the agent in one RGB uint8 frame [H, W, 3]."""
        ...


def pygame_rotated_size(w: int, h: int, angle_deg: float) -> tuple[int, int]:
    """(width, height) of `pygame.transform.rotate(surface_w_h, angle_deg)`, by pygame's own formula.

    pygame truncates the rotated bounding box to int, and special-cases multiples of 90 degrees.
    """
    a = angle_deg % 360.0
    if a % 90.0 == 0.0:
        return (w, h) if a % 180.0 == 0.0 else (h, w)
    rad = math.radians(angle_deg)
    s, c = math.sin(rad), math.cos(rad)
    cx, cy, sx, sy = c * w, c * h, s * w, s * h
    nx = int(max(abs(cx + sy), abs(cx - sy), abs(-cx + sy), abs(-cx - sy)))
    ny = int(max(abs(sx + cy), abs(sx - cy), abs(-sx + cy), abs(-sx - cy)))
    return nx, ny
