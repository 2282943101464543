"""Benchmark: refine of a finished run's clone in one process against its play on N worker processes, same run.

    .venv/bin/python bench/bench_refine_workers.py RUN [--workers 2] [--seed 0] [--json OUT.json]

RUN is a finished `vidimit learn` run (its policy_bc.pt, predictor, dynamics and inferred actions: refine's
inputs, as learn's refine_clone reads them). Refine runs twice with the run's own settings, first in this process,
then with its play and selection episodes on `--workers` processes (`refine_policy(engine=..., env_maker=...)`),
and prints each one's seconds (all, fine-tuning, play), the ratio, and whether the two refined policies and their
candidates' rows are the same (they must be: the result does not depend on where episodes play).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _stamp import stamp
from refine_proto import run_inputs

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.explorer import make_env
from vidimit.parallel import make_engine
from vidimit.policy import load_policy
from vidimit.refine import EnvMaker, refine_policy


def _state(policy) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in policy.model.state_dict().items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=None, help="refine's seed (default: the run's)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    run = Path(args.run)
    cfg, frames, acts, valid, sig = run_inputs(run)
    clone, _ = load_policy(run / "policy_bc.pt")
    seed = cfg.seed if args.seed is None else args.seed
    maker = EnvMaker(cfg.env_id, tuple(sorted(dict(cfg.env_kwargs).items())))
    engine = make_engine(args.workers)
    out: dict = {"run": str(run), "seed": seed, "workers": args.workers, **stamp()}
    results = {}
    for where, eng in (("in process", None), (engine.describe(), engine)):
        t0 = time.perf_counter()
        res = refine_policy(clone, make_env(cfg.env_id, cfg.env_kwargs), frames, acts, valid, cfg.refine, seed,
                            signals=sig, progress=False, engine=eng, env_maker=maker if eng else None)
        secs = time.perf_counter() - t0
        results[where] = res
        out[where] = {"seconds": secs, "train_seconds": res.train_seconds, "play_seconds": res.play_seconds,
                      "env_steps": res.env_steps, "best_round": res.best_round, "played_in": res.played_in}
        print(f"{where:22s} {secs:7.1f} s (fine-tuning {res.train_seconds:6.1f}, play {res.play_seconds:6.1f}), "
              f"{res.env_steps:,} env steps, kept round {res.best_round}", flush=True)
    a, b = results["in process"], results[engine.describe()]
    same_rows = [{k: v for k, v in r.items() if k != "est_reward"} for r in a.rounds] == \
        [{k: v for k, v in r.items() if k != "est_reward"} for r in b.rounds]
    same_est = [r["est_reward"] for r in a.rounds] == [r["est_reward"] for r in b.rounds]
    same_nets = all(all(np.array_equal(x[k], y[k]) for k in x)
                    for x, y in ((_state(p), _state(q)) for p, q in zip(a.candidates, b.candidates, strict=True)))
    ratio = out["in process"]["seconds"] / out[engine.describe()]["seconds"]
    play_ratio = a.play_seconds / max(b.play_seconds, 1e-9)
    out.update(same_rows=same_rows, same_est_reward=same_est, same_nets=same_nets, speedup=ratio,
               play_speedup=play_ratio)
    print(f"speed-up {ratio:.2f}x (play {play_ratio:.2f}x); the same rows: {same_rows}, estimated rewards: "
          f"{same_est}, candidate nets: {same_nets}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0 if same_rows and same_nets and same_est else 1


if __name__ == "__main__":
    raise SystemExit(main())
