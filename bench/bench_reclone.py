"""Benchmark: re-train a finished `vidimit learn` run's clone from the run's own inferred actions with policy
overrides, and play it on the evaluation episodes.

    .venv/bin/python bench/bench_reclone.py RUN [--set K=V ...] [--episodes 50] [--eval-seed 1000] [--json OUT]

It calls `train_policy` as learn does (the run's frames, inferred actions and valid masks, the run's policy
settings and seed), so without --set it reproduces the run's `policy_bc.pt` on the same machine; with --set
(PolicyConfig fields, e.g. epochs=40) it measures what a training change does to THAT clone, without re-running
detection, exploration and inference. Prints one JSON line: return, crashes, training balanced accuracy, seconds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.evaluate import evaluate
from vidimit.learn import apply_settings, config_from_dict, open_env
from vidimit.policy import train_policy
from vidimit.runs import atomic_write_json

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_refine import expert_data


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--set", dest="sets", nargs="*", default=[], metavar="K=V", help="PolicyConfig overrides")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    run = Path(args.run)
    cfg = config_from_dict(json.loads((run / "config.json").read_text()))
    cfg = apply_settings(cfg, [f"policy__{kv}" for kv in args.sets])
    frames, acts, valid = expert_data(run)
    env, n_actions, _ = open_env(cfg)  # learn's own env check, with the run's env_kwargs
    env.close()
    t0 = time.perf_counter()
    pol = train_policy(frames, acts, valid, n_actions, cfg.policy, cfg.seed)
    train_s = time.perf_counter() - t0
    ev = evaluate(pol, cfg.env_id, cfg.env_kwargs, episodes=args.episodes, seed=args.eval_seed, progress=False)
    out = {"run": str(run), "set": args.sets, "seed": cfg.seed, "train_seconds": round(train_s, 1),
           "mean_return": float(ev.mean_return), "terminated": int((~ev.truncated).sum()),
           "train_balanced_accuracy": pol.stats.train_balanced_accuracy, "episodes": args.episodes,
           "eval_seed": args.eval_seed, "returns": [float(x) for x in ev.returns],
           "command": "python bench/bench_reclone.py " + " ".join(sys.argv[1:])}
    print(json.dumps({k: v for k, v in out.items() if k != "returns"}), flush=True)
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
