"""Position detectors behind one small protocol (`base.Detector`), chosen by a spec string.

Specs:
    NAME[:VARIANT]               an env's own detector, by its short name (flapper, flapper:night, catcher): the
                                 template detector on the sprites the env declares (detectors/env.py)
    env:ID                       the same for any env id that declares its sprites (module:ID too)
    template:PATH[,PATH...]      sprite image(s), alpha = mask, one per animation frame (or a folder of PNGs);
                                 one-colour sprites go to the shape detector (detectors/shape.py)
    colour:R,G,B[,TOL]           the blob of pixels of that colour (detectors/shape.py)
    auto                         learn the agent's look by playing the env (detectors/auto.py)

No spec means the env's own detector for an env that declares its sprites, else `auto`.

`detect_video` streams a video through a detector into a `vidimit.types.Track`; `save_track` /
`load_track` are its file format (what `vidimit detect --out` writes).
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.detectors.base import NOT_FOUND, Detection, Detector, pygame_rotated_size
from vidimit.detectors.motion import track_warnings
from vidimit.errors import InputError
from vidimit.types import Track

__all__ = [
    "NOT_FOUND",
    "SPEC_HELP",
    "Detection",
    "Detector",
    "detect_video",
    "load_track",
    "make_detector",
    "pygame_rotated_size",
    "save_track",
    "track_warnings",
]

PRIME_FRAMES = 48  # frames a video shows a detector's model of what moves before detection starts (detect_video)
SPEC_HELP = ("NAME[:VARIANT] (an env's own, e.g. flapper, flapper:night, catcher) | env:ID | template:PATH[,PATH...] "
             "| colour:R,G,B[,TOL] | auto")


def make_detector(spec: str | None, env_id: str | None = None, env_kwargs: Mapping[str, Any] | None = None,
                  seed: int = 0) -> Detector:
    """Build a detector from its spec. No spec means the env's own (env_id None: vidimit's default env), or `auto`
    for an env that declares no sprites. `auto` plays the env (with `env_kwargs`, seeded by `seed`) to learn what
    its agent looks like (detectors/auto.py)."""
    from vidimit.detectors.env import declared_sprites, make_env_detector
    from vidimit.envs import DEFAULT_ENV_ID, ENV_ALIASES, resolve_env_id

    if spec is None or not str(spec).strip() or str(spec).strip().lower() == "auto":
        env_id = resolve_env_id(env_id or DEFAULT_ENV_ID)
        if (spec is None or not str(spec).strip()) and declared_sprites(env_id) is not None:
            short = {v: k for k, v in ENV_ALIASES.items()}.get(env_id)
            return make_env_detector(env_id, name=short)
        from vidimit.detectors.auto import build_auto

        return build_auto(env_id, dict(env_kwargs or {}), seed).detector
    spec = str(spec).strip()
    kind, _, arg = spec.partition(":")
    kind = kind.strip().lower()
    if kind in ENV_ALIASES and declared_sprites(ENV_ALIASES[kind]) is not None:
        return make_env_detector(ENV_ALIASES[kind], arg.strip(), name=spec)
    if kind == "env" and arg.strip():
        return make_env_detector(arg.strip())
    if kind == "template":
        from vidimit.detectors.template import make_template_detector

        return make_template_detector(arg)
    if kind in ("colour", "color"):
        from vidimit.detectors.shape import make_colour_detector

        return make_colour_detector(arg)
    raise InputError(f"bad detector spec {spec!r}: expected {SPEC_HELP}")


def detect_video(path_or_reader: str | os.PathLike[str] | object, detector: Detector, progress: bool = True,
                 preview: object | None = None, on_frame: Callable[[np.ndarray], None] | None = None) -> Track:
    """Run `detector` over every frame of a video (streamed; memory does not grow with its length).

    path_or_reader: a path, or a `vidimit.video.VideoReader` (open it with allow_partial=True to accept a
    truncated file). preview: an open `vidimit.video.VideoWriter` that receives each frame with the
    detection drawn on it, or None. on_frame: called with every RGB frame, so a caller that needs the frames
    too (learn keeps their 80x80 versions) does not decode the video a second time.
    """
    from vidimit.video import VideoReader, open_video

    reader = path_or_reader if isinstance(path_or_reader, VideoReader) else open_video(path_or_reader)
    n_hint = max(reader.info.n_frames_announced, 0)
    rows: list[tuple[float, float, float, float, float, int, float]] = []  # plain floats: cheap per frame
    nan = float("nan")
    detector.reset()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_hint or None, desc=f"detect {Path(reader.path).name}", unit="frame", leave=False,
                   mininterval=0.5, disable=None)  # None: no bar when stderr is not a terminal
    prime = getattr(detector, "prime", None)
    frames: Iterator[np.ndarray] = iter(reader)
    if prime is not None:  # a detector with a motion prior sees the first frames before it detects in them
        head = list(itertools.islice(frames, PRIME_FRAMES))
        prime(head)
        frames = itertools.chain(head, frames)
    try:
        for frame in frames:
            d = detector.detect(frame)
            if on_frame is not None:
                on_frame(frame)
            if d.found:
                rows.append((d.x, d.y, d.x_tl, d.y_tl, d.angle_deg, d.sprite, d.score))
            else:
                rows.append((nan, nan, nan, nan, 0.0, -1, 0.0))
            if preview is not None:
                preview.write(draw_detection(frame, d))  # type: ignore[attr-defined]
            if bar is not None and len(rows) % 256 == 0:
                bar.update(256)
    finally:
        if bar is not None:
            bar.close()
    a = np.array(rows, np.float64).reshape(-1, 7)
    found = np.isfinite(a[:, 0])
    pos, tl = a[:, 0:2].astype(np.float32), a[:, 2:4].astype(np.float32)
    has_tl = bool(found.any()) and bool(np.isfinite(tl[found]).all())
    return Track(pos_px=pos, found=found, angle_deg=a[:, 4].astype(np.float32), sprite=a[:, 5].astype(np.int16),
                 score=a[:, 6].astype(np.float32), source=str(reader.path), detector=getattr(detector, "name", ""),
                 pos_tl_px=tl if has_tl else None)


def draw_detection(frame_rgb: np.ndarray, d: Detection) -> np.ndarray:
    """A copy of the frame with the detection drawn: a cross at the centre, the matched angle as a line."""
    import cv2

    out = frame_rgb.copy()
    if not d.found:
        cv2.putText(out, "not found", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 0, 0), 1, cv2.LINE_AA)
        return out
    x, y = round(d.x), round(d.y)
    cv2.drawMarker(out, (x, y), (255, 0, 255), cv2.MARKER_CROSS, 12, 1)
    a = np.radians(d.angle_deg)
    cv2.line(out, (x, y), (round(d.x + 16 * np.cos(a)), round(d.y - 16 * np.sin(a))), (255, 0, 255), 1)
    if np.isfinite(d.x_tl):
        cv2.circle(out, (round(d.x_tl), round(d.y_tl)), 2, (0, 255, 255), -1)
    return out


def save_track(path: str | os.PathLike[str], track: Track, **extra: np.ndarray | float | int | str) -> None:
    """Write a track as .npz (atomic): pos_px [T,2] float32 (NaN where not found), found, angle_deg, sprite,
    score, pos_tl_px (when the detector knows it), source, detector, plus any `extra` arrays/values."""
    from vidimit.runs import atomic_save_npz

    arrays: dict[str, np.ndarray] = {
        "pos_px": track.pos_px.astype(np.float32), "found": track.found, "angle_deg": track.angle_deg,
        "sprite": track.sprite, "score": track.score, "source": np.array(track.source),
        "detector": np.array(track.detector),
    }
    if track.pos_tl_px is not None:
        arrays["pos_tl_px"] = track.pos_tl_px.astype(np.float32)
    for k, v in extra.items():
        arrays[k] = np.asarray(v)
    atomic_save_npz(path, **arrays)


def load_track(path: str | os.PathLike[str]) -> Track:
    """Read a track written by `save_track` (InputError for a missing, corrupt or incomplete file)."""
    from vidimit.runs import load_npz

    z = load_npz(path, required=("pos_px", "found"))
    T = len(z["found"])
    try:
        return Track(pos_px=z["pos_px"].astype(np.float32), found=z["found"].astype(bool),
                     angle_deg=z.get("angle_deg", np.zeros(T, np.float32)).astype(np.float32),
                     sprite=z.get("sprite", np.full(T, -1, np.int16)).astype(np.int16),
                     score=z.get("score", z["found"].astype(np.float32)).astype(np.float32),
                     source=str(z.get("source", "")), detector=str(z.get("detector", "")),
                     pos_tl_px=z["pos_tl_px"].astype(np.float32) if "pos_tl_px" in z else None)
    except ValueError as e:
        raise InputError(f"{path}: not a valid track ({e})") from None
