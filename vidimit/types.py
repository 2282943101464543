"""The typed values that flow between stages (see the data flow in README's architecture section).

Frozen dataclasses whose field names carry units and shapes, validated in `__post_init__` so a
mistake shows where it was made, not three stages later. Conversions are pure functions elsewhere.

Timing convention, used everywhere: a video of an episode with T actions has T+1 frames; frame t
is what the agent saw *before* action t, and action t's effect first shows in frame t+1. So an
expert pair for inference is (phi[t], phi[t+1]) and its action index is t.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass(frozen=True)
class VideoInfo:
    """Metadata of one video file. `n_frames` is the count actually decoded, not the one announced."""

    path: str
    fps: float
    width: int
    height: int
    n_frames: int
    n_frames_announced: int = -1

    def __post_init__(self) -> None:
        _check(self.width > 0 and self.height > 0, f"video {self.path}: bad size {self.width}x{self.height}")
        _check(self.n_frames >= 0, f"video {self.path}: negative frame count")


@dataclass(frozen=True)
class Track:
    """Per-frame detections of the agent in one video.

    pos_px:    [T, 2] float32, (x, y) of the detector's rotation-invariant anchor, frame pixels; NaN where not found
    found:     [T] bool
    angle_deg: [T] float32, rotation the sprite was matched at (0 where unknown / not found)
    sprite:    [T] int16, index of the matched animation frame (-1 where unknown / not found)
    score:     [T] float32, detector confidence in [0, 1] (0 where not found)
    pos_tl_px: optional [T, 2] float32, top-left of the rotated sprite's bounding box (pygame's rotate size), for
               games that place the rotated surface by its corner (classic FlapPyBird); vidimit.phi may choose it
    """

    pos_px: np.ndarray
    found: np.ndarray
    angle_deg: np.ndarray
    sprite: np.ndarray
    score: np.ndarray
    source: str = ""
    detector: str = ""
    pos_tl_px: np.ndarray | None = None

    def __post_init__(self) -> None:
        T = len(self.found)
        _check(self.pos_px.shape == (T, 2), f"Track.pos_px must be [T, 2] with T={T}, got {self.pos_px.shape}")
        for name in ("angle_deg", "sprite", "score"):
            arr = getattr(self, name)
            _check(arr.shape == (T,), f"Track.{name} must be [T] with T={T}, got {arr.shape}")
        _check(self.found.dtype == np.bool_, "Track.found must be bool")
        _check(bool(np.all(np.isfinite(self.pos_px[self.found]))), "Track.pos_px is NaN where found is True")
        if self.pos_tl_px is not None:
            _check(self.pos_tl_px.shape == (T, 2), f"Track.pos_tl_px must be [T, 2] with T={T}")
            _check(bool(np.all(np.isfinite(self.pos_tl_px[self.found]))), "Track.pos_tl_px is NaN where found")

    def __len__(self) -> int:
        return len(self.found)

    @property
    def found_fraction(self) -> float:
        return float(self.found.mean()) if len(self.found) else 0.0


@dataclass(frozen=True)
class Phi:
    """phi(s_t) for one trajectory: what the predictor, reward and dynamics see.

    values: [T, D] float32, e.g. (x, y, vx, vy) in pixels and pixels/step
    filled: [T] bool, True where the value was interpolated over a detector gap (never silently invented)
    names:  D names, e.g. ("x", "y", "vx", "vy")
    """

    values: np.ndarray
    filled: np.ndarray
    names: tuple[str, ...]
    source: str = ""

    def __post_init__(self) -> None:
        _check(self.values.ndim == 2, f"Phi.values must be [T, D], got {self.values.shape}")
        T, D = self.values.shape
        _check(self.filled.shape == (T,), f"Phi.filled must be [T]={T}, got {self.filled.shape}")
        _check(len(self.names) == D, f"Phi.names has {len(self.names)} names for D={D}")
        _check(bool(np.all(np.isfinite(self.values))), f"Phi {self.source}: values must be finite")

    def __len__(self) -> int:
        return len(self.values)

    @property
    def dim(self) -> int:
        return self.values.shape[1]


@dataclass(frozen=True)
class Transitions:
    """(phi, a, phi') from the explorer, with the estimated reward that prioritises their sampling.

    phi, next_phi: [N, D] float32
    actions:       [N] int64 (discrete) or [N, A] float32 (continuous)
    reward:        [N] float32, the heuristic (estimated) reward of that step
    prev_actions:  [N, K] int64 or None: the K discrete actions taken before, a_{t-1} first; -1 where unknown
                   (before the episode's start). What a dynamics model with an action history needs.
    """

    phi: np.ndarray
    actions: np.ndarray
    next_phi: np.ndarray
    reward: np.ndarray
    prev_actions: np.ndarray | None = None

    def __post_init__(self) -> None:
        N = len(self.phi)
        _check(self.phi.ndim == 2 and self.next_phi.shape == self.phi.shape,
               f"Transitions: phi {self.phi.shape} and next_phi {self.next_phi.shape} must both be [N, D]")
        _check(len(self.actions) == N and self.reward.shape == (N,),
               f"Transitions: actions {self.actions.shape} and reward {self.reward.shape} must have N={N}")
        if self.prev_actions is not None:
            _check(self.prev_actions.ndim == 2 and len(self.prev_actions) == N,
                   f"Transitions: prev_actions must be [N={N}, K], got {self.prev_actions.shape}")

    def __len__(self) -> int:
        return len(self.phi)

    @property
    def discrete(self) -> bool:
        return self.actions.ndim == 1


@dataclass(frozen=True)
class InferredActions:
    """Actions inferred for one expert trajectory through the dynamics model.

    actions:    [T] int64 (discrete) or [T, A] float32 (continuous); actions[t] moves phi[t] to phi[t+1]
    confidence: [T] float32, discrete: margin between best and second-best action error (0 = a tie)
    valid:      [T] bool, False where phi[t] or phi[t+1] was gap-filled (excluded from policy training)
    """

    actions: np.ndarray
    confidence: np.ndarray
    valid: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    source: str = ""

    def __post_init__(self) -> None:
        T = len(self.actions)
        _check(self.confidence.shape == (T,), f"InferredActions.confidence must be [T]={T}")
        if len(self.valid) == 0:
            object.__setattr__(self, "valid", np.ones(T, bool))
        _check(self.valid.shape == (T,), f"InferredActions.valid must be [T]={T}")

    def __len__(self) -> int:
        return len(self.actions)
