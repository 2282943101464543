"""Benchmark: the policy at the env's grey levels (learn's `match_levels`) against the same net as it was.

    .venv/bin/python bench/bench_levels.py [--videos recordings/flapper] [--env vidimit/Flapper-v0] [--seeds 0,1,2]
        [--episodes 50] [--eval-seed 1000] [--json bench/results/levels.json]

The mp4 of `vidimit record` renders a game's scene a few grey levels darker than the env does
(vidimit.frames.level_offset: Flapper and Catcher 2, CartPole 3), so a net trained on the videos meets every env
frame offset. Per training seed this trains BC from the TRUE actions once (vidimit.baselines.bc_from_true_actions,
statistically the clone where inference is exact) and plays the one net twice on the same episodes: as trained
(`match_levels=False`) and with its input mean moved by the offset (vidimit.policy.at_env_levels, what learn's
clone and `bc_from_true_actions(env_id=...)` now do). The same weights on both sides: the difference is the
correction alone, not a training draw.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.baselines import bc_from_true_actions, load_frames80
from vidimit.envs import make_env
from vidimit.evaluate import evaluate
from vidimit.explorer import env_level_offset
from vidimit.policy import TrainedPolicy, at_env_levels
from vidimit.refine import paired_z
from vidimit.runs import atomic_write_json
from vidimit.video import list_videos

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stamp import stamp


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default="recordings/flapper")
    ap.add_argument("--env", default="vidimit/Flapper-v0")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--json", default="bench/results/levels.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    videos = list_videos([args.videos])
    frames = [load_frames80(v) for v in videos]
    env = make_env(args.env)
    n_actions = int(env.action_space.n)
    env.close()
    out: dict = {**stamp(), "command": "python bench/bench_levels.py " + " ".join(sys.argv[1:]), "env": args.env,
                 "videos": args.videos, "episodes": args.episodes, "eval_seed": args.eval_seed, "seeds": {}}
    for seed in (int(s) for s in args.seeds.split(",")):
        offset = env_level_offset(frames, args.env, seed=seed)  # what bc_from_true_actions(env_id=) measures
        t0 = time.perf_counter()
        raw = bc_from_true_actions([args.videos], n_actions, seed=seed, frames80=frames, env_id=args.env,
                                   match_levels=False)
        train_s = time.perf_counter() - t0
        matched = at_env_levels(TrainedPolicy(copy.deepcopy(raw.model), raw.bias, raw.cfg, raw.stats), offset)
        row: dict = {"offset": offset, "train_seconds": train_s}
        for name, pol in (("as_trained", raw), ("at_env_levels", matched)):
            r = evaluate(pol, args.env, {}, episodes=args.episodes, seed=args.eval_seed, progress=False)
            row[name] = {"mean_return": r.mean_return, "std_return": r.std_return,
                         "failed": int((~r.truncated).sum()), "returns": [float(x) for x in r.returns]}
        d = np.array(row["at_env_levels"]["returns"]) - np.array(row["as_trained"]["returns"])
        row["paired_diff"] = float(d.mean())
        row["paired_z"] = paired_z(row["at_env_levels"]["returns"], row["as_trained"]["returns"])
        out["seeds"][str(seed)] = row
        print(f"seed {seed}: offset {offset:+d}; as trained {row['as_trained']['mean_return']:.2f} "
              f"({row['as_trained']['failed']} failed), at the env's levels {row['at_env_levels']['mean_return']:.2f} "
              f"({row['at_env_levels']['failed']} failed); paired {row['paired_diff']:+.2f} (z {row['paired_z']:+.2f})",
              flush=True)
        atomic_write_json(args.json, out)
    print(f"\n{args.env}, BC from the true actions, {args.episodes} episodes from {args.eval_seed} (failed: brackets)")
    print("| seed | offset | as trained | at the env's levels | paired difference (z) |\n|---|---|---|---|---|")
    for seed, r in out["seeds"].items():
        print(f"| {seed} | {r['offset']:+d} | {r['as_trained']['mean_return']:.2f} ({r['as_trained']['failed']}) | "
              f"{r['at_env_levels']['mean_return']:.2f} ({r['at_env_levels']['failed']}) | "
              f"{r['paired_diff']:+.2f} ({r['paired_z']:+.2f}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
