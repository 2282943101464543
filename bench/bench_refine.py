"""Benchmark (issue 10): `vidimit learn` with refine against the clone, the control and BC from the TRUE actions.

    .venv/bin/python bench/bench_refine.py [--videos recordings/flapper] [--env vidimit/Flapper-v0]
        [--seeds 0,1,2] [--episodes 50] [--eval-seed 1000] [--root runs/bench-refine] [--reuse]
        [--json bench/results/refine.json]

Per training seed, in one run:
- `vidimit learn VIDEOS --seed S` with the default settings (refine on): its wall time, its env steps (explore +
  refine), `policy_bc.pt` (the clone) and `policy.pt` (refined);
- the control: the clone fine-tuned on the expert data alone (the same frames and inferred actions, the same
  fine-tuning settings refine uses) for as much wall time as refine spent, with no play;
- BC from the TRUE actions (vidimit.baselines.bc_from_true_actions, same seed);
- all four, and the scripted expert, on the same `--episodes` evaluation episodes from `--eval-seed`.
refined - control is what playing adds; control - clone is what the extra training alone gives.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.baselines import bc_from_true_actions, evaluate_expert, load_frames80
from vidimit.evaluate import evaluate
from vidimit.frames import shift_levels
from vidimit.policy import load_policy, train_policy
from vidimit.refine import RefineConfig
from vidimit.runs import atomic_write_json, load_npz
from vidimit.video import list_videos

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stamp import stamp


def expert_data(run: Path) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """The expert frames and the run's inferred actions / valid masks (what the clone was trained on)."""
    from vidimit.expert_data import _stems as stems

    raw = json.loads((run / "config.json").read_text())
    paths = list_videos([str(v) for v in raw["videos"]])
    frames = [load_frames80(p) for p in paths]
    acts, valid = [], []
    for stem in stems(paths):
        d = load_npz(run / "inferred" / f"{stem}.npz")
        acts.append(d["actions"].astype(np.int64))
        valid.append(d["valid"].astype(bool) & (d["confidence"] >= float(raw.get("min_confidence", 0.0))))
    return frames, acts, valid


def control(clone, frames, acts, valid, seconds: float, rcfg: RefineConfig, seed: int):
    """The clone fine-tuned on the expert data alone, round after round, until `seconds` of training are spent."""
    ft = dataclasses.replace(clone.cfg, epochs=rcfg.epochs, lr=rcfg.lr, val_fraction=0.0, early_stop=False,
                             threads=rcfg.threads)
    pol, used, k = clone, 0.0, 0
    while used < seconds:
        t0 = time.perf_counter()
        pol = train_policy(frames, acts, valid, clone.n_actions, ft, seed=seed * 100 + 50 + k, init=pol)
        used += time.perf_counter() - t0
        k += 1
    return pol, used, k


