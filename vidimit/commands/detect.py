"""`vidimit detect VIDEO|DIR ... --out track.npz`: find the agent in every frame, write its track.

Everything is checked before anything is written: the detector spec and its files, every video
(missing, empty, not a video, truncated, a size or fps that differs within the dataset) and that the
detector found the agent at all. A bad input is one line and exit code 2, and leaves no file behind.
"""

from __future__ import annotations

import argparse


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "detect", help="find the agent in videos; write pos_px/found per frame (.npz)",
        description="Find the agent in every frame of one video (--out is a .npz file) or of several videos / a "
                    "folder (--out is a folder, one <stem>.npz per video). Prints the detection rate and speed.")
    p.add_argument("inputs", nargs="+", metavar="VIDEO|DIR", help="video file(s) or folder(s) of videos")
    p.add_argument("--detector", default=None, metavar="SPEC",
                   help="NAME[:VARIANT] (an env's own detector: flapper, flapper:night, catcher; the default for "
                        "an env that declares its sprites) | env:ID | template:PATH[,PATH...] (sprite PNGs, "
                        "alpha = mask, one per animation frame, or a folder of PNGs) | colour:R,G,B[,TOL] | auto "
                        "(learn the agent's look by playing --env; the default for an env that declares no sprites)")
    p.add_argument("--env", default=None, metavar="ID",
                   help="env whose own detector to use, or that auto plays (default: vidimit/Flapper-v0)")
    p.add_argument("--env-kwargs", nargs="*", default=[], metavar="K=V", help="env constructor arguments (for auto)")
    p.add_argument("--seed", type=int, default=0, help="seed of auto's play (same seed -> same sprites)")
    p.add_argument("--save-templates", default=None, metavar="DIR",
                   help="write the detector's sprites as PNGs (auto: what it learned, and cuts/contact_sheet.png of "
                        "the raw cuts), for a person to look at or to pass back as template:DIR")
    p.add_argument("--out", required=True, metavar="PATH", help="track.npz for one video; a folder for several")
    p.add_argument("--preview", default=None, metavar="PATH",
                   help="also write the video(s) with the detection drawn (a file for one video, else a folder)")
    p.add_argument("--allow-partial", action="store_true",
                   help="accept a truncated video (fewer frames decode than the file announces)")
    p.add_argument("--force", action="store_true", help="write into a non-empty --out folder")
    p.add_argument("--resize", default=None, metavar="WxH|env",
                   help="rescale every frame to W x H (or to the env's render size: 'env') before detection, for "
                        "videos recorded at another resolution; positions are then in those pixels")
    from vidimit.parallel import add_parallel_args

    add_parallel_args(p, "videos are detected")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import shutil
    import sys
    import tempfile
    import time
    from pathlib import Path

    from vidimit.detectors import make_detector, save_track
    from vidimit.errors import InputError
    from vidimit.expert_data import VideoJob, detect_one
    from vidimit.parallel import make_engine, pmap
    from vidimit.video import list_videos, probe_dataset

    engine = make_engine(args.workers, args.ray)
    paths = list_videos(args.inputs)
    probe_dataset(paths, allow_partial=args.allow_partial)  # every video checked before any is detected
    resize = _parse_resize(args.resize, args.env)
    from vidimit.runs import parse_kv

    detector = make_detector(args.detector, args.env, dict(parse_kv(args.env_kwargs)), args.seed)
    if args.save_templates and not getattr(detector, "sprites", None):
        raise InputError(f"--save-templates: detector {detector.name!r} has no sprite templates to save")
    single = len(args.inputs) == 1 and not Path(args.inputs[0]).is_dir()
    out = Path(args.out)
    if single:
        if out.is_dir():
            raise InputError(f"--out {out} is a folder; give a file name for one video, e.g. {out / paths[0].stem}.npz")
        if out.suffix.lower() != ".npz":
            raise InputError(f"--out {out}: a track is an .npz file; e.g. --out {out.with_suffix('.npz')}")
        targets = [out]
    else:
        if out.exists() and not out.is_dir():
            raise InputError(f"--out {out} exists and is not a folder; several videos need a folder")
        if out.is_dir() and any(out.iterdir()) and not args.force:
            raise InputError(f"--out {out} is not empty; choose another folder or pass --force")
        stems = [p.stem for p in paths]
        dup = sorted({s for s in stems if stems.count(s) > 1})
        if dup:
            raise InputError(f"two videos share the name {dup[0]!r}; one track per name, so rename one")
        targets = [out / f"{p.stem}.npz" for p in paths]
    previews: list[Path] = []
    if args.preview:
        pv = Path(args.preview)
        previews = [pv] if single else [pv / f"{p.stem}.mp4" for p in paths]
        if single and pv.suffix.lower() not in (".mp4", ".avi", ".webm", ".mkv"):
            raise InputError(f"--preview {pv}: give a video file name (.mp4, .avi, .webm, .mkv)")

    staging = Path(tempfile.mkdtemp(prefix="vidimit-detect-"))
    in_process = engine.ray is None and (engine.workers == 1 or len(paths) == 1)
    # Every video starts from the detector as built (detect_one), so the tracks do not depend on the engine.
    jobs = [VideoJob(index=i, path=path, detector=detector, resize_to=resize, allow_partial=args.allow_partial,
                     preview_path=staging / f"{i}{previews[i].suffix}" if previews else None,
                     progress=not args.quiet and in_process) for i, path in enumerate(paths)]
    try:
        t_wall = time.perf_counter()
        done = pmap(detect_one, jobs, engine, desc="videos", unit="video", progress=not args.quiet)
        wall = time.perf_counter() - t_wall
        results = []
        for res in done:
            track = res.track
            if not track.found.any():
                raise InputError(f"{res.path}: detector {detector.name!r} found the agent in none of its "
                                 f"{len(track)} frames; pass another --detector (e.g. template:SPRITE.png)")
            results.append((res.path, res, track, res.seconds))
        # all inputs were good: now write
        for (_, res, track, _), target in zip(results, targets, strict=True):
            w, h = resize or (res.info.width, res.info.height)
            save_track(target, track, fps=res.info.fps, width=w, height=h,
                       n_frames_announced=res.info.n_frames_announced, truncated=res.truncated)
        for i, target in enumerate(previews):
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(staging / f"{i}{target.suffix}"), str(target))
    finally:
        shutil.rmtree(staging, ignore_errors=True)

    from vidimit.detectors import track_warnings

    for path, _, track, _ in results:  # a track that cannot be the agent: one line each, the tracks are still written
        for w in track_warnings(track, str(path)):
            sys.stderr.write(f"vidimit detect: {w}\n")
    width = max(len(p.name) for p, *_ in results)
    print(f"{'video':<{width}}  frames  found    fps  (decode + detect, {detector.name})")
    total_f = total_s = total_found = 0
    for path, res, track, seconds in results:
        note = "  (truncated: partial)" if res.truncated else ""
        print(f"{path.name:<{width}}  {len(track):6d}  {track.found_fraction:6.1%}  {len(track) / seconds:5.0f}{note}")
        total_f, total_s, total_found = total_f + len(track), total_s + seconds, total_found + int(track.found.sum())
    if len(results) > 1:
        print(f"{'all':<{width}}  {total_f:6d}  {total_found / total_f:6.1%}  {total_f / total_s:5.0f}")
    if len(results) > 1:  # the per-video rates are each in its own process; this one is what the user waited for
        print(f"wall {wall:.1f} s: {total_f / wall:.0f} frames/s ({engine.describe()})")
    if args.save_templates:
        from vidimit.detectors.auto import save_templates

        saved = save_templates(detector, args.save_templates)
        print(f"wrote {len(saved)} PNG(s) of {detector.name!r}'s templates to {args.save_templates}")
    print(f"wrote {targets[0] if single else out}" + (f" and previews in {args.preview}" if previews else ""))
    return 0


def _parse_resize(spec: str | None, env_id: str | None) -> tuple[int, int] | None:
    """--resize WxH | env -> (width, height), or None."""
    from vidimit.errors import InputError

    if spec is None:
        return None
    if spec == "env":
        from vidimit.explorer import env_render_size

        return env_render_size(env_id or "vidimit/Flapper-v0")
    try:
        w, h = (int(x) for x in spec.lower().split("x"))
    except ValueError:
        raise InputError(f"--resize {spec!r}: give WxH (e.g. 288x512) or 'env'") from None
    if w < 8 or h < 8:
        raise InputError(f"--resize {spec!r}: a frame must be at least 8x8")
    return w, h
