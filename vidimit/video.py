"""Reading and writing video files with OpenCV. BGR <-> RGB happens here and nowhere else.

OpenCV fails silently (a writer that could not open, a reader that decodes nothing), so every call
here checks what it got and raises `InputError` with the evidence.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import TracebackType

import numpy as np

from vidimit.errors import InputError
from vidimit.runs import atomic_path

# Container suffix -> fourcc OpenCV can write on this machine (avc1/H264 writers fail to open).
WRITE_FOURCC = {".mp4": "mp4v", ".avi": "MJPG", ".webm": "VP80", ".mkv": "FFV1"}


class VideoWriter:
    """Write RGB uint8 frames [H, W, 3] to a video file, atomically.

    Frames go to a temporary file beside the target, renamed over it on `close()` (or a clean exit
    from the `with` block); an exception inside the block removes the temporary file, so a failed
    or interrupted write never leaves a truncated video under the real name.
    """

    def __init__(self, path: str | os.PathLike[str], fps: float, size_wh: tuple[int, int],
                 fourcc: str | None = None):
        import cv2

        self.path = Path(path)
        suffix = self.path.suffix.lower()
        code = fourcc or WRITE_FOURCC.get(suffix)
        if code is None:
            raise InputError(f"{self.path}: unsupported video type {suffix!r}; use one of {sorted(WRITE_FOURCC)}")
        self.size_wh = (int(size_wh[0]), int(size_wh[1]))
        self.n_frames = 0
        self._ctx = atomic_path(self.path)
        tmp = self._ctx.__enter__()
        self._writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*code), float(fps), self.size_wh)
        if not self._writer.isOpened():
            self._ctx.__exit__(RuntimeError, RuntimeError("writer"), None)
            raise InputError(f"{self.path}: OpenCV could not open a {code} writer for {suffix}")
        self._cv2 = cv2

    def write(self, frame_rgb: np.ndarray) -> None:
        h, w = frame_rgb.shape[:2]
        if (w, h) != self.size_wh or frame_rgb.dtype != np.uint8 or frame_rgb.shape[-1] != 3:
            raise ValueError(f"frame {frame_rgb.shape} {frame_rgb.dtype} does not match writer size "
                             f"{self.size_wh} RGB uint8")
        self._writer.write(self._cv2.cvtColor(frame_rgb, self._cv2.COLOR_RGB2BGR))
        self.n_frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            self._ctx.__exit__(None, None, None)

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            self._ctx.__exit__(RuntimeError, RuntimeError("aborted"), None)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