def row(res) -> dict:
    return {"mean_return": res.mean_return, "std_return": res.std_return, "crashes": int((~res.truncated).sum()),
            "mean_length": res.mean_length, "returns": [float(r) for r in res.returns]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default="recordings/flapper")
    ap.add_argument("--env", default="vidimit/Flapper-v0")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--root", default="runs/bench-refine")
    ap.add_argument("--reuse", action="store_true", help="reuse a finished learn run in ROOT/sS")
    ap.add_argument("--learn-args", nargs="*", default=[], help="extra `vidimit learn` arguments")
    ap.add_argument("--json", default="bench/results/refine.json")
    ap.add_argument("--only", default="clone,refined,control,bc_true",
                    help="which policies to evaluate (a busy machine may not have time for all)")
    ap.add_argument("--skip-expert", action="store_true",
                    help="do not play the scripted expert; use --expert-return (measured by an earlier run)")
    ap.add_argument("--expert-return", type=float, default=None, help="with --skip-expert: the expert's mean return")
    args = ap.parse_args()
    torch.set_num_threads(1)
    seeds = [int(s) for s in args.seeds.split(",")]
    n_actions = None
    expert = None
    if not args.skip_expert:
        expert = evaluate_expert(args.env, {}, episodes=args.episodes, seed=args.eval_seed, progress=False)
        print(f"expert: {expert.mean_return:.2f} on {args.episodes} episodes from seed {args.eval_seed}", flush=True)
    out: dict = {**stamp(), "videos": args.videos, "env": args.env, "episodes": args.episodes,
                 "eval_seed": args.eval_seed, "expert": row(expert) if expert else None, "seeds": {},
                 "command": "python bench/bench_refine.py " + " ".join(sys.argv[1:])}
    for seed in seeds:
        run = Path(args.root) / f"s{seed}"
        t0 = time.perf_counter()
        if not (args.reuse and (run / "summary.json").is_file()):
            cmd = [sys.executable, "-m", "vidimit.cli", "learn", args.videos, "--env", args.env, "--out", str(run),
                   "--seed", str(seed), "--force-new", "--quiet", *args.learn_args]
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                print(r.stderr[-3000:], file=sys.stderr)
                return 1
        learn_wall = time.perf_counter() - t0
        s = json.loads((run / "summary.json").read_text())
        rcfg = RefineConfig(**{k: (tuple(v) if isinstance(v, list) else v)
                               for k, v in json.loads((run / "config.json").read_text()).get("refine", {}).items()})
        clone, _ = load_policy(run / "policy_bc.pt")
        refined, _ = load_policy(run / "policy.pt")
        n_actions = clone.n_actions
        only = args.only.split(",")
        frames, acts, valid = expert_data(run)
        ctrl, ctrl_s, ctrl_rounds, bc, bc_s = None, 0.0, 0, None, 0.0
        if "control" in only:  # fine-tuned as refine fine-tunes: on the expert frames at the env's levels
            level = int(s.get("video_level_offset", 0))
            ctrl, ctrl_s, ctrl_rounds = control(clone, [shift_levels(f, level) for f in frames], acts, valid,
                                                float(s.get("refine_seconds", 0.0)), rcfg, seed)
        if "bc_true" in only:
            t_bc = time.perf_counter()
            bc = bc_from_true_actions([args.videos], n_actions, seed=seed, frames80=frames, env_id=args.env)
            bc_s = time.perf_counter() - t_bc
        res = {}
        for name, pol in (("clone", clone), ("refined", refined), ("control", ctrl), ("bc_true", bc)):
            if name in only:
                res[name] = row(evaluate(pol, args.env, {}, episodes=args.episodes, seed=args.eval_seed,
                                         progress=False))
        out["seeds"][str(seed)] = {
            **res, "learn_wall_seconds": s.get("wall_seconds"), "learn_process_seconds": learn_wall,
            "refine_seconds": s.get("refine_seconds"), "explore_env_steps": s.get("env_steps"),
            "refine_env_steps": s.get("refine_env_steps"),
            "env_steps_total": int(s.get("env_steps", 0)) + int(s.get("refine_env_steps", 0)),
            "refine_best_round": s.get("refine_best_round"), "control_seconds": ctrl_s,
            "control_rounds": ctrl_rounds, "bc_true_seconds": bc_s,
        }
        d = out["seeds"][str(seed)]
        figs = "  ".join(f"{k} {v['mean_return']:.2f} ({v['crashes']} crashes)" for k, v in res.items())
        print(f"seed {seed}: {figs}  learn {d['learn_wall_seconds']:.0f} s (refine {d['refine_seconds']:.0f} s)  "
              f"env steps {d['explore_env_steps']} + {d['refine_env_steps']} = {d['env_steps_total']}", flush=True)
        atomic_write_json(args.json, out)
    ex = expert.mean_return if expert else (args.expert_return or float("nan"))  # (crashes per 50 in brackets)
    out["expert_mean_return"] = ex
    def f(d: dict, k: str) -> str:
        return f"{d[k]['mean_return']:.1f} ({d[k]['crashes']})" if k in d else "-"

    print("\n| seed | clone | control | refined | BC true | refined / expert | learn s | env steps |")
    print("|---|---|---|---|---|---|---|---|")
    for seed, d in out["seeds"].items():
        print(f"| {seed} | {f(d, 'clone')} | {f(d, 'control')} | **{f(d, 'refined')}** | {f(d, 'bc_true')} | "
              f"{d['refined']['mean_return'] / ex:.3f} | {d['learn_wall_seconds']:.0f} | {d['env_steps_total']:,} |")
    gains = [(d["control"]["mean_return"] - d["clone"]["mean_return"],
              d["refined"]["mean_return"] - d["control"]["mean_return"]) for d in out["seeds"].values()
             if "control" in d]
    if gains:
        out["gain_training_mean"] = float(np.mean([g[0] for g in gains]))
        out["gain_playing_mean"] = float(np.mean([g[1] for g in gains]))
        print(f"gain from training alone (control - clone): {out['gain_training_mean']:+.1f}; "
              f"from playing (refined - control): {out['gain_playing_mean']:+.1f} (means over seeds)")
    atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
