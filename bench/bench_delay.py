"""Benchmark (session 22): the action history chosen with and without the actions' gain, on three games.

    .venv/bin/python bench/bench_delay.py [--games cartpole,flapper,catcher] [--seed 0] [--out runs/bench-delay]

For each game: `vidimit record` expert videos, then `vidimit learn --preset tiny --refine-steps 0` twice on the
same videos and seed: once as shipped (`select_history` with the gain over an f that sees no action) and once
with `--set dynamics__history_gain=False` (the held-out error's ratio alone, as before session 22). Prints, per
game and rule, the history line learn printed, the H chosen, and the inferred actions' agreement with truth/.

- cartpole: gymnasium's CartPole (tests/cartpole_user.py: a pure one-step delay, the push moves the cart by
  under half a pixel a step), 4 videos of 300 steps, `--detector template:` a black 51x31 cart PNG the bench
  writes (auto cannot cut the cart: see the closing note of session 22);
- flapper: vidimit's Flapper, 2 videos of 200 steps, tiny learn with --steps 1500 (no lag: H must stay 0);
- catcher: vidimit's Catcher, 2 videos of 400 steps (a two-step press: H = 1 under either rule).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GAMES = {
    "cartpole": {"env": "cartpole_user:Cart-v0", "episodes": 4, "max_steps": 300, "learn": []},
    "flapper": {"env": "vidimit/Flapper-v0", "episodes": 2, "max_steps": 200, "learn": ["--steps", "1500"]},
    "catcher": {"env": "vidimit/Catcher-v0", "episodes": 2, "max_steps": 400, "learn": []},
}


def _cli(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-W", "ignore", "-m", "vidimit.cli", *args], capture_output=True,
                          text=True, env=env)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--games", default=",".join(GAMES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench-delay"))
    args = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": f"{ROOT / 'tests'}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "SDL_VIDEODRIVER": "dummy", "PYGAME_HIDE_SUPPORT_PROMPT": "1", "PYTHONWARNINGS": "ignore"}
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    rows = []
    for game in args.games.split(","):
        g = GAMES[game]
        rec = out / game / "rec"
        r = _cli(["record", "--env", g["env"], "--episodes", str(g["episodes"]), "--seed", str(args.seed),
                  "--max-steps", str(g["max_steps"]), "--out", str(rec), "--quiet"], env)
        if r.returncode != 0:
            print(r.stderr)
            return 1
        extra = list(g["learn"])
        if game == "cartpole":
            import cv2

            png = out / game / "cart.png"
            sprite = np.zeros((31, 51, 4), np.uint8)
            sprite[..., 3] = 255
            cv2.imwrite(str(png), sprite)
            extra += ["--detector", f"template:{png}"]
        for rule, sets in (("gain", []), ("ratio only", ["--set", "dynamics__history_gain=False"])):
            run = out / game / ("run_gain" if rule == "gain" else "run_ratio")
            cmd = ["learn", str(rec), "--env", g["env"], "--preset", "tiny", "--refine-steps", "0", "--out", str(run),
                   "--seed", str(args.seed), "--rerun", "off", "--quiet", "--truth", str(rec / "truth"), *extra, *sets]
            print("$ vidimit", " ".join(cmd), flush=True)
            r = _cli(cmd, env)
            if r.returncode != 0:
                print(r.stderr[-3000:])
                return 1
            line = next((ln for ln in r.stderr.splitlines() if "previous action" in ln), "?")
            agree = json.loads((run / "summary.json").read_text())["truth_agreement"]  # learn --truth: after learning
            h = re.search(r"f sees (\d+) previous", line)
            errs = line.split("standardised: ", 1)[-1].rstrip(")")
            rows.append((game, rule, int(h.group(1)) if h else -1, agree, errs))
            print(f"  {line}", flush=True)
    print("\n== bench_delay ==")
    print(f"{'game':<9} {'rule':<11} {'H':>2} {'inferred = truth':>17}  held-out errors")
    for game, rule, h, acc, errs in rows:
        print(f"{game:<9} {rule:<11} {h:>2} {acc:>16.2%}  {errs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
