"""Detector accuracy, speed and memory (issue 3's bars; issue 11's). Prints its figures; copy them to BENCHMARKS.md.

1. `flapper` on recordings/flapper against truth/: found, within 2 px, median error; the same for `auto` (the
   sprites learned by playing the env, detectors/auto.py) and, on recordings/catcher, for Catcher's own detector
   (its flat paddle goes to the shape detector), `auto`, `colour:` and, for comparison, the template detector
   forced onto the paddle sprite (what Catcher's own detector was before).
1b. scenery that looks like the agent: the bird's sprite drawn upright at a fixed place into Flapper episodes that
   start with the bird turned (made here); one-line checks: a video whose agent never moves (one warning line), a
   video without the agent through `vidimit learn` (one error line, exit 2).
2. `template:` given only the PNG sprites of another theme (other palette + noise texture), on videos of the
   recorded episodes re-rendered with that theme (replaying truth/ actions from the same seeds; made here, in a
   temporary folder, never shipped).
3. Speed on one core (this process pinned to one CPU, OpenCV single-threaded): decode-only vs decode + detect of
   the same file, alternated, best of `--repeats`; wall clock and CPU time.
4. Peak memory of `vidimit detect` on a long video (default 108,000 frames = one hour at 30 fps, made by
   concatenating the recordings), measured as the child process's max RSS.

    .venv/bin/python bench/bench_detect.py [--videos 10] [--alt-videos 3] [--repeats 3] [--long-frames 108000]
        [--catcher-videos 10] [--skip-issue11]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REC = ROOT / "recordings" / "flapper"
CATCHER = ROOT / "recordings" / "catcher"
ALT_THEME = dict(sky=(40, 40, 90), cloud=(90, 60, 120), city=(60, 90, 60), bush=(30, 80, 30), pipe=(180, 60, 60),
                 pipe_light=(220, 120, 120), pipe_dark=(100, 30, 30), bird_body=(80, 160, 250),
                 bird_belly=(190, 225, 255), bird_wing=(230, 240, 255), bird_beak=(250, 170, 30),
                 background_texture="noise", texture_strength=0.5)


def accuracy(track, pos):
    err = np.linalg.norm(track.pos_px - pos, axis=1)
    return track.found, err


def report(name, founds, errs):
    f = np.concatenate(founds)
    e = np.concatenate(errs)[f]
    print(f"{name:<34} frames {len(f):6d}  found {f.mean():7.3%}  within 2 px {np.mean(e <= 2):7.3%}  "
          f"median {np.median(e):.3f} px  p99 {np.percentile(e, 99):.3f}  max {e.max():.2f}")


def on_recordings(name, det, videos, rec=REC):
    """`det` on every video against rec/truth/; prints one report line."""
    from vidimit.detectors import detect_video, track_warnings

    founds, errs, warnings = [], [], 0
    for v in videos:
        truth = np.load(rec / "truth" / f"{v.stem}.npz")
        tr = detect_video(v, det, progress=False)
        warnings += len(track_warnings(tr))
        f, e = accuracy(tr, truth["pos_px"])
        founds.append(f)
        errs.append(e)
    report(name, founds, errs)
    if warnings:
        print(f"{'':<34} {warnings} track warning(s)")


def bench_flapper(videos):
    from vidimit.detectors import make_detector

    on_recordings("flapper on recordings/flapper", make_detector("flapper"), videos)


def bench_auto(videos, catcher_videos) -> None:
    """`auto` on both games' recordings, and the other detectors of Catcher's flat paddle, in one run."""
    from vidimit.detectors import make_detector
    from vidimit.detectors.auto import build_auto
    from vidimit.detectors.template import TemplateDetector
    from vidimit.envs.catcher import PADDLE_COLOR, paddle_sprite

    for env_id, vids, rec in (("vidimit/Flapper-v0", videos, REC), ("vidimit/Catcher-v0", catcher_videos, CATCHER)):
        if not vids:
            continue
        t0 = time.perf_counter()
        res = build_auto(env_id, seed=0)
        print(f"auto on {env_id}: built in {time.perf_counter() - t0:.1f} s (seed 0): {len(res.sprites)} sprite(s) "
              f"{[s.shape[:2] for s in res.sprites]}, {type(res.detector).__name__}; {res.info}")
        on_recordings(f"auto on recordings/{rec.name}", res.detector, vids, rec)
    if catcher_videos:
        import cv2

        png = Path(tempfile.mkdtemp(prefix="bench_paddle_")) / "paddle.png"
        cv2.imwrite(str(png), cv2.cvtColor(paddle_sprite(), cv2.COLOR_RGBA2BGRA))
        on_recordings("template:paddle.png on catcher", make_detector(f"template:{png}"), catcher_videos, CATCHER)
        on_recordings("catcher (own: shape) on catcher", make_detector(None, "vidimit/Catcher-v0"), catcher_videos,
                      CATCHER)
        on_recordings("colour:paddle on recordings/catcher", make_detector("colour:{},{},{}".format(*PADDLE_COLOR)),
                      catcher_videos, CATCHER)
        on_recordings("template forced, catcher (before)", TemplateDetector([paddle_sprite()]), catcher_videos,
                      CATCHER)


def bench_scenery(videos, tmp: Path) -> None:
    """The bird's own sprite drawn upright at (180, 300) into each recorded episode, replayed from frame 5 on (the
    bird is turned there, so the still copy matches better than the bird): the default detector must follow the
    bird. Then the one-line checks of issue 11."""
    import vidimit.envs  # noqa: F401
    from vidimit.detectors import detect_video, make_detector, track_warnings
    from vidimit.envs import make_env
    from vidimit.envs.flapper import bird_sprites
    from vidimit.video import VideoWriter

    copy = bird_sprites()[0]
    a = copy[..., 3:4].astype(np.float32) / 255
    det = make_detector("flapper")
    founds, errs = [], []
    for v in videos:
        truth = np.load(REC / "truth" / f"{v.stem}.npz")
        env = make_env("vidimit/Flapper-v0")
        obs, _ = env.reset(seed=int(truth["seed"]))
        frames = [obs]
        for act in truth["actions"]:
            obs, _, term, trunc, _ = env.step(int(act))
            frames.append(obs)
            if term or trunc:
                break
        env.close()
        out = tmp / f"scenery_{v.stem}.mp4"
        with VideoWriter(out, 30, (288, 512)) as w:
            for f in frames[5:]:
                f = f.copy()
                roi = f[300:325, 180:215].astype(np.float32)
                f[300:325, 180:215] = (roi * (1 - a) + copy[..., :3] * a + 0.5).astype(np.uint8)
                w.write(f)
        tr = detect_video(out, det, progress=False)
        f_, e = accuracy(tr, truth["pos_px"][5:len(frames)])
        founds.append(f_)
        errs.append(e)
    report("flapper, a still copy of the bird", founds, errs)
    frozen = tmp / "frozen" / "frozen.mp4"
    frozen.parent.mkdir()
    with VideoWriter(frozen, 30, (288, 512)) as w:
        for _ in range(100):
            w.write(frames[40])
    r = subprocess.run([sys.executable, "-m", "vidimit.cli", "detect", str(frozen), "--out", str(tmp / "fz.npz"),
                        "--quiet"], capture_output=True, text=True)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    print(f"a video whose agent never moves, vidimit detect: exit {r.returncode}, {len(lines)} stderr line(s): "
          f"{lines[0][:150] if lines else ''}...")
    assert not track_warnings(detect_video(REC / f"{videos[0].stem}.mp4", det, progress=False))
    blank = tmp / "blank"
    blank.mkdir()
    with VideoWriter(blank / "sky.mp4", 30, (288, 512)) as w:
        for _ in range(30):
            w.write(np.full((512, 288, 3), (78, 192, 202), np.uint8))
    for cmd in (["detect", str(blank / "sky.mp4"), "--out", str(tmp / "sky.npz")],
                ["learn", str(blank), "--out", str(tmp / "run"), "--preset", "tiny", "--rerun", "off"]):
        r = subprocess.run([sys.executable, "-m", "vidimit.cli", *cmd, "--quiet"], capture_output=True, text=True)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        print(f"a video without the agent, vidimit {cmd[0]}: exit {r.returncode}, {len(lines)} stderr line(s): "
              f"{lines[0] if lines else ''}")


def rerender(video: Path, out: Path, theme) -> np.ndarray:
    """Replay the recorded episode's actions (same seed) with another theme; returns the truth positions."""
    import vidimit.envs  # noqa: F401
    from vidimit.envs import make_env
    from vidimit.video import VideoWriter

    truth = np.load(REC / "truth" / f"{video.stem}.npz")
    env = make_env("vidimit/Flapper-v0", theme=theme)
    obs, info = env.reset(seed=int(truth["seed"]))
    pos = [(info["bird_x"], info["bird_y"])]
    with VideoWriter(out, 30, (obs.shape[1], obs.shape[0])) as w:
        w.write(obs)
        for a in truth["actions"]:
            obs, _, term, trunc, info = env.step(int(a))
            w.write(obs)
            pos.append((info["bird_x"], info["bird_y"]))
            if term or trunc:
                break
    env.close()
    pos = np.array(pos, np.float32)
    assert np.allclose(pos, truth["pos_px"][:len(pos)]), "the replay left the recorded trajectory"
    return pos


