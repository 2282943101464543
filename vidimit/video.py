"""Reading and writing video files with OpenCV. BGR <-> RGB happens here and nowhere else.

OpenCV fails silently (a writer that could not open, a reader that decodes nothing), so every call
here checks what it got and raises `InputError` with the evidence.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import TracebackType

import numpy as np

from vidimit.errors import InputError
from vidimit.runs import atomic_path
from vidimit.types import VideoInfo

# FFmpeg (inside OpenCV) prints its own complaints ("moov atom not found") to stderr; we report the problem
# ourselves in one line, so silence it. Read when OpenCV opens its first capture, so set it on import.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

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


# ---------------------------------------------------------------------------------------------------------------
# Reading

# Suffixes taken as videos when a folder is given (a file named explicitly is tried whatever its suffix).
VIDEO_SUFFIXES = (".mp4", ".avi", ".webm", ".mkv", ".mov", ".m4v", ".mpg", ".mpeg", ".ogv", ".wmv", ".flv")
# Containers with an index (mp4, avi, mov) announce an exact frame count; Matroska/WebM announce one estimated from
# the duration, which may be off by a frame or a few per cent. Slack before a video is called truncated:
_ANNOUNCE_SLACK_FRAMES = 1
_ESTIMATED_COUNT_SUFFIXES = (".webm", ".mkv", ".ogv", ".flv")
_ESTIMATED_COUNT_SLACK = 0.02


class VideoReader:
    """Stream one video as RGB uint8 frames [H, W, 3], one frame in memory at a time.

    OpenCV says nothing when a file is missing, is not a video, or stops decoding half-way, so this
    class checks each case and raises `InputError` with the evidence. `info.n_frames` is the count
    actually decoded: the announced count until a full pass has finished, then the true one. A pass
    that decodes fewer frames than the container announced raises at its end (naming both counts)
    unless `allow_partial`, in which case `info` is updated and `truncated` is set.
    """

    def __init__(self, path: str | os.PathLike[str], allow_partial: bool = False,
                 resize_to: tuple[int, int] | None = None):
        self.path = Path(path)
        self.allow_partial = bool(allow_partial)
        # (width, height) the frames are rescaled to as they are read; `info` keeps the file's own size
        self.resize_to = None if resize_to is None else (int(resize_to[0]), int(resize_to[1]))
        self.truncated = False
        p = self.path
        if not p.exists():
            raise InputError(f"{p}: no such file")
        if p.is_dir():
            raise InputError(f"{p}: is a folder, not a video file")
        if p.stat().st_size == 0:
            raise InputError(f"{p}: empty file (0 bytes), not a video")
        cap = self._open()
        try:
            ok, first = cap.read()
            if not ok or first is None:
                raise InputError(f"{p}: OpenCV opened it but decoded no frame (empty or damaged video)")
            fps = float(cap.get(self._cv2.CAP_PROP_FPS))
            announced = round(cap.get(self._cv2.CAP_PROP_FRAME_COUNT))
        finally:
            cap.release()
        if not math.isfinite(fps) or fps <= 0:
            raise InputError(f"{p}: the video announces no usable frame rate ({fps}); re-encode it, e.g. with ffmpeg")
        h, w = first.shape[:2]
        announced = announced if announced > 0 else -1
        self.info = VideoInfo(path=str(p), fps=fps, width=int(w), height=int(h),
                              n_frames=max(announced, 0), n_frames_announced=announced)
        self._decoded_complete = False

    def _open(self):  # -> cv2.VideoCapture
        import cv2

        self._cv2 = cv2
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise InputError(f"{self.path}: not a video OpenCV can decode (not a video, an unsupported codec, or a "
                             f"file cut short so its index is lost)")
        return cap

    @property
    def size_wh(self) -> tuple[int, int]:
        return self.info.width, self.info.height

    def __len__(self) -> int:
        return self.info.n_frames

    def __iter__(self) -> Iterator[np.ndarray]:
        """Yield every frame as a fresh RGB uint8 array; check the count at the end (see the class doc)."""
        cv2 = self._cv2
        cap = self._open()
        n = 0
        h, w = self.info.height, self.info.width
        resize = self.resize_to if self.resize_to not in (None, (w, h)) else None
        if resize is not None:
            interp = cv2.INTER_AREA if resize[0] * resize[1] < w * h else cv2.INTER_LINEAR
        try:
            while True:
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    break
                if bgr.shape[0] != h or bgr.shape[1] != w:
                    raise InputError(f"{self.path}: frame {n} is {bgr.shape[1]}x{bgr.shape[0]}, the video "
                                     f"started at {w}x{h}")
                n += 1
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                if resize is not None:
                    rgb = cv2.resize(rgb, resize, interpolation=interp)
                yield rgb
        finally:
            cap.release()
        self._finish(n)

    def _finish(self, n_decoded: int) -> None:
        announced = self.info.n_frames_announced
        info = VideoInfo(path=self.info.path, fps=self.info.fps, width=self.info.width, height=self.info.height,
                         n_frames=n_decoded, n_frames_announced=announced)
        slack = _ANNOUNCE_SLACK_FRAMES
        if self.path.suffix.lower() in _ESTIMATED_COUNT_SUFFIXES:
            slack = max(slack, round(_ESTIMATED_COUNT_SLACK * announced))
        if announced > 0 and n_decoded < announced - slack:
            if not self.allow_partial:
                raise InputError(f"{self.path}: truncated video: decoded {n_decoded} of {announced} announced "
                                 f"frames; pass --allow-partial to use the frames that decode")
            self.truncated = True
        self.info = info
        self._decoded_complete = True

    def read_all(self, max_frames: int | None = None) -> np.ndarray:
        """All frames as one [T, H, W, 3] array: for short clips (tests, previews) only; it holds them all."""
        frames = []
        for i, f in enumerate(self):
            if max_frames is not None and i >= max_frames:
                break
            frames.append(f)
        return np.stack(frames) if frames else np.zeros((0, self.info.height, self.info.width, 3), np.uint8)


def open_video(path: str | os.PathLike[str], allow_partial: bool = False,
               resize_to: tuple[int, int] | None = None) -> VideoReader:
    """Open a video for streaming; raises `InputError` for a missing, empty or undecodable file.

    resize_to: (width, height) to rescale every frame to (e.g. the env's render size, so a video recorded at
    another resolution is seen at the scale the env's sprites and physics have)."""
    return VideoReader(path, allow_partial=allow_partial, resize_to=resize_to)


def same_shape_scale(video_wh: tuple[int, int], target_wh: tuple[int, int], tol: float = 0.01) -> float | None:
    """The uniform scale target / video when the two sizes have the same aspect ratio (within `tol`), else None
    (a cropped or letterboxed video cannot be undone by a resize)."""
    (vw, vh), (tw, th) = video_wh, target_wh
    sx, sy = tw / vw, th / vh
    return float((sx + sy) / 2) if abs(sx / sy - 1.0) <= tol else None


def _is_video_name(p: Path) -> bool:
    # atomic writers leave ".name.XXXX.mp4" temporaries while they work: never a video of the dataset
    return p.suffix.lower() in VIDEO_SUFFIXES and not p.name.startswith(".")


def list_videos(inputs: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Expand VIDEO|DIR arguments into video files, in the order given (a folder's files sorted by name).

    A folder means the video files directly inside it: subfolders (in particular `truth/`, which only
    evaluation may read) are never entered. A file named explicitly is kept whatever its suffix;
    `open_video` then says whether it decodes.
    """
    out: list[Path] = []
    inputs = list(inputs)
    if not inputs:
        raise InputError("no video given; pass a video file or a folder of videos")
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and _is_video_name(q))
            if not found:
                raise InputError(f"{p}: folder holds no video files (looked for {', '.join(VIDEO_SUFFIXES[:4])}, ...)")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise InputError(f"{p}: no such file or folder")
    seen: set[Path] = set()
    unique = []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def probe_dataset(paths: Iterable[str | os.PathLike[str]], allow_partial: bool = False) -> list[VideoInfo]:
    """Open every video of one dataset and check they share one frame size and fps.

    Cheap: it decodes only each file's first frame (truncation shows when a file is streamed). The
    error names the odd file, its size and fps, and the first file's.
    """
    infos: list[VideoInfo] = []
    for p in paths:
        info = open_video(p, allow_partial=allow_partial).info
        if infos:
            ref = infos[0]
            if (info.width, info.height) != (ref.width, ref.height) or abs(info.fps - ref.fps) > 1e-3 * ref.fps:
                raise InputError(f"{p}: {info.width}x{info.height} at {info.fps:g} fps differs from {ref.path}: "
                                 f"{ref.width}x{ref.height} at {ref.fps:g} fps; one dataset must share size and fps")
        infos.append(info)
    if not infos:
        raise InputError("no video given; pass a video file or a folder of videos")
    return infos


def resize_to_match(video_wh: tuple[int, int], target_wh: tuple[int, int], tol: float = 0.01) -> tuple[int, int] | None:
    """What a video's frames are rescaled to so they are seen at the target's scale (`learn`, and BC from the
    true actions, with the env's render size): the target size when the video has its shape at another
    resolution; None when the sizes agree or the shapes differ (a resize cannot undo a crop)."""
    if tuple(video_wh) == tuple(target_wh) or same_shape_scale(video_wh, target_wh, tol) is None:
        return None
    return int(target_wh[0]), int(target_wh[1])
