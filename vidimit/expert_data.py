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
    """One expert video. frames80: [T+1, 80, 80] uint8 (vidimit.frames.preprocess); phi: T+1 steps."""

    path: Path
    stem: str
    track: Any
    phi: Any
    frames80: np.ndarray


def _stems(paths: Sequence[Path]) -> list[str]:
    """Unique file stems (a clash gets the index appended): the names of tracks/ and inferred/ files."""
    seen: dict[str, int] = {}
    out = []
    for i, p in enumerate(paths):
        s = p.stem
        out.append(s if s not in seen else f"{s}-{i}")
        seen[s] = i
    return out


class _ExpertFrames:
    """Collects one video's 80x80 frames (and hands each full frame to the viewer) as it is decoded."""

    def __init__(self, video_idx: int, viewer: Any):
        from vidimit.frames import preprocess

        self.video_idx, self.viewer, self._preprocess = video_idx, viewer, preprocess
        self.frames80: list[np.ndarray] = []

    def __call__(self, frame_rgb: np.ndarray) -> None:
        if self.viewer is not None:
            self.viewer.video_frame(self.video_idx, len(self.frames80), frame_rgb)
        self.frames80.append(self._preprocess(frame_rgb))


def load_experts(paths: Sequence[Path], detector: Any, phi_cfg: Any, tracks_dir: Path | None,
                 progress: bool = True, viewer: Any = None,
                 infos: Sequence[Any] | None = None,
                 resize_to: tuple[int, int] | None = None) -> tuple[list[ExpertVideo], Any]:
    """Detect (or reload RUN/tracks/<stem>.npz), compute phi and read the 80x80 frames of every video.

    Returns the experts and the phi config resolved on the whole dataset (vidimit.phi.resolve_phi_config:
    the anchor is chosen once, and the explorer's OnlinePhi must use the same). A video where the detector
    fails is an InputError that names it. Nothing here reads a truth/ file. infos: the videos'
    `probe_dataset` result, if the caller has it already. Each video is decoded once (detection and the
    80x80 frames share the pass), or once for its frames when its track is reloaded. resize_to: (width, height)
    every frame is rescaled to first (vidimit.video.open_video), for videos at another resolution than the env.
    """
    from tqdm import tqdm

    from vidimit.detectors import detect_video, load_track, save_track, track_warnings
    from vidimit.phi import phi_from_track, resolve_phi_config
    from vidimit.video import open_video, probe_dataset

    stems = _stems(paths)
    if viewer is not None:  # declare every video first, so the viewer spreads its frame budget evenly over them
        for i, (info, stem) in enumerate(zip(infos or probe_dataset(paths), stems, strict=True)):
            viewer.video_start(i, max(info.n_frames, info.n_frames_announced), name=stem)
    tracks, frames = [], []
    for i, (path, stem) in enumerate(tqdm(list(zip(paths, stems, strict=True)), desc="videos", unit="video",
                                          disable=not progress, leave=False)):
        cached = tracks_dir / f"{stem}.npz" if tracks_dir is not None else None
        sink = _ExpertFrames(i, viewer)
        if cached is not None and cached.is_file():
            track = load_track(cached)
            for f in open_video(path, resize_to=resize_to):
                sink(f)
        else:
            track = detect_video(open_video(path, resize_to=resize_to), detector, progress=progress, on_frame=sink)
            if cached is not None:
                save_track(cached, track)
        f80 = sink.frames80
        if len(f80) != len(track):
            raise InputError(f"{path}: decoded {len(f80)} frames but the track has {len(track)}")
        if len(f80) < 3:
            raise InputError(f"{path}: only {len(f80)} frames; an expert video needs at least 3")
        for w in track_warnings(track, str(path)):  # it never moves, or jumps: say so, once per video
            sys.stderr.write(f"vidimit learn: {w}\n")
        tracks.append(track)
        frames.append(np.stack(f80))
    phi_cfg = resolve_phi_config(tracks, phi_cfg)
    out = []
    for path, stem, track, f80 in zip(paths, stems, tracks, frames, strict=True):
        try:
            phi = phi_from_track(track, phi_cfg)
        except InputError as e:
            raise InputError(str(e) if str(path) in str(e) else f"{path}: {e}") from None
        out.append(ExpertVideo(path=Path(path), stem=stem, track=track, phi=phi, frames80=f80))
    return out, phi_cfg