def bench_template(videos, tmp: Path):
    import cv2

    from vidimit.detectors import detect_video, make_detector
    from vidimit.envs.flapper import FlapperTheme, bird_sprites

    theme = FlapperTheme(**ALT_THEME)
    pngs = []
    for i, s in enumerate(bird_sprites(theme)):
        pngs.append(tmp / f"alt_bird{i}.png")
        cv2.imwrite(str(pngs[-1]), cv2.cvtColor(s, cv2.COLOR_RGBA2BGRA))
    det = make_detector("template:" + ",".join(map(str, pngs)))
    founds, errs, frames, seconds = [], [], 0, 0.0
    for v in videos:
        out = tmp / f"alt_{v.stem}.mp4"
        pos = rerender(v, out, theme)
        t0 = time.perf_counter()
        tr = detect_video(out, det, progress=False)
        seconds += time.perf_counter() - t0
        frames += len(tr)
        f, e = accuracy(tr, pos)
        founds.append(f)
        errs.append(e)
    report("template (PNGs only) on alt theme", founds, errs)
    print(f"{'':<34} decode + detect {frames / seconds:.0f} fps (wall, whole machine)")
    return tmp / f"alt_{videos[0].stem}.mp4", "template:" + ",".join(map(str, pngs))


def speed(path: Path, spec: str, repeats: int) -> None:
    """Decode-only vs decode + detect of one file, alternated; best of `repeats` each (wall and CPU time)."""
    import cv2

    from vidimit.detectors import detect_video, make_detector
    from vidimit.video import open_video

    cv2.setNumThreads(1)
    det = make_detector(spec)
    detect_video(path, det, progress=False)  # builds the lazily rotated templates once
    best = {"decode": [np.inf, np.inf], "detect": [np.inf, np.inf]}
    n = 0
    for _ in range(repeats):
        for kind in ("decode", "detect"):
            w0, c0 = time.perf_counter(), time.process_time()
            n = sum(1 for _ in open_video(path)) if kind == "decode" else len(detect_video(path, det, progress=False))
            w, c = time.perf_counter() - w0, time.process_time() - c0
            best[kind] = [min(best[kind][0], w), min(best[kind][1], c)]
    dw, dc = n / best["decode"][0], n / best["decode"][1]
    tw, tc = n / best["detect"][0], n / best["detect"][1]
    print(f"{spec.split(',')[0][:34]:<34} {path.name}: decode-only {dw:6.0f} fps wall / {dc:6.0f} CPU;  "
          f"decode+detect {tw:6.0f} wall / {tc:6.0f} CPU;  ratio {tw / dw:.2f} wall, {tc / dc:.2f} CPU;  "
          f"detect {1e6 * (1 / tc - 1 / dc):.0f} us/frame CPU")


