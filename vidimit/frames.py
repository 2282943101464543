"""The ONE preprocessing between a raw RGB frame and the policy: grayscale, 80x80, stack of 4 (the paper).

Video frames and env frames both go through `preprocess`, so a policy trained on expert videos sees
env frames exactly as it saw the videos. Changing anything here changes what every policy sees:
bump `PREPROCESS_VERSION` so checkpoints made with the old one are refused.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

FRAME_SIZE = 80
STACK = 4
PREPROCESS_VERSION = 2
_MID = 2 * FRAME_SIZE  # intermediate size: bilinear down to 160x160, then an exact 2x2 area average


def preprocess(frame_rgb: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 RGB -> [80, 80] uint8 grayscale.

    Two stages instead of one INTER_AREA resize: OpenCV's area resize at a non-integer ratio
    (288x512 -> 80x80) cost ~4x more than the whole env step, and this path is run on every explorer
    and evaluation step. Bilinear to 160x160 and a 2x2 area average stay within ~1 grey level of the
    single area resize on our frames (mean abs difference 1.1) and still average codec noise over
    neighbouring pixels. Grey conversion runs on the small image (the weights are linear, so the order
    only changes rounding).
    """
    import cv2

    if frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 frame [H, W, 3], got {frame_rgb.shape} {frame_rgb.dtype}")
    while frame_rgb.shape[0] >= 4 * _MID and frame_rgb.shape[1] >= 4 * _MID:
        frame_rgb = cv2.pyrDown(frame_rgb)  # large frames (HD video): halve first, so bilinear does not alias
    small = cv2.resize(frame_rgb, (_MID, _MID), interpolation=cv2.INTER_LINEAR)
    gray = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
    return cv2.resize(gray, (FRAME_SIZE, FRAME_SIZE), interpolation=cv2.INTER_AREA)


LEVEL_MAX = 8  # a larger offset is not a codec's: other art or another picture (the frames are left as they are)


def level_offset(video80: Sequence[np.ndarray], env80: np.ndarray) -> int:
    """The grey levels to add to preprocessed video frames so that they match the env's own rendering: the median
    over pixels of the difference of the two median images, rounded. Why: a video codec shifts the levels (the mp4
    of `vidimit record`: Flapper's and Catcher's frames 2 levels darker than the env's, CartPole's 3), so a net
    trained on video frames sees every env frame offset. Catcher's BC from the true actions pressed nothing in the
    env (0.52 of the expert's 31.65 on 50 episodes) and returns 13.54 with its input mean moved by +2
    (vidimit.policy.at_env_levels; BENCHMARKS.md, "Session 24"). The median images keep the scene (backdrop,
    floor) and drop what moves, so the expert's and the env frames' other states hardly count. video80:
    [T, 80, 80] arrays (every 10th frame is used); env80: [N, 80, 80] frames of the env."""
    v = np.concatenate([np.asarray(f)[::10] for f in video80])
    d = np.median(np.asarray(env80), axis=0).astype(np.float64) - np.median(v, axis=0)
    return int(np.round(np.median(d)))


def shift_levels(frames80: np.ndarray, offset: int) -> np.ndarray:
    """frames80 + offset grey levels, clipped to 0..255 (the same array when offset is 0)."""
    if offset == 0:
        return frames80
    return np.clip(np.asarray(frames80, np.int16) + int(offset), 0, 255).astype(np.uint8)


def stack_frames(gray80: np.ndarray) -> np.ndarray:
    """[T, 80, 80] preprocessed frames of one episode -> [T, 4, 80, 80] stacks, oldest first.

    Stack t holds frames t-3..t; before the episode's start the first frame is repeated, exactly as
    `FrameStacker` does at `reset`, so the policy's first decisions see the same input in both worlds.
    """
    if gray80.ndim != 3:
        raise ValueError(f"expected [T, 80, 80], got {gray80.shape}")
    T = len(gray80)
    idx = np.arange(T)[:, None] + np.arange(-STACK + 1, 1)[None, :]
    return gray80[np.clip(idx, 0, None)]


class FrameStacker:
    """Online twin of `stack_frames` for an env: `reset(frame)` then `push(frame)` each step."""

    def __init__(self) -> None:
        self._frames: deque[np.ndarray] = deque(maxlen=STACK)

    @classmethod
    def from_stack(cls, stack_u8: np.ndarray) -> FrameStacker:
        """A stacker that goes on from a stack it returned before (a branch from a copy of the env)."""
        st = cls()
        st._frames.extend(np.asarray(stack_u8, np.uint8))
        return st

    def reset(self, frame_rgb: np.ndarray) -> np.ndarray:
        g = preprocess(frame_rgb)
        self._frames.clear()
        self._frames.extend([g] * STACK)
        return self.stack()

    def push(self, frame_rgb: np.ndarray) -> np.ndarray:
        if not self._frames:
            return self.reset(frame_rgb)
        self._frames.append(preprocess(frame_rgb))
        return self.stack()

    def stack(self) -> np.ndarray:
        """[4, 80, 80] uint8, oldest first."""
        return np.stack(self._frames, axis=0)
