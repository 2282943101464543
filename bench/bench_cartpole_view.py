"""Benchmark (next round's planning): would a view around the agent let the paper's 4x80x80 CNN play CartPole?

    PYTHONPATH=tests .venv/bin/python bench/bench_cartpole_view.py [--videos 10] [--steps 500] [--episodes 20]
        [--seed 0] [--window 240] [--json bench/results/cartpole_view.json]

vidimit's clone of gymnasium's CartPole plays 10 of 500 steps, and so does BC from the TRUE actions (BENCHMARKS.md,
Sessions 22-23): at 80x80 the 600x400 frame shows the pole a pixel wide and its tilt under a pixel. This bench
asks whether the input, not the network or the data, is what fails, before anything is built: BC from the TRUE
actions (vidimit.policy.train_policy, the default PolicyConfig, the same seed) on
- "whole": the whole frame through vidimit's one preprocessing (what the clone sees), played by `evaluate`;
- "window": a WINDOW x WINDOW square of the frame around the cart (the bottom fifth below the cart, the rest
  above it, where the pole is), through the same preprocessing, which makes it 3x sharper at 240.
The window is centred on the TRUE cart position (truth/ pos_px in the videos, info["pos_px"] in play): an
oracle for the detected phi that a real view would use, so this is an upper bound of what such a view gives.
Both play the same `--episodes` episodes from seed 10,000 (CartPole's time limit 500).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.baselines import load_frames80
from vidimit.evaluate import evaluate
from vidimit.explorer import make_env, render_rgb
from vidimit.frames import STACK, preprocess
from vidimit.policy import PolicyConfig, TrainedPolicy, train_policy
from vidimit.runs import atomic_write_json
from vidimit.video import list_videos, open_video

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stamp import stamp

ENV_ID = "cartpole_user:Cart-v0"


def window(frame: np.ndarray, centre: np.ndarray, size: int) -> np.ndarray:
    """A size x size view of `frame` around `centre` (x, y px): the bottom fifth below it; outside the frame is
    the frame's corner colour (CartPole's white)."""
    h, w = frame.shape[:2]
    x0, y0 = round(float(centre[0])) - size // 2, round(float(centre[1])) - (4 * size) // 5
    out = np.empty((size, size, 3), np.uint8)
    out[:] = frame[0, 0]
    xs, ys = max(0, x0), max(0, y0)
    xe, ye = min(w, x0 + size), min(h, y0 + size)
    if xe > xs and ye > ys:
        out[ys - y0:ye - y0, xs - x0:xe - x0] = frame[ys:ye, xs:xe]
    return out


def play_window(policy: TrainedPolicy, size: int, episodes: int, seed: int) -> list[int]:
    """Episode lengths of the window policy: each step's view is cut around info["pos_px"] (the oracle)."""
    env = make_env(ENV_ID)
    lengths = []
    for i in range(episodes):
        _, info = env.reset(seed=seed + i)
        g = preprocess(window(render_rgb(env, ENV_ID), info["pos_px"], size))
        stack = np.repeat(g[None], STACK, axis=0)
        n = 0
        while True:
            _, _, term, trunc, info = env.step(policy.act(stack))
            n += 1
            if term or trunc:
                break
            g = preprocess(window(render_rgb(env, ENV_ID), info["pos_px"], size))
            stack = np.concatenate([stack[1:], g[None]])
        lengths.append(n)
    env.close()
    return lengths


