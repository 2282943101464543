"""The expert videos' 80x80 frames on disk, memory-mapped, so learn's memory does not grow with hours of video.

RUN/frames/<stem>.v<PREPROCESS_VERSION>.u8 holds one video's preprocessed frames (vidimit.frames.preprocess) as raw
uint8 [T, 80, 80], T = file size / 6400: learn writes them while it decodes the video (one frame in memory at a
time, in whichever process detects it) and reads them back with `np.memmap`, so the predictor, the policy and
refine page them in from the file instead of holding every video in RAM. The preprocessing version is in the name:
frames made by another preprocessing are never reused. A file appears under its name only when complete (written
to a temporary file beside it, then renamed), so a Ctrl-C leaves either the whole file or none, and `--resume`
reuses every complete one instead of decoding the video again.

The tracks stay RUN/tracks/<stem>.npz: about 30 bytes a frame (3 MB for an hour at 30 fps), not worth a map.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vidimit.errors import InputError
from vidimit.frames import FRAME_SIZE, PREPROCESS_VERSION
from vidimit.runs import atomic_path

FRAME_BYTES = FRAME_SIZE * FRAME_SIZE


def frames_path(run_dir: str | os.PathLike[str], stem: str) -> Path:
    """Where video `stem`'s frames are kept in a run folder."""
    return Path(run_dir) / "frames" / f"{stem}.v{PREPROCESS_VERSION}.u8"


class FrameWriter:
    """Append 80x80 uint8 frames to a temporary file; `close()` renames it into place, `abort()` removes it."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self._ctx = atomic_path(self.path)
        self._file = open(self._ctx.__enter__(), "wb")  # noqa: SIM115 - closed by close() / abort()
        self.n_frames = 0

    def write(self, frame80: np.ndarray) -> None:
        if frame80.shape != (FRAME_SIZE, FRAME_SIZE) or frame80.dtype != np.uint8:
            raise ValueError(f"a stored frame is [{FRAME_SIZE}, {FRAME_SIZE}] uint8, got {frame80.shape} "
                             f"{frame80.dtype}")
        self._file.write(np.ascontiguousarray(frame80).data)
        self.n_frames += 1

    def close(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._ctx.__exit__(None, None, None)

    def abort(self) -> None:
        self._file.close()
        err = RuntimeError("aborted")
        self._ctx.__exit__(RuntimeError, err, None)


def write_frames(path: str | os.PathLike[str], frames80: np.ndarray) -> None:
    """Store [T, 80, 80] uint8 frames at `path` (atomic)."""
    w = FrameWriter(path)
    try:
        for f in np.asarray(frames80):
            w.write(f)
    except BaseException:
        w.abort()
        raise
    w.close()


def open_frames(path: str | os.PathLike[str], n_frames: int | None = None) -> np.ndarray:
    """The frames at `path` as a read-only-on-disk memory map [T, 80, 80] uint8 (copy-on-write: an in-memory
    change never reaches the file). n_frames: the count expected (InputError if the file holds another)."""
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError:
        raise InputError(f"{p}: no such frame store file") from None
    if size % FRAME_BYTES:
        raise InputError(f"{p}: {size} bytes is not a whole number of {FRAME_SIZE}x{FRAME_SIZE} frames "
                         "(damaged? delete it and it is rebuilt from the video)")
    n = size // FRAME_BYTES
    if n_frames is not None and n != n_frames:
        raise InputError(f"{p}: holds {n} frames, expected {n_frames} (delete it and it is rebuilt from the video)")
    if n == 0:
        return np.zeros((0, FRAME_SIZE, FRAME_SIZE), np.uint8)
    return np.memmap(p, dtype=np.uint8, mode="c", shape=(n, FRAME_SIZE, FRAME_SIZE))
