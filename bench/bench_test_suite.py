"""Benchmark: `make test` of this checkout, N times in a row, optionally with another checkout's `make test` running
beside it the whole time (issue 12: the suite must pass on a busy machine, and stay under 15 minutes).

    python bench/bench_test_suite.py --runs 2                      # alone (as alone as the machine is)
    python bench/bench_test_suite.py --runs 2 --beside /tmp/clone  # with a second suite running beside it

The second checkout needs its own venv (`make setup` there) so the two share no .venv, .pytest_cache or run
folders; its suite is restarted whenever it ends, until this checkout's runs are done. Prints one row per run
(wall time, pytest's summary line) and the load average at the start; exit code 1 if any run of this checkout
failed.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _summary(out: str) -> str:
    lines = [ln for ln in out.splitlines() if re.search(r"\d+ (passed|failed)", ln)]
    return lines[-1].strip("= ") if lines else out.strip().splitlines()[-1] if out.strip() else "(no output)"


def run_make_test(cwd: Path) -> tuple[int, float, str]:
    t0 = time.monotonic()
    r = subprocess.run(["make", "test"], cwd=cwd, capture_output=True, text=True)
    return r.returncode, time.monotonic() - t0, _summary(r.stdout + r.stderr)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2, help="make test runs of this checkout, one after the other")
    ap.add_argument("--beside", default=None, metavar="DIR", help="another checkout whose make test runs beside")
    args = ap.parse_args()
    stop = threading.Event()
    beside: list[tuple[int, float, str]] = []

    def loop() -> None:
        while not stop.is_set():
            beside.append(run_make_test(Path(args.beside)))

    thread = None
    if args.beside:
        thread = threading.Thread(target=loop, daemon=True)
        thread.start()
        time.sleep(5)  # the neighbour is past its ruff step and into pytest when ours starts
    print(f"machine: {os.cpu_count()} cores, load average at start {os.getloadavg()[0]:.2f}; "
          f"{'with a second make test in ' + args.beside if args.beside else 'alone'}")
    rows = []
    for k in range(args.runs):
        code, seconds, summary = run_make_test(ROOT)
        rows.append((code, seconds, summary))
        print(f"run {k + 1}: {'pass' if code == 0 else 'FAIL'}  {seconds / 60:5.1f} min  {summary}", flush=True)
    stop.set()
    if thread is not None:
        print("the neighbour's runs so far (the last one is waited for):", flush=True)
        thread.join()
        for k, (code, seconds, summary) in enumerate(beside):
            print(f"  beside {k + 1}: {'pass' if code == 0 else 'FAIL'}  {seconds / 60:5.1f} min  {summary}")
    return 0 if all(code == 0 for code, _, _ in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
