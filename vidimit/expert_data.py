"""Expert videos as Algorithm 1 reads them: detect (or reload) a track per video, phi on the whole set, and the
80x80 frames the predictor and the policy see, from ONE decoding pass per video.

Nothing here reads a truth/ file: phi comes from the detector on the frames only.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.errors import InputError


@dataclass(frozen=True)
class ExpertVideo:
    """One expert video. frames80: [T+1, 80, 80] uint8 (vidimit.frames.preprocess); phi: T+1 steps.
    level_offset: the grey levels to add to frames80 to see them as the env renders (learn's `at_env_levels`)."""

    path: Path
    stem: str
    track: Any
    phi: Any
    frames80: np.ndarray
    level_offset: int = 0


def _stems(paths: Sequence[Path]) -> list[str]:
    """Unique file stems (a clash gets the index appended): the names of tracks/ and inferred/ files."""
    seen: dict[str, int] = {}
    out = []
    for i, p in enumerate(paths):
        s = p.stem
        out.append(s if s not in seen else f"{s}-{i}")
        seen[s] = i
    return out


@dataclass(frozen=True)
class VideoJob:
    """One video's detection, self-contained, so it gives the same answer in this process, a worker process or a
    Ray task (vidimit.parallel): every video starts from `detector` as it was built, never from the state another
    video left in it (fresh per video: on the shipped Flapper and Catcher recordings as accurate as carrying it
    from one video to the next, BENCHMARKS.md "Scale").

    track_path: a track to reload instead of detecting if it exists, else where to save the new one (learn's
    RUN/tracks/<stem>.npz); None: return the track only (`vidimit detect` writes after every video is good).
    frames_path: where the 80x80 frames go (vidimit.store), or None for none; an existing complete file is reused.
    preview_path: write the video with the detection drawn here. viewer_every / jpeg_quality: keep every k-th full
    frame JPEG-encoded for the viewer (0: none). progress: a per-frame bar (in-process runs only).
    """

    index: int
    path: Path
    detector: Any
    resize_to: tuple[int, int] | None = None
    allow_partial: bool = False
    track_path: Path | None = None
    frames_path: Path | None = None
    preview_path: Path | None = None
    viewer_every: int = 0
    jpeg_quality: int = 75
    progress: bool = False


@dataclass(frozen=True)
class VideoResult:
    """What `detect_one` found: the track, the decoded video's facts, and the viewer's frames (frame, JPEG)."""

    index: int
    path: Path
    track: Any
    seconds: float
    info: Any  # vidimit.types.VideoInfo after the pass (n_frames decoded)
    truncated: bool
    detected: bool  # False: the track was reloaded from track_path
    viewer_frames: tuple[tuple[int, bytes], ...] = ()


class _FrameSink:
    """Per decoded frame: its 80x80 version to the store, every k-th full frame to the viewer (as JPEG)."""

    def __init__(self, writer: Any, every: int, quality: int):
        from vidimit.frames import preprocess

        self.writer, self.every, self.quality, self._preprocess = writer, int(every), int(quality), preprocess
        self.n = 0
        self.jpegs: list[tuple[int, bytes]] = []

    def __call__(self, frame_rgb: np.ndarray) -> None:
        if self.every and self.n % self.every == 0:
            import cv2

            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            if ok:
                self.jpegs.append((self.n, buf.tobytes()))
        if self.writer is not None:
            self.writer.write(self._preprocess(frame_rgb))
        self.n += 1


_PRISTINE_BY_ID: dict[int, tuple[Any, Any]] = {}  # id -> (the detector, kept alive; the equal one first seen)
_PRISTINE_BY_PICKLE: dict[bytes, Any] = {}


def fresh_detector(detector: Any) -> Any:
    """A copy of `detector` as it was built, for one video. It shares the template caches of every copy made in
    this process from an equal detector (`fresh_copy`, where the detector has one: they are pure functions of its
    sprites), so each video starts afresh without rebuilding them; a worker process, which unpickles a new equal
    detector with every job, finds the first one by its pickle."""
    import copy
    import hashlib
    import pickle

    entry = _PRISTINE_BY_ID.get(id(detector))
    if entry is None or entry[0] is not detector:
        digest = hashlib.sha1(pickle.dumps(detector)).digest()
        entry = (detector, _PRISTINE_BY_PICKLE.setdefault(digest, detector))  # an equal one first seen, or itself
        _PRISTINE_BY_ID[id(detector)] = entry
    base = entry[1]
    fresh = getattr(base, "fresh_copy", None)
    return fresh() if fresh is not None else copy.deepcopy(base)


def detect_one(job: VideoJob) -> VideoResult:
    """Detect the agent in one video (or reload its track) and store its 80x80 frames, in one decoding pass.

    The per-video function that `vidimit detect` and learn map over their videos (vidimit.parallel.pmap). A
    complete frame file and track are both reused without decoding; a track without frames decodes for the
    frames only. InputError names the video (a detector that finds nothing is the caller's to judge).
    """
    import time

    from vidimit.detectors import detect_video, load_track, save_track
    from vidimit.store import FrameWriter, open_frames
    from vidimit.video import VideoWriter, open_video

    t0 = time.perf_counter()
    cached = job.track_path is not None and job.track_path.is_file()
    track = load_track(job.track_path) if cached else None
    have_frames = job.frames_path is not None and job.frames_path.is_file()
    if track is not None and have_frames and not job.viewer_every and job.preview_path is None:
        try:
            open_frames(job.frames_path, len(track))
            info = open_video(job.path, allow_partial=job.allow_partial).info
            return VideoResult(job.index, Path(job.path), track, time.perf_counter() - t0, info, False, False)
        except InputError:
            pass  # a frame file of another length: rebuilt below
    reader = open_video(job.path, allow_partial=job.allow_partial, resize_to=job.resize_to)
    writer = FrameWriter(job.frames_path) if job.frames_path is not None else None
    preview = None
    try:
        if job.preview_path is not None:
            preview = VideoWriter(job.preview_path, reader.info.fps, job.resize_to or reader.size_wh)
        sink = _FrameSink(writer, job.viewer_every, job.jpeg_quality)
        if track is None:
            track = detect_video(reader, fresh_detector(job.detector), progress=job.progress, preview=preview,
                                 on_frame=sink)
        else:
            for f in reader:
                sink(f)
        if sink.n != len(track):
            raise InputError(f"{job.path}: decoded {sink.n} frames but the track has {len(track)}")
    except BaseException:
        if writer is not None:
            writer.abort()
        if preview is not None:
            preview.abort()
        raise
    if writer is not None:
        writer.close()
    if preview is not None:
        preview.close()
    if not cached and job.track_path is not None:
        save_track(job.track_path, track)
    return VideoResult(job.index, Path(job.path), track, time.perf_counter() - t0, reader.info, reader.truncated,
                       not cached, tuple(sink.jpegs))


def load_experts(paths: Sequence[Path], detector: Any, phi_cfg: Any, tracks_dir: Path | None,
                 progress: bool = True, viewer: Any = None,
                 infos: Sequence[Any] | None = None,
                 resize_to: tuple[int, int] | None = None, frames_dir: Path | None = None,
                 engine: Any = None) -> tuple[list[ExpertVideo], Any]:
    """Detect (or reload RUN/tracks/<stem>.npz), compute phi and store the 80x80 frames of every video.

    Returns the experts and the phi config resolved on the whole dataset (vidimit.phi.resolve_phi_config:
    the anchor is chosen once, and the explorer's OnlinePhi must use the same). A video where the detector
    fails is an InputError that names it. Nothing here reads a truth/ file. infos: the videos'
    `probe_dataset` result, if the caller has it already. Each video is decoded once (detection and the
    80x80 frames share the pass), or not at all when its track and frames are both in the run folder.
    resize_to: (width, height) every frame is rescaled to first (vidimit.video.open_video), for videos at another
    resolution than the env. frames_dir: the run folder whose frame store (vidimit.store) holds the frames (each
    expert's frames80 is then a memory map); None keeps them in a temporary folder removed at exit. engine: how
    the videos are spread (vidimit.parallel.Engine; None: one after the other in this process); the results do
    not depend on it.
    """
    from vidimit.detectors import track_warnings
    from vidimit.parallel import Engine, pmap
    from vidimit.phi import phi_from_track, resolve_phi_config
    from vidimit.store import frames_path, open_frames
    from vidimit.video import probe_dataset

    engine = engine or Engine()
    stems = _stems(paths)
    if frames_dir is None:
        frames_dir = _scratch_dir()
    for tmp in (Path(frames_dir) / "frames").glob(".*"):  # a worker stopped by Ctrl-C leaves its temporary file
        tmp.unlink(missing_ok=True)
    if viewer is not None:  # declare every video first, so the viewer spreads its frame budget evenly over them
        for i, (info, stem) in enumerate(zip(infos or probe_dataset(paths), stems, strict=True)):
            viewer.video_start(i, max(info.n_frames, info.n_frames_announced), name=stem)
    wanted = viewer.video_frames_wanted() if viewer is not None else None
    in_process = engine.ray is None and (engine.workers == 1 or len(paths) == 1)
    jobs = [VideoJob(index=i, path=Path(path), detector=detector, resize_to=resize_to,
                     track_path=tracks_dir / f"{stem}.npz" if tracks_dir is not None else None,
                     frames_path=frames_path(frames_dir, stem), viewer_every=wanted[0] if wanted else 0,
                     jpeg_quality=wanted[1] if wanted else 75, progress=progress and in_process)
            for i, (path, stem) in enumerate(zip(paths, stems, strict=True))]
    results = pmap(detect_one, jobs, engine, desc="videos", unit="video", progress=progress)
    tracks, frames = [], []
    for job, res in zip(jobs, results, strict=True):
        for t, jpeg in res.viewer_frames:
            viewer.video_frame_jpeg(job.index, t, jpeg)
        track = res.track
        f80 = open_frames(job.frames_path)
        if len(f80) != len(track):
            raise InputError(f"{job.path}: decoded {len(f80)} frames but the track has {len(track)}")
        if len(f80) < 3:
            raise InputError(f"{job.path}: only {len(f80)} frames; an expert video needs at least 3")
        for w in track_warnings(track, str(job.path)):  # it never moves, or jumps: say so, once per video
            sys.stderr.write(f"vidimit learn: {w}\n")
        tracks.append(track)
        frames.append(f80)
    phi_cfg = resolve_phi_config(tracks, phi_cfg)
    out = []
    for path, stem, track, f80 in zip(paths, stems, tracks, frames, strict=True):
        try:
            phi = phi_from_track(track, phi_cfg)
        except InputError as e:
            raise InputError(str(e) if str(path) in str(e) else f"{path}: {e}") from None
        out.append(ExpertVideo(path=Path(path), stem=stem, track=track, phi=phi, frames80=f80))
    return out, phi_cfg


def _scratch_dir() -> Path:
    """A temporary folder for the frame store of a caller without a run folder (removed when the process exits)."""
    import atexit
    import shutil
    import tempfile

    d = Path(tempfile.mkdtemp(prefix="vidimit-frames-"))
    atexit.register(shutil.rmtree, d, True)
    return d