def make_long(videos, n_frames: int, out: Path) -> None:
    from vidimit.video import VideoWriter, open_video

    written = 0
    with VideoWriter(out, 30, (288, 512)) as w:
        while written < n_frames:
            for v in videos:
                for f in open_video(v):
                    w.write(f)
                    written += 1
                    if written >= n_frames:
                        return


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=10)
    ap.add_argument("--alt-videos", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--speed-videos", type=int, default=2)
    ap.add_argument("--long-frames", type=int, default=108_000, help="0 skips the memory run")
    ap.add_argument("--long-video", type=Path, default=None,
                    help="reuse this long video (made if missing; kept), instead of a temporary one")
    ap.add_argument("--cpu", type=int, default=0, help="the core this process is pinned to")
    ap.add_argument("--catcher-videos", type=int, default=10)
    ap.add_argument("--scenery-videos", type=int, default=3)
    ap.add_argument("--skip-issue11", action="store_true", help="only issue 3's figures")
    args = ap.parse_args()
    import vidimit  # noqa: F401

    videos = sorted(REC.glob("*.mp4"))[: args.videos]
    if not videos:
        print(f"no recordings in {REC}; run `vidimit record` first")
        return 1
    os.sched_setaffinity(0, {args.cpu})
    print(f"# bench_detect  {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}  {os.uname().nodename}  "
          f"{os.cpu_count()} CPUs (pinned to CPU {args.cpu}), load average {os.getloadavg()[0]:.1f}")
    bench_flapper(videos)
    with tempfile.TemporaryDirectory(prefix="bench_detect_") as td:
        tmp = Path(td)
        if not args.skip_issue11:
            bench_auto(videos, sorted(CATCHER.glob("*.mp4"))[: args.catcher_videos])
            bench_scenery(videos[: args.scenery_videos], tmp)
        alt_video, alt_spec = bench_template(videos[: args.alt_videos], tmp)
        for v in videos[: args.speed_videos]:
            speed(v, "flapper", args.repeats)
        speed(alt_video, alt_spec, args.repeats)
        if args.long_frames:
            long = args.long_video or tmp / "long.mp4"
            t0 = time.perf_counter()
            if not long.is_file():
                make_long(videos, args.long_frames, long)
            print(f"long video: {long} {long.stat().st_size / 1e6:.0f} MB, ready in {time.perf_counter() - t0:.0f} s")
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "vidimit.cli", "detect", str(long), "--out",
                                str(tmp / "long.npz"), "--quiet"], capture_output=True, text=True)
            rss_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
            print(r.stdout.strip())
            if r.returncode != 0:
                print(r.stderr.strip())
            z = np.load(tmp / "long.npz")
            print(f"vidimit detect on {len(z['found'])} frames: exit {r.returncode}, found {z['found'].mean():.3%}, "
                  f"{time.perf_counter() - t0:.0f} s, peak RSS {rss_mb:.0f} MB (child max)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
