"""`vidimit learn` on expert videos recorded at another resolution than the env renders.

recordings/flapper is re-encoded at `--scale` (default 0.75: 216x384 instead of 288x512), as a video found
elsewhere might be. learn sees the size differs but the shape is the same, rescales every frame to the env's
size before detection, and goes on as usual. Figures, beside the same pipeline on the original videos
(bench_learn.py's run, if `--reference RUN` is given): detector found fraction and position error against
truth/ (in the env's pixels), inferred-action agreement with truth/, env steps, and the policy's return over 20
episodes (seeds 1000+). The truth is read only to score; learn never reads it. Writes bench/results/scaled.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from _stamp import stamp  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=0.75)
    ap.add_argument("--recordings", default=str(ROOT / "recordings" / "flapper"))
    ap.add_argument("--work", default=str(ROOT / "runs" / "bench_scaled"), help="work folder (replaced)")
    ap.add_argument("--reference", default=None,
                    help="a learn run on the original videos (with RUN/tracks/) for the table, or 'learn' to make "
                         "one in this bench run with the same settings")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--results", default=str(ROOT / "bench" / "results" / "scaled.json"))
    args = ap.parse_args(argv)

    import cv2

    from vidimit.cli import main as cli
    from vidimit.detectors import load_track
    from vidimit.evaluate import evaluate
    from vidimit.runs import atomic_write_json
    from vidimit.video import VideoWriter, list_videos, open_video

    work = Path(args.work)
    if work.exists():
        shutil.rmtree(work)
    rec = work / "videos"
    (rec / "truth").mkdir(parents=True)
    src = Path(args.recordings)
    t0 = time.time()
    size = None
    for v in list_videos([src]):
        reader = open_video(v)
        w, h = round(reader.info.width * args.scale), round(reader.info.height * args.scale)
        size = (w, h)
        with VideoWriter(rec / v.name, reader.info.fps, (w, h)) as out:
            for f in reader:
                out.write(cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA))
        shutil.copy(src / "truth" / f"{v.stem}.npz", rec / "truth" / f"{v.stem}.npz")
    t_encode = time.time() - t0
    print(f"re-encoded {src} at x{args.scale} ({size[0]}x{size[1]}) in {t_encode:.0f}s", flush=True)

    def learn(videos: Path, out: Path) -> float:
        t0 = time.time()
        rc = cli(["learn", str(videos), "--out", str(out), "--seed", str(args.seed), "--rerun", "off", "--quiet"])
        if rc != 0:
            raise SystemExit(rc)
        return time.time() - t0

    run = work / "run"
    t_learn = learn(rec, run)

    def figures(run_dir: Path, videos: Path) -> dict:
        s = json.loads((run_dir / "summary.json").read_text())
        errs, agree, n = [], 0, 0
        for v in list_videos([videos]):
            truth = np.load(videos / "truth" / f"{v.stem}.npz")
            tr = load_track(run_dir / "tracks" / f"{v.stem}.npz")
            d = np.linalg.norm(tr.pos_px.astype(np.float64) - truth["pos_px"][: len(tr.pos_px)], axis=1)
            errs.append(d[np.isfinite(d)])
            inf = np.load(run_dir / "inferred" / f"{v.stem}.npz")["actions"]
            m = min(len(inf), len(truth["actions"]))
            agree += int(np.sum(inf[:m] == truth["actions"][:m]))
            n += m
        e = np.concatenate(errs)
        ev = evaluate(str(run_dir), episodes=args.episodes, seed=1000, progress=False)
        return {"found": s["detector_found_fraction"], "median_px": float(np.median(e)),
                "within_2px": float(np.mean(e <= 2.0)), "agreement": agree / n, "env_steps": s["env_steps"],
                "return": ev.mean_return, "return_std": ev.std_return}

    rows = {f"x{args.scale} ({size[0]}x{size[1]})": figures(run, rec)}
    t_ref = 0.0
    if args.reference:
        ref = Path(args.reference)
        if args.reference == "learn":
            ref = work / "reference"
            t_ref = learn(src, ref)
        rows["original (288x512)" if args.reference == "learn" else f"original ({ref})"] = figures(ref, src)
    print(f"\n{'videos':28s} {'found':>7s} {'median px':>10s} {'<=2 px':>7s} {'agreement':>10s} {'env steps':>10s} "
          f"{'return':>16s}")
    for name, r in rows.items():
        print(f"{name:28s} {100 * r['found']:6.2f}% {r['median_px']:10.3f} {100 * r['within_2px']:6.2f}% "
              f"{100 * r['agreement']:9.2f}% {r['env_steps']:10d} {r['return']:8.2f} ± {r['return_std']:5.2f}")
    ref_time = f", reference learn {t_ref:.0f}s" if t_ref else ""
    print(f"times: re-encode {t_encode:.0f}s, learn {t_learn:.0f}s{ref_time}")
    atomic_write_json(args.results, {
        "scale": args.scale, "size": size, "rows": rows, "seed": args.seed, "episodes": args.episodes,
        "seconds": {"encode": t_encode, "learn": t_learn, "reference_learn": t_ref},
        **stamp(),
    })
    print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
