"""Prepared GPU check (issue 13, item 4): a tiny learn + evaluate with --device cuda, then the same on the CPU.

    .venv/bin/python bench/bench_gpu.py [--devices cuda,cpu] [--videos recordings/flapper] [--work /tmp/vidimit-gpu]

Runs, for each device, `vidimit learn VIDEOS --preset tiny --refine-steps 1500 --device D --rerun off` (the
predictor, the dynamics fit, the DQN explorer, the policy and refine's fine-tuning on D) and `vidimit evaluate RUN
--episodes 5 --device D --workers 1`, and prints one row per device: learn's wall time and stage times, where
the CUDA memory peak shows the models really were on the GPU (summary.json's cuda_max_memory_mb), the inferred
actions' agreement with truth/, and the evaluation's mean return. On a machine without CUDA the cuda row says so
and the CPU row still runs. Nothing here is required by the project; run it wherever a GPU is lent.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VIDIMIT = [sys.executable, "-m", "vidimit.cli"]
ENV = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy", "PYGAME_HIDE_SUPPORT_PROMPT": "1"}


def run(cmd: list[str]) -> tuple[subprocess.CompletedProcess, float]:
    print("$", " ".join(map(str, cmd[2:])), flush=True)
    t0 = time.perf_counter()
    r = subprocess.run(list(map(str, cmd)), capture_output=True, text=True, env=ENV)
    return r, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", default="cuda,cpu")
    ap.add_argument("--videos", default=str(ROOT / "recordings" / "flapper"))
    ap.add_argument("--env", default="vidimit/Flapper-v0")
    ap.add_argument("--work", default="/tmp/vidimit-gpu")
    ap.add_argument("--episodes", type=int, default=5)
    args = ap.parse_args()
    import torch

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    cuda = torch.cuda.is_available()
    print(f"torch {torch.__version__}, CUDA available: {cuda}"
          + (f" ({torch.cuda.get_device_name(0)})" if cuda else ""), flush=True)
    rows = {}
    for dev in args.devices.split(","):
        if dev == "cuda" and not cuda:
            rows[dev] = {"skipped": "no CUDA device on this machine"}
            print(f"{dev}: skipped (no CUDA device on this machine)", flush=True)
            continue
        run_dir = work / f"run-{dev}"
        r, wall = run([*VIDIMIT, "learn", args.videos, "--env", args.env, "--out", run_dir, "--force-new",
                       "--preset", "tiny", "--refine-steps", "1500", "--device", dev, "--rerun", "off", "--quiet",
                       "--truth", args.videos, "--seed", "0"])
        if r.returncode != 0:
            rows[dev] = {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"rc {r.returncode}"}
            print(f"{dev}: learn failed: {rows[dev]['error']}", flush=True)
            continue
        s = json.loads((run_dir / "summary.json").read_text())
        stages: dict[str, float] = {}
        for line in (run_dir / "metrics.jsonl").read_text().splitlines():
            row = json.loads(line)
            if row["metric"].endswith("/seconds"):
                stages[row["metric"]] = stages.get(row["metric"], 0.0) + float(row["value"])
        e, ewall = run([*VIDIMIT, "evaluate", run_dir, "--episodes", args.episodes, "--device", dev, "--workers",
                        "1", "--json", "--quiet"])
        ev = json.loads(e.stdout) if e.returncode == 0 else {"error": e.stderr.strip()}
        rows[dev] = {"learn_wall_s": wall, "stage_seconds": stages, "device": s.get("device"),
                     "cuda_max_memory_mb": s.get("cuda_max_memory_mb"), "truth_agreement": s.get("truth_agreement"),
                     "eval_wall_s": ewall, "eval_mean_return": ev.get("mean_return"), "eval_error": ev.get("error")}
        times = ", ".join(f"{k.split('/')[0]} {v:.1f}" for k, v in sorted(stages.items()))
        print(f"{dev}: learn {wall:.0f} s ({times}), CUDA peak {s.get('cuda_max_memory_mb')} MB, agreement "
              f"{s.get('truth_agreement')}, evaluate {ewall:.0f} s, mean return {ev.get('mean_return')}", flush=True)
    print(json.dumps(rows, indent=2, default=float))
    return 0 if all("error" not in r and not r.get("eval_error") for r in rows.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
