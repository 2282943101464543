"""Prototype (issue 10): refine an existing run's clone with RefineConfig overrides, play it on 50 episodes
beside the clone and the control (the clone fine-tuned on the expert data alone for refine's wall time).

    .venv/bin/python bench/refine_proto.py runs/demo --tag fsi0 --clone --control
    .venv/bin/python bench/refine_proto.py runs/demo --tag dagger0 --set method=dagger explore=0.0 env_steps=200000

RUN/policy.pt must be the clone (a run made with --refine-steps 0, or RUN/policy_bc.pt copied over it).
Writes runs/proto/TAG.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import vidimit  # noqa: F401
from vidimit.baselines import load_frames80
from vidimit.evaluate import evaluate
from vidimit.explorer import make_env
from vidimit.policy import load_policy, train_policy
from vidimit.refine import RefineConfig, Signals, refine_policy
from vidimit.runs import parse_kv


def run_inputs(run: Path, with_dynamics: bool = True):
    from vidimit.detectors import make_detector
    from vidimit.dynamics import load_dynamics
    from vidimit.expert_data import _stems
    from vidimit.learn import config_from_dict
    from vidimit.phi import OnlinePhi
    from vidimit.predictor import load_predictor
    from vidimit.runs import load_npz

    raw = json.loads((run / "config.json").read_text())
    videos = [Path(v) for v in raw["videos"]]
    from vidimit.video import list_videos

    paths = list_videos([str(v) for v in videos])
    cfg = config_from_dict(raw)
    names = tuple(cfg.phi.names)
    frames = [load_frames80(p) for p in paths]
    acts, valid = [], []
    for stem in _stems(paths):
        d = load_npz(run / "inferred" / f"{stem}.npz")
        acts.append(d["actions"].astype(np.int64))
        valid.append(d["valid"].astype(bool) & (d["confidence"] >= cfg.min_confidence))
    sig = Signals(make_detector(cfg.detector, cfg.env_id), OnlinePhi(cfg.phi),
                  load_predictor(run / "predictor.pt", names=names), names, cfg.reward,
                  load_dynamics(run / "dynamics.pt", names=names) if with_dynamics else None)
    return cfg, frames, acts, valid, sig


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--tag", default="x")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--control", action="store_true")
    ap.add_argument("--clone", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    run = Path(args.run)
    cfg, frames, acts, valid, sig = run_inputs(run)
    clone, _ = load_policy(run / "policy.pt")
    rcfg = RefineConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in parse_kv(args.set).items()})
    env = make_env(cfg.env_id, cfg.env_kwargs)
    out = {"tag": args.tag, "config": dataclasses.asdict(rcfg), "seed": args.seed}
    if args.clone:
        c = evaluate(clone, cfg.env_id, cfg.env_kwargs, episodes=args.episodes, seed=1000, progress=False)
        out["clone"] = {"mean": c.mean_return, "crashes": int((~c.truncated).sum())}
        print(f"clone: {c.mean_return:.2f} crashes {int((~c.truncated).sum())}", flush=True)

    def log(m, s, v):
        if not m.startswith("refine_policy"):
            print(f"  {m} @{s}: {v:.3f}", flush=True)

    t0 = time.perf_counter()
    res = refine_policy(clone, env, frames, acts, valid, rcfg, seed=args.seed, signals=sig, log=log, progress=False)
    secs = time.perf_counter() - t0
    print(f"refine: {secs:.0f} s (train {res.train_seconds:.0f}, play {res.play_seconds:.0f}), "
          f"{res.env_steps} env steps, best round {res.best_round}", flush=True)
    out.update(seconds=secs, env_steps=res.env_steps, best_round=res.best_round, rows=res.rounds)
    r = evaluate(res.policy, cfg.env_id, cfg.env_kwargs, episodes=args.episodes, seed=1000, progress=False)
    out["refined"] = {"mean": r.mean_return, "crashes": int((~r.truncated).sum())}
    print(f"refined: {r.mean_return:.2f} crashes {int((~r.truncated).sum())}", flush=True)
    if args.control:
        # the clone trained on the expert data alone for the same extra wall time
        ft = dataclasses.replace(clone.cfg, epochs=rcfg.epochs, lr=rcfg.lr, val_fraction=0.0, early_stop=False)
        pol, t_used, k = clone, 0.0, 0
        while t_used < secs:
            tt = time.perf_counter()
            pol = train_policy(frames, acts, valid, clone.n_actions, ft, seed=args.seed * 100 + 50 + k, init=pol)
            t_used += time.perf_counter() - tt
            k += 1
        c = evaluate(pol, cfg.env_id, cfg.env_kwargs, episodes=args.episodes, seed=1000, progress=False)
        out["control"] = {"mean": c.mean_return, "crashes": int((~c.truncated).sum()), "rounds": k,
                          "seconds": t_used}
        print(f"control ({k} x {rcfg.epochs} epochs, {t_used:.0f} s): {c.mean_return:.2f} "
              f"crashes {int((~c.truncated).sum())}", flush=True)
    p = Path("runs/proto") / f"{args.tag}.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
