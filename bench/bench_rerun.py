"""Benchmark: what rerun logging costs a real `vidimit learn`, and how big the demo's run.rrd gets.

    .venv/bin/python bench/bench_rerun.py [--videos recordings/flapper] [--seed 0] [--preset default]
                                          [--sequential]

Runs the same `vidimit learn` twice in one benchmark run, once with `--rerun off` and once with
`--rerun save`, and prints both wall times, their ratio and the size of RUN/run.rrd. By default the two
runs go side by side (one core each: learn uses one torch thread), so both see the same machine load;
`--sequential` runs them one after the other on a quiet machine instead.
Targets (issue 5): save costs <= 10% of learn's wall time; the demo's run.rrd < 100 MB.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cmd(videos: str, out: Path, seed: int, preset: str, mode: str) -> list[str]:
    return [sys.executable, "-m", "vidimit.cli", "learn", videos, "--out", str(out), "--seed", str(seed),
            "--preset", preset, "--rerun", mode, "--quiet"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default=str(ROOT / "recordings" / "flapper"))
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench-rerun"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--sequential", action="store_true")
    args = ap.parse_args()

    root = Path(args.out)
    runs = {mode: root / mode for mode in ("off", "save")}
    for run in runs.values():
        if run.exists():
            shutil.rmtree(run)
    root.mkdir(parents=True, exist_ok=True)
    walls: dict[str, float] = {}
    procs: dict[str, tuple[subprocess.Popen, float]] = {}
    for mode, run in runs.items():
        cmd = _cmd(args.videos, run, args.seed, args.preset, mode)
        print("$", " ".join(cmd[2:]), flush=True)
        procs[mode] = (subprocess.Popen(cmd, stdout=subprocess.DEVNULL), time.perf_counter())
        if args.sequential:
            rc = procs[mode][0].wait()
            walls[mode] = time.perf_counter() - procs[mode][1]
            if rc != 0:
                print(f"learn --rerun {mode} failed with exit code {rc}")
                return 1
    for mode, (p, t0) in procs.items():
        if mode not in walls:
            rc = p.wait()
            walls[mode] = time.perf_counter() - t0
            if rc != 0:
                print(f"learn --rerun {mode} failed with exit code {rc}")
                return 1
    rrd = runs["save"] / "run.rrd"
    size_mb = rrd.stat().st_size / 1e6 if rrd.is_file() else float("nan")
    no_file = not any(runs["off"].glob("*.rrd"))
    s_off = json.loads((runs["off"] / "summary.json").read_text())
    s_save = json.loads((runs["save"] / "summary.json").read_text())
    overhead = walls["save"] / walls["off"] - 1
    print()
    print(f"| {'--rerun':8} | {'wall s':>8} | {'env steps':>9} | {'run.rrd MB':>10} |")
    print(f"|{'-' * 10}|{'-' * 10}|{'-' * 11}|{'-' * 12}|")
    print(f"| {'off':8} | {walls['off']:8.1f} | {s_off['env_steps']:9d} | {'(none)' if no_file else 'FILE!':>10} |")
    print(f"| {'save':8} | {walls['save']:8.1f} | {s_save['env_steps']:9d} | {size_mb:10.1f} |")
    print(f"\nlogging overhead: {100 * overhead:+.1f}% of learn's wall time (target <= 10%); "
          f"run.rrd {size_mb:.1f} MB (target < 100 MB); mode: {'sequential' if args.sequential else 'side by side'}")
    return 0 if (overhead <= 0.10 and size_mb < 100 and no_file) else 1


if __name__ == "__main__":
    sys.exit(main())
