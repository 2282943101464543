"""Benchmark (issue 11, item 7): the shipped expert videos re-encoded with every frame shown twice, through learn.

    .venv/bin/python bench/bench_stride.py [--videos recordings/flapper] [--env vidimit/Flapper-v0] [--repeat 2]
                                           [--seed 0] [--eval-episodes 20] [--out runs/bench-stride]

Writes each video of --videos with every frame --repeat times (mp4v, same fps) into OUT/videos, runs the default
`vidimit learn` on them (which must find the stride itself), and prints the line learn chose the stride with,
the inferred-action agreement with the original truth/ (target >= 99.5%) and, with --eval-episodes, the
policy's play. The videos' own truth is the original recording's: one action per env step.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default=str(ROOT / "recordings" / "flapper"))
    ap.add_argument("--env", default="vidimit/Flapper-v0")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench-stride"))
    args = ap.parse_args()

    from vidimit.video import VideoWriter, list_videos, open_video

    out = Path(args.out)
    vids = out / "videos"
    if out.exists():
        shutil.rmtree(out)
    vids.mkdir(parents=True)
    for v in list_videos([args.videos]):
        reader = open_video(v)
        info = reader.info
        with VideoWriter(vids / v.name, info.fps * args.repeat, (info.width, info.height)) as wr:
            for f in reader:
                for _ in range(args.repeat):
                    wr.write(f)
    run = out / "run"
    cmd = [sys.executable, "-m", "vidimit.cli", "learn", str(vids), "--env", args.env, "--out", str(run), "--seed",
           str(args.seed), "--rerun", "off", "--quiet"]
    print("$", " ".join(cmd[2:]), flush=True)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    sys.stdout.write(r.stdout)
    lines = [ln for ln in r.stderr.splitlines() if "frame stride" in ln]
    print("\n== bench_stride ==")
    print("learn said:", lines[0] if lines else "(no stride line)")
    if r.returncode != 0:
        print(r.stderr[-2000:])
        return 1
    eq = n = 0
    for truth in sorted((Path(args.videos) / "truth").glob("*.npz")):
        t = np.load(truth)["actions"]
        a = np.load(run / "inferred" / truth.name)["actions"]
        if a.shape != t.shape:
            print(f"{truth.stem}: {len(a)} inferred actions for {len(t)} env steps")
            return 1
        eq, n = eq + int((a == t).sum()), n + len(t)
    print(f"inferred-action agreement : {100 * eq / n:.2f}% of {n} env steps (target >= 99.5%)")
    print(f"wall time                 : {wall:.0f} s")
    if args.eval_episodes:
        e = subprocess.run([sys.executable, "-m", "vidimit.cli", "evaluate", str(run), "--episodes",
                            str(args.eval_episodes), "--json", "--quiet"], capture_output=True, text=True)
        if e.returncode == 0:
            res = json.loads(e.stdout)
            print(f"policy play ({res['episodes']} episodes): mean return {res['mean_return']:.2f} "
                  f"+- {res['std_return']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
