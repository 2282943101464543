"""Benchmark: the full default `vidimit learn` on recordings/flapper, scored against the truth it never saw.

    .venv/bin/python bench/bench_learn.py [--videos recordings/flapper] [--out runs/bench-learn] [--seed 0]
                                          [--preset default] [--steps N] [--eval-episodes 20] [--detector SPEC]

Runs the real CLI (`vidimit learn DIR --out RUN --rerun off`), then prints: inferred-action agreement with
truth/ (overall, per video, on flap and no-flap steps), env steps, cycles, wall time, the predictor's
validation error, and, with --eval-episodes N > 0, the policy's play (`vidimit evaluate RUN --json`).
Targets (issue 4): agreement >= 99.5%, <= 50,000 env steps, <= 10 min on 2 CPU cores.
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
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench-learn"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--detector", default=None, metavar="SPEC", help="passed to learn (default: the env's own)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--eval-episodes", type=int, default=0, help="also evaluate the policy (0: skip)")
    args = ap.parse_args()

    out = Path(args.out)
    if out.exists():
        if not (out / "config.json").is_file():
            sys.exit(f"{out} exists and is not a run folder; choose another --out")
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "vidimit.cli", "learn", args.videos, "--out", str(out), "--seed", str(args.seed),
           "--preset", args.preset, "--rerun", "off"] + (["--detector", args.detector] if args.detector else [])
    if args.steps:
        cmd += ["--steps", str(args.steps)]
    print("$", " ".join(cmd[2:]), flush=True)
    t0 = time.perf_counter()
    r = subprocess.run(cmd)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        print(f"learn failed with exit code {r.returncode}")
        return 1
    s = json.loads((out / "summary.json").read_text())

    truth_dir = Path(args.videos) / "truth"
    rows, eq, n, flap_ok, flap_n, nof_ok, nof_n = [], 0, 0, 0, 0, 0, 0
    for truth in sorted(truth_dir.glob("*.npz")):
        inf_path = out / "inferred" / truth.name
        if not inf_path.is_file():
            continue
        t = np.load(truth)["actions"]
        a = np.load(inf_path)["actions"]
        ok = a == t
        eq, n = eq + int(ok.sum()), n + len(t)
        flap_ok, flap_n = flap_ok + int(ok[t == 1].sum()), flap_n + int((t == 1).sum())
        nof_ok, nof_n = nof_ok + int(ok[t == 0].sum()), nof_n + int((t == 0).sum())
        rows.append((truth.stem, float(ok.mean()), np.nonzero(~ok)[0][:8].tolist()))

    print("\n== bench_learn ==")
    print(f"{'video':<18} {'agreement':>9}  first disagreements")
    for stem, agr, where in rows:
        print(f"{stem:<18} {100 * agr:8.2f}%  {where}")
    print(f"inferred-action agreement : {100 * eq / max(n, 1):.2f}% of {n} steps (target >= 99.5%)")
    print(f"  on flap steps           : {100 * flap_ok / max(flap_n, 1):.2f}% of {flap_n}")
    print(f"  on no-flap steps        : {100 * nof_ok / max(nof_n, 1):.2f}% of {nof_n}")
    print(f"env steps                 : {s['env_steps']} in {s['cycles']} cycles"
          f"{' (converged)' if s.get('converged') else ''} (target <= 50,000)")
    print(f"wall time                 : {wall:.0f} s for the whole command ({s['wall_seconds']:.0f} s inside learn;"
          " target <= 600 s on 2 cores)")
    print(f"predictor val error       : {s['predictor_val_error_px']:.2f} px "
          f"(constant velocity {s['predictor_val_error_const_vel_px']:.2f} px)")
    print(f"inferred flap rate        : {100 * s['inferred_flap_rate']:.2f}% (truth {100 * flap_n / max(n, 1):.2f}%)")
    metrics = {}
    for line in (out / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row["metric"].endswith("/seconds"):
            metrics[row["metric"]] = metrics.get(row["metric"], 0.0) + row["value"]
    print("time per stage            : " + ", ".join(f"{k.split('/')[0]} {v:.0f} s" for k, v in metrics.items()
                                                     if k != "cycle/seconds"))
    if args.eval_episodes > 0:
        e = subprocess.run([sys.executable, "-m", "vidimit.cli", "evaluate", str(out), "--episodes",
                            str(args.eval_episodes), "--json", "--quiet"], capture_output=True, text=True)
        if e.returncode == 0:
            res = json.loads(e.stdout)
            print(f"policy play ({res['episodes']} episodes): mean return {res['mean_return']:.2f} "
                  f"+- {res['std_return']:.2f}, mean length {res['mean_length']:.0f}"
                  + (f", mean score {res['mean_score']:.2f}" if res.get("mean_score") is not None else ""))
        else:
            print("evaluate failed:", e.stderr.strip().splitlines()[-1:] or e.returncode)
    return 0


if __name__ == "__main__":
    sys.exit(main())
