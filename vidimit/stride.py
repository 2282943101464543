"""Video frames are not env steps (issue 11, item 7): how many video frames one env step lasts.

A screen capture runs at its own rate: a 60 fps capture of a game that steps every 4 frames, or a video with
every frame shown twice, holds K frames per env step. Everything Algorithm 1 pairs with an env step (phi's
velocity, the predictor's next phi, the inferred action, the policy's frame stack) must then see every K-th
frame, and `learn` subsamples the expert videos once, right after detection (`subsample_track`), so no later
stage needs to know.

`estimate_stride` finds K from the videos' own picture changes (the mean |difference| of consecutive 80x80
frames): within an env step the picture repeats, up to codec noise; across a step it changes, as the env's own
frames do from one step to the next. K is the largest stride at which every video has a phase whose within-step
changes (their 90th percentile) stay under `max_ratio` of its across-step changes (their median); the env's
frames under random actions are the check that an env step does change the picture (else nothing can be told).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vidimit.types import Track

MAX_STRIDE = 8
MIN_CHANGE = 8.0  # grey levels: an across-step change must be at least this (codec noise is a few levels)


def step_frames(n_frames: int, stride: int, phase: int) -> np.ndarray:
    """Indices of one video frame per env step: a frame of the partial step before `phase` (if any), then every
    `stride`th frame from `phase`."""
    idx = np.arange(phase, n_frames, stride)
    return np.concatenate([[phase - 1], idx]).astype(np.int64) if phase > 0 else idx


@dataclass(frozen=True)
class StrideEstimate:
    """stride: video frames per env step; phases: per video, the first frame of an env step (0..stride-1);
    within / across: the within-step and across-step picture change (grey levels, the worst video's) at that
    stride; env_change: the median change between consecutive env frames (grey levels); given: from --frame-stride."""

    stride: int
    phases: tuple[int, ...]
    within: float
    across: float
    env_change: float
    given: bool = False

    def line(self) -> str:
        if self.given:
            return f"frame stride {self.stride} (given): one video frame in {self.stride} is used per env step"
        if self.stride == 1:
            return (f"frame stride 1: every video frame is one env step (no stride up to {MAX_STRIDE} repeats the "
                    f"picture within a step; the env's frame changes by {self.env_change:.1f} grey levels a step)")
        return (f"frame stride {self.stride}: the videos repeat each picture for {self.stride} frames (change "
                f"within a step {self.within:.2f} vs {self.across:.2f} across, the env's own {self.env_change:.2f} "
                f"a step), so one frame in {self.stride} is used per env step; override with --frame-stride K")


def frame_changes(frames80: np.ndarray) -> np.ndarray:
    """[T, 80, 80] uint8 -> [T-1] max |frame[t+1] - frame[t]| in grey levels.

    The max, not the mean: a 2x4-px object moving is a large change in a few pixels (Catcher: a median of 187
    grey levels, while its mean over the frame is 0.15), and a repeated picture through mp4v differs by at most
    a few levels anywhere (median 1 on Catcher and 3 on Flapper, shown twice)."""
    f = np.asarray(frames80, np.int16)
    return np.abs(np.diff(f, axis=0)).reshape(len(f) - 1, -1).max(axis=1).astype(np.float64)


def _fit(d: np.ndarray, k: int) -> tuple[float, int, float, float]:
    """(score, phase, within, across) of the best phase at stride k: the within-step changes' 90th percentile
    over the across-step changes' median (lower is better)."""
    best = (np.inf, 0, np.inf, 0.0)
    t = np.arange(len(d))
    for p in range(k):
        j = (t - p) % k  # change d[t] is between frames t and t+1: across a step when frame t+1 starts one
        across_m = j == k - 1
        if across_m.sum() < 3 or (~across_m).sum() < 3:
            continue
        within, across = float(np.quantile(d[~across_m], 0.9)), float(np.median(d[across_m]))
        score = within / max(across, 1e-6)
        if score < best[0]:
            best = (score, p, within, across)  # frame p + 1 + (k - 1) = p (mod k) starts a step
    return best


def estimate_stride(videos_frames80: Sequence[np.ndarray], env_frames80: np.ndarray | None = None,
                    max_stride: int = MAX_STRIDE, max_ratio: float = 0.25) -> StrideEstimate:
    """K video frames per env step (1 unless the videos clearly repeat their pictures K times), and each video's
    phase. env_frames80: consecutive env frames under random actions [N, 80, 80], for the across-step scale."""
    changes = [frame_changes(f) for f in videos_frames80 if len(f) >= 3]
    env_change = float(np.median(frame_changes(env_frames80))) if env_frames80 is not None and len(env_frames80) > 2 \
        else float("nan")
    for k in range(max_stride, 1, -1):
        fits = [_fit(d, k) for d in changes]
        if changes and all(f[0] <= max_ratio and f[3] >= MIN_CHANGE for f in fits):
            return StrideEstimate(k, tuple(f[1] for f in fits), max(f[2] for f in fits), min(f[3] for f in fits),
                                  env_change)
    return StrideEstimate(1, tuple(0 for _ in changes), 0.0, float(np.median(np.concatenate(changes)))
                          if changes else 0.0, env_change)


def subsample_track(track: Track, stride: int, phase: int) -> Track:
    """One detection per env step (`step_frames`)."""
    if stride == 1 and phase == 0:
        return track
    sl = step_frames(len(track), stride, phase)
    return dataclasses.replace(track, pos_px=track.pos_px[sl], found=track.found[sl], angle_deg=track.angle_deg[sl],
                               sprite=track.sprite[sl], score=track.score[sl],
                               pos_tl_px=None if track.pos_tl_px is None else track.pos_tl_px[sl])
