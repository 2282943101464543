"""Benchmark (issue 10): does an offset on one action's logit change what BC from the TRUE actions plays?

    .venv/bin/python bench/bench_bias.py [--videos recordings/flapper] [--env vidimit/Flapper-v0] [--seeds 0,1]
        [--offsets 0,-0.6,-0.3,0.3,0.6] [--action 1] [--episodes 50] [--eval-seed 1000]
        [--json bench/results/bias.json]

The issue's first table found that raising an early clone's flap logit by 0.6 lifted it from 104.6 to 113.0 on 50
episodes, which made a bias search look like a cheap refine candidate (no training, only selection episodes).
Today's clones calibrate their bias to the labels' action rates (PolicyConfig.calibrate) and train 40 epochs on
shifted frames. Per training seed this trains BC from the true actions (vidimit.baselines.bc_from_true_actions,
statistically the clone: inference is 100% on recordings/flapper) and plays it with `--action`'s logit moved by
each offset, on the same episodes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.baselines import bc_from_true_actions, load_frames80
from vidimit.evaluate import evaluate
from vidimit.policy import TrainedPolicy
from vidimit.runs import atomic_write_json
from vidimit.video import list_videos

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stamp import stamp


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default="recordings/flapper")
    ap.add_argument("--env", default="vidimit/Flapper-v0")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--offsets", default="0,-0.6,-0.3,0.3,0.6")
    ap.add_argument("--action", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--json", default="bench/results/bias.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    offsets = [float(x) for x in args.offsets.split(",")]
    videos = list_videos([args.videos])
    frames = [load_frames80(p) for p in videos]
    out: dict = {**stamp(), "command": "python bench/bench_bias.py " + " ".join(sys.argv[1:]), "env": args.env,
                 "videos": args.videos, "episodes": args.episodes, "eval_seed": args.eval_seed,
                 "action": args.action, "seeds": {}}
    for seed in (int(s) for s in args.seeds.split(",")):
        t0 = time.perf_counter()
        n_actions = int(max(int(np.load(v.parent / "truth" / f"{v.stem}.npz")["actions"].max()) for v in videos)) + 1
        bc = bc_from_true_actions([args.videos], n_actions, seed=seed, frames80=frames, env_id=args.env)
        print(f"seed {seed}: trained in {time.perf_counter() - t0:.0f} s, calibrated bias {bc.bias.round(3)}",
              flush=True)
        rows = {}
        for d in offsets:
            shift = np.zeros(bc.n_actions, np.float32)
            shift[args.action] = d
            r = evaluate(TrainedPolicy(bc.model, bc.bias + shift, bc.cfg, bc.stats), args.env, {},
                         episodes=args.episodes, seed=args.eval_seed, progress=False)
            rows[f"{d:+.2f}"] = {"mean_return": r.mean_return, "failed": int((~r.truncated).sum())}
            print(f"  offset {d:+.2f}: {r.mean_return:.2f} ({rows[f'{d:+.2f}']['failed']} failed of "
                  f"{args.episodes})", flush=True)
        out["seeds"][str(seed)] = rows
        atomic_write_json(args.json, out)
    keys = [f"{d:+.2f}" for d in offsets]
    print("\n| seed | " + " | ".join(f"offset {k}" for k in keys) + " |")
    print("|---|" + "---|" * len(keys))
    for seed, rows in out["seeds"].items():
        print(f"| {seed} | " + " | ".join(f"{rows[k]['mean_return']:.2f} ({rows[k]['failed']})" for k in keys) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