def expert_motion(episodes: int, steps: int, seed: int) -> dict[str, float]:
    """How small the expert's cues are (the true state, which only this bench reads): how often it switches its
    push, and how far the pole's tip (125 px long at 600x400) sits from upright and moves per step, in px of the
    full frame (the window shows a third of that, the whole 80x80 frame under a seventh)."""
    import cartpole_user

    env = make_env(ENV_ID)
    switch, tip, move = [], [], []
    for ep in range(episodes):
        _, info = env.reset(seed=seed + ep)
        prev_a, prev_tip = None, None
        for _ in range(steps):
            state = info["state"]
            a, t = cartpole_user.balance(state), 125.0 * float(np.sin(state[2]))
            tip.append(abs(t))
            if prev_a is not None:
                switch.append(a != prev_a)
                move.append(abs(t - prev_tip))
            prev_a, prev_tip = a, t
            _, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
    env.close()
    return {"switch_rate": float(np.mean(switch)), "median_tip_offset_px": float(np.median(tip)),
            "median_tip_move_px": float(np.median(move))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=10)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window", type=int, default=240)
    ap.add_argument("--json", default="bench/results/cartpole_view.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out: dict = {**stamp(), "command": "python bench/bench_cartpole_view.py " + " ".join(sys.argv[1:]),
                 "videos": args.videos, "steps": args.steps, "episodes": args.episodes, "window": args.window}
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "rec"
        r = subprocess.run([sys.executable, "-m", "vidimit.cli", "record", "--env", ENV_ID, "--episodes",
                            str(args.videos), "--seed", str(args.seed), "--max-steps", str(args.steps), "--out",
                            str(rec), "--quiet"], capture_output=True, text=True)
        if r.returncode:
            print(r.stderr[-2000:], file=sys.stderr)
            return 1
        videos = list_videos([str(rec)])
        truth = [np.load(rec / "truth" / f"{v.stem}.npz") for v in videos]
        actions = [t["actions"].astype(np.int64) for t in truth]
        whole = [load_frames80(v) for v in videos]
        views = [np.stack([preprocess(window(f, p, args.window)) for f, p in zip(open_video(v), t["pos_px"],
                                                                                 strict=True)])
                 for v, t in zip(videos, truth, strict=True)]
    print(f"{args.videos} expert videos, {sum(map(len, actions))} steps, push rate "
          f"{np.mean(np.concatenate(actions)):.3f}", flush=True)
    out["expert_motion"] = m = expert_motion(args.videos, args.steps, args.seed)
    print(f"the expert switches its push on {100 * m['switch_rate']:.1f}% of steps; the pole's tip is "
          f"{m['median_tip_offset_px']:.2f} px from upright and moves {m['median_tip_move_px']:.2f} px a step "
          "(medians, px of the 600x400 frame)", flush=True)
    cfg = PolicyConfig()
    for name, frames in (("whole", whole), ("window", views)):
        t0 = time.perf_counter()
        pol = train_policy(frames, actions, None, 2, cfg, seed=args.seed)
        train_s = time.perf_counter() - t0
        if name == "whole":
            lengths = [int(n) for n in evaluate(pol, ENV_ID, {}, episodes=args.episodes, seed=10_000,
                                                progress=False).lengths]
        else:
            lengths = play_window(pol, args.window, args.episodes, 10_000)
        out[name] = {"val_balanced_accuracy": float(pol.stats.best_val_balanced_accuracy),
                     "train_balanced_accuracy": float(pol.stats.train_balanced_accuracy),
                     "mean_length": float(np.mean(lengths)), "to_limit": int(sum(n >= 500 for n in lengths)),
                     "lengths": lengths, "train_seconds": train_s}
        print(f"{name:>6}: held-out bal. acc. {out[name]['val_balanced_accuracy']:.3f}, mean episode length "
              f"{out[name]['mean_length']:.1f} of 500 ({out[name]['to_limit']} of {args.episodes} to the limit), "
              f"trained in {train_s:.0f} s", flush=True)
        atomic_write_json(args.json, out)
    print("\n| view | held-out bal. acc. | mean length of 500 | to the limit |\n|---|---|---|---|")
    for name in ("whole", "window"):
        d = out[name]
        print(f"| {name} | {d['val_balanced_accuracy']:.3f} | {d['mean_length']:.1f} | "
              f"{d['to_limit']}/{args.episodes} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
