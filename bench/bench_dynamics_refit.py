"""Benchmark (session 12): how much the dynamics model's fit depends on its size and initialisation.

    .venv/bin/python bench/bench_dynamics_refit.py RUN --videos recordings/flapper [--hidden 16,64]
        [--seeds 1,2,3] [--json bench/results/dynamics_refit.json]

A finished `vidimit learn` run holds the explorer's replay buffer (RUN/checkpoint/replay.npz) and the expert's
tracks. This refits f from scratch on that buffer (the run's action history, its sampling priorities) for each
hidden size and seed, infers the expert's actions through each f as learn does, and prints the agreement with
the videos' truth/ (which learn never reads) and the fraction of expert steps f is unsure of (margin under 1),
beside the run's own f (warm-started through learn's cycles).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.dynamics import load_dynamics, train_dynamics, with_known_history
from vidimit.expert_data import load_experts
from vidimit.inference import agreement, infer_all
from vidimit.learn import config_from_dict, low_confidence_fraction
from vidimit.replay import ReplayBuffer
from vidimit.runs import atomic_write_json

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stamp import stamp


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a finished `vidimit learn` run folder")
    ap.add_argument("--videos", required=True, help="the run's videos (with truth/ beside them)")
    ap.add_argument("--hidden", default="16,64")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--json", default="bench/results/dynamics_refit.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    run, videos = Path(args.run), Path(args.videos)
    cfg = config_from_dict(json.loads((run / "config.json").read_text()))
    paths = sorted(videos.glob("*.mp4"))
    experts, _ = load_experts(paths, None, cfg.phi, run / "tracks", progress=False, frames_dir=run)
    truth = [np.load(videos / "truth" / f"{p.stem}.npz")["actions"] for p in paths]
    names = tuple(experts[0].phi.names)
    own = load_dynamics(run / "dynamics.pt", names=names)
    buf = ReplayBuffer.load(run / "checkpoint" / "replay.npz", cfg.replay)
    tr, p = with_known_history(buf.as_transitions(), own.history, buf.probabilities())
    n_actions = int(own.n_actions)

    def judge(f: Any) -> dict[str, float]:
        inf, _ = infer_all([e.phi for e in experts], f, cfg.inference)
        a = np.concatenate([i.actions for i in inf])
        t = np.concatenate([tt[: len(i.actions)] for i, tt in zip(inf, truth, strict=True)])
        return {"agreement": agreement(a, t), "unsure": low_confidence_fraction(inf),
                "val_std_rmse": float(f.val_std_rmse)}

    rows = [{"f": "the run's own", "hidden": int(own.net[0].out_features), "seed": None, **judge(own)}]
    for h in [int(x) for x in args.hidden.split(",")]:
        for s in [int(x) for x in args.seeds.split(",")]:
            dc = dataclasses.replace(cfg.dynamics, hidden=h, history=own.history)
            f = train_dynamics(tr, dc, s, names=names, n_actions=n_actions, sample_p=p)
            rows.append({"f": "refit", "hidden": h, "seed": s, **judge(f)})
            print(f"hidden {h:>3} seed {s}: agreement {100 * rows[-1]['agreement']:.2f}%, unsure "
                  f"{100 * rows[-1]['unsure']:.2f}%", flush=True)
    print(f"\n{run} ({len(tr)} transitions, f's action history {own.history})")
    print("| f | hidden | seed | agreement with truth/ | unsure steps (margin < 1) | held-out error (standardised) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['f']} | {r['hidden']} | {'-' if r['seed'] is None else r['seed']} | {100 * r['agreement']:.2f}% "
              f"| {100 * r['unsure']:.2f}% | {r['val_std_rmse']:.3f} |")
    atomic_write_json(args.json, {**stamp(), "run": str(run), "videos": str(videos), "rows": rows,
                                  "command": "python bench/bench_dynamics_refit.py " + " ".join(sys.argv[1:])})
    return 0


if __name__ == "__main__":
    sys.exit(main())
