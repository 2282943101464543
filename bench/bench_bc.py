"""Benchmark: behaviour cloning from the TRUE actions vs the scripted expert, by playing.

    .venv/bin/python bench/bench_bc.py [--videos recordings/flapper] [--episodes 20] [--eval-seed 1000]
                                       [--seeds 0] [--run RUN] [--save DIR] [--json OUT.json]

Prints the expert's mean return on the evaluation seeds, the BC-from-true-actions policy's mean return
(the reference the learned policy must reach 95% of), their ratio, the flap rates (labels, the calibrated
policy on its training frames, in play), and the training / evaluation times. With several --seeds it
trains one policy per seed (the spread over training seeds is part of the answer). With --run it also
plays RUN/policy.pt (a `vidimit learn` run) on the same seeds and reports it against both.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.baselines import bc_from_true_actions, evaluate_expert, load_frames80
from vidimit.evaluate import evaluate
from vidimit.policy import PolicyConfig, save_policy
from vidimit.runs import atomic_write_json, parse_kv
from vidimit.video import list_videos


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default="recordings/flapper")
    ap.add_argument("--env", default="vidimit/Flapper-v0")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--seeds", default="0", help="training seeds, comma-separated")
    ap.add_argument("--cfg", nargs="*", default=[], metavar="K=V", help="PolicyConfig overrides")
    ap.add_argument("--run", default=None, help="also evaluate this vidimit learn run folder")
    ap.add_argument("--save", default=None, help="folder to save the BC-true policies in")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    args = ap.parse_args()
    torch.set_num_threads(1)

    cfg = PolicyConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in parse_kv(args.cfg).items()})
    videos = list_videos([args.videos])
    t0 = time.perf_counter()
    frames80 = [load_frames80(v) for v in videos]
    t_load = time.perf_counter() - t0
    print(f"{len(videos)} videos, {sum(len(f) - 1 for f in frames80)} steps, decoded in {t_load:.1f} s", flush=True)

    expert = evaluate_expert(args.env, {}, episodes=args.episodes, seed=args.eval_seed, progress=False)
    out: dict = {
        "videos": [str(v) for v in videos], "episodes": args.episodes, "eval_seed": args.eval_seed,
        "config": dataclasses.asdict(cfg), "expert": expert.to_dict(), "bc_true": [],
    }
    print(f"expert           return {expert.mean_return:7.2f} ± {expert.std_return:6.2f}  "
          f"length {expert.mean_length:6.1f}  flap rate in play {expert.action_rates[1]:.4f}", flush=True)

    from vidimit.envs import make_env

    env = make_env(args.env)
    n_actions = int(env.action_space.n)
    env.close()
    bc_returns = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        t1 = time.perf_counter()
        pol = bc_from_true_actions([args.videos], n_actions, cfg, seed=seed, frames80=frames80, env_id=args.env)
        t_train = time.perf_counter() - t1
        res = evaluate(pol, args.env, {}, episodes=args.episodes, seed=args.eval_seed, max_steps=None, progress=False)
        st = pol.stats
        row = {
            "seed": seed, "train_seconds": round(t_train, 1), "eval_seconds": round(res.seconds, 1),
            "mean_return": res.mean_return, "std_return": res.std_return, "mean_length": res.mean_length,
            "mean_score": res.mean_score, "pct_of_expert": 100 * res.mean_return / expert.mean_return,
            "label_flap_rate": st.label_rates[1], "predicted_flap_rate_train": st.predicted_rates[1],
            "play_flap_rate": res.action_rates[1], "val_balanced_accuracy": st.best_val_balanced_accuracy,
            "best_step": st.best_step, "steps": st.steps, "returns": res.to_dict()["returns"],
        }
        out["bc_true"].append(row)
        bc_returns.append(res.mean_return)
        print(f"bc-true seed {seed:<3d} return {res.mean_return:7.2f} ± {res.std_return:6.2f}  "
              f"length {res.mean_length:6.1f}  = {row['pct_of_expert']:5.1f}% of expert  "
              f"flap: labels {st.label_rates[1]:.4f} train-pred {st.predicted_rates[1]:.4f} "
              f"play {res.action_rates[1]:.4f}  val bal.acc {st.best_val_balanced_accuracy:.3f}  "
              f"train {t_train:.1f} s, eval {res.seconds:.1f} s", flush=True)
        if args.save:
            save_policy(Path(args.save) / f"bc_true_s{seed}.pt", pol, {"env_id": args.env, "env_kwargs": {},
                                                                         "baseline": "bc_true", "seed": seed})
    mean_bc = float(np.mean(bc_returns))
    out["bc_true_mean_return"] = mean_bc
    out["bc_true_pct_of_expert"] = 100 * mean_bc / expert.mean_return
    if len(bc_returns) > 1:
        print(f"bc-true over {len(bc_returns)} seeds: {mean_bc:.2f} (min {min(bc_returns):.2f}, "
              f"max {max(bc_returns):.2f}) = {out['bc_true_pct_of_expert']:.1f}% of expert")

    if args.run:
        res = evaluate(args.run, args.env, {}, episodes=args.episodes, seed=args.eval_seed, max_steps=None,
                       progress=False)
        out["run"] = {**res.to_dict(), "path": args.run, "pct_of_expert": 100 * res.mean_return / expert.mean_return,
                      "pct_of_bc_true": 100 * res.mean_return / mean_bc if mean_bc else float("nan")}
        print(f"run {args.run}: return {res.mean_return:.2f} ± {res.std_return:.2f} = "
              f"{out['run']['pct_of_bc_true']:.1f}% of bc-true, {out['run']['pct_of_expert']:.1f}% of expert, "
              f"flap rate in play {res.action_rates[1]:.4f}")
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
