"""Benchmark: would learn gain from training two clones (two training seeds, one per core) and keeping the one
that refine's own selection episodes rank higher? Measures, on finished `vidimit learn` runs:

    .venv/bin/python bench/bench_two_clones.py RUN [RUN ...] [--workers 2] [--truth 200] [--json OUT]

For each run: clone A is the run's `policy_bc.pt`; clone B is trained as learn trains A (the run's frames,
inferred actions and valid masks, its policy settings) with the second member seed of the run's seed
(`policy.member_seed(seed, 1)`). Both play refine's 20 selection episodes (the signal learn may use: episode
length), issue 10's 50 evaluation episodes from seed 1000, and `--truth` fresh episodes from seed 2000 (the env's
return, which only the bench reads). "pick" is the clone with the longer selection mean (A on a tie). Prints a
table and one JSON line per run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.evaluate import evaluate
from vidimit.learn import config_from_dict
from vidimit.parallel import make_engine
from vidimit.policy import load_policy, member_seed, train_policy
from vidimit.refine import selection_seeds
from vidimit.runs import atomic_write_json

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_refine import expert_data


def _play(pol, cfg, episodes: int, seed: int, max_steps: int | None, engine) -> dict:
    ev = evaluate(pol, cfg.env_id, cfg.env_kwargs, episodes=episodes, seed=seed, max_steps=max_steps,
                  progress=False, engine=engine)
    return {"mean_return": float(ev.mean_return), "mean_length": float(np.mean(ev.lengths)),
            "terminated": int((~ev.truncated).sum()), "episodes": episodes, "seed": seed,
            "returns": [float(x) for x in ev.returns], "lengths": [int(x) for x in ev.lengths]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--truth", type=int, default=200, help="fresh episodes from seed 2000 (0: none)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    engine = make_engine(args.workers)
    results = []
    for run in map(Path, args.runs):
        cfg = config_from_dict(json.loads((run / "config.json").read_text()))
        sel = selection_seeds(cfg.refine, cfg.seed)
        assert sel == list(range(sel[0], sel[0] + len(sel)))
        limit = cfg.refine.max_episode_steps
        a, _ = load_policy(run / "policy_bc.pt")
        frames, acts, valid = expert_data(run)
        t0 = time.perf_counter()
        b = train_policy(frames, acts, valid, a.n_actions, cfg.policy, member_seed(cfg.seed, 1))
        train_s = time.perf_counter() - t0
        row = {"run": str(run), "seed": cfg.seed, "seed_b": member_seed(cfg.seed, 1), "train_b_seconds": train_s}
        for name, pol in (("A", a), ("B", b)):
            row[name] = {"selection": _play(pol, cfg, len(sel), sel[0], limit, engine),
                         "eval50": _play(pol, cfg, 50, 1000, None, engine)}
            if args.truth:
                row[name]["truth"] = _play(pol, cfg, args.truth, 2000, None, engine)
        row["pick"] = "B" if row["B"]["selection"]["mean_length"] > row["A"]["selection"]["mean_length"] else "A"
        results.append(row)
        print(json.dumps({k: v for k, v in row.items() if k not in ("A", "B")} | {
            n: {part: {k: v for k, v in d.items() if k not in ("returns", "lengths")} for part, d in row[n].items()}
            for n in ("A", "B")}), flush=True)
    print("\n| run seed | A sel. length (fails) | B sel. length (fails) | pick | A 50 from 1000 | B 50 from 1000 |"
          " A truth | B truth |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        def f(n, part, r=r):
            d = r[n].get(part)
            return "-" if d is None else f"{d['mean_return']:.2f} ({d['terminated']})"
        print(f"| {r['seed']} | {r['A']['selection']['mean_length']:.1f} ({r['A']['selection']['terminated']}) | "
              f"{r['B']['selection']['mean_length']:.1f} ({r['B']['selection']['terminated']}) | {r['pick']} | "
              f"{f('A', 'eval50')} | {f('B', 'eval50')} | {f('A', 'truth')} | {f('B', 'truth')} |")
    if args.json:
        atomic_write_json(args.json, {"command": "python bench/bench_two_clones.py " + " ".join(sys.argv[1:]),
                                      "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
