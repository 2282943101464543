"""Flapper speed (env steps/s on one core) and the scripted expert's survival over 100 seeds.

    .venv/bin/python bench/bench_env.py              # both parts (~1-2 min on a free core)
    .venv/bin/python bench/bench_env.py --part env   # speed only (~20 s)
    .venv/bin/python bench/bench_env.py --part expert --seeds 100

Targets (issue 2): >= 4000 steps/s with a full 288x512 RGB frame every step; >= 2500 steps/s for the
policy-observation path (render + grayscale + 80x80 + stack of 4); expert survives >= 99 of 100 episodes.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import gymnasium as gym
import numpy as np

import vidimit.envs  # noqa: F401
from vidimit.envs import FLAPPER_ID
from vidimit.envs.experts import FlapperExpert
from vidimit.frames import FrameStacker


def _keep_alive(info: dict) -> int:
    """A near-free stand-in policy, so the timing is the env's and not an expert's."""
    return int(info["bird_y"] + info["bird_vy"] > 250)


def bench_steps(env: gym.Env, n_steps: int, stack: bool) -> float:
    stacker = FrameStacker()
    obs, info = env.reset(seed=0)
    if stack:
        stacker.reset(obs)
    t0 = time.perf_counter()
    for _ in range(n_steps):
        obs, _, term, trunc, info = env.step(_keep_alive(info))
        if stack:
            stacker.push(obs)
        if term or trunc:
            obs, info = env.reset()
            if stack:
                stacker.reset(obs)
    return n_steps / (time.perf_counter() - t0)


def bench_speed(n_steps: int, repeats: int) -> None:
    cv2.setNumThreads(1)
    rows = []
    for label, make in (("unwrapped FlapperEnv", lambda: gym.make(FLAPPER_ID, render_mode="rgb_array").unwrapped),
                        ("gymnasium.make (TimeLimit etc.)", lambda: gym.make(FLAPPER_ID, render_mode="rgb_array"))):
        for stack in (False, True):
            env = make()
            best = max(bench_steps(env, n_steps, stack) for _ in range(repeats))
            rows.append((label, "render + gray80 + stack4" if stack else "render RGB 288x512", best))
    print(f"\n{'env':<34} {'per step':<26} {'steps/s (best of ' + str(repeats) + ')':>22}")
    for label, what, sps in rows:
        print(f"{label:<34} {what:<26} {sps:>22,.0f}")
    # where the time goes, per call (best of `repeats`)
    import timeit

    from vidimit.frames import preprocess

    env = gym.make(FLAPPER_ID, render_mode="rgb_array").unwrapped
    frame, _ = env.reset(seed=0)
    stacker = FrameStacker()
    stacker.reset(frame)
    parts = {
        "FlapperEnv._compose (full frame)": env._compose,
        "  of which the scene (no bird)": env._compose_scene,
        "vidimit.frames.preprocess": lambda: preprocess(frame),
        "  of which cv2.cvtColor RGB2GRAY": lambda: cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY),
        "FrameStacker.push (preprocess + stack)": lambda: stacker.push(frame),
    }
    print(f"\n{'call':<40} {'us/call':>8}")
    for name, fn in parts.items():
        us = 1e6 * min(timeit.repeat(fn, number=1000, repeat=repeats)) / 1000
        print(f"{name:<40} {us:>8.1f}")


def bench_expert(n_seeds: int, steps: int) -> None:
    from tqdm import tqdm

    env = gym.make(FLAPPER_ID)
    expert, rule = FlapperExpert(), FlapperExpert(lookahead_steps=0)
    survived, returns, flaps, overrides, n, t_expert = 0, [], 0, 0, 0, 0.0
    crashed = []
    for seed in tqdm(range(n_seeds), desc="expert", unit="episode"):
        obs, info = env.reset(seed=seed)
        ret, alive = 0.0, True
        for _ in range(steps):
            t0 = time.perf_counter()
            a = expert.act(obs, info)
            t_expert += time.perf_counter() - t0
            overrides += a != rule.act(obs, info)
            flaps += a
            n += 1
            obs, r, term, _, info = env.step(a)
            ret += r
            if term:
                alive = False
                crashed.append((seed, info["step"]))
                break
        survived += alive
        returns.append(ret)
    print(f"\nexpert FlapperExpert (defaults), {n_seeds} seeds x {steps} steps")
    print(f"  survived        {survived}/{n_seeds}" + (f"  crashed (seed, step): {crashed}" if crashed else ""))
    print(f"  mean return     {np.mean(returns):.2f}  (min {np.min(returns):.1f}, max {np.max(returns):.1f})")
    print(f"  flap rate       {flaps / n:.4f}  ({flaps} flaps in {n} steps)")
    print(f"  lookahead overrides of the rule: {overrides} ({overrides / n:.5f} of steps)")
    print(f"  expert time     {1e3 * t_expert / n:.3f} ms/step")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("env", "expert", "all"), default="all")
    p.add_argument("--steps", type=int, default=5000, help="steps per speed measurement")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seeds", type=int, default=100)
    a = p.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, python "
          f"{platform.python_version()}, numpy {np.__version__}, opencv {cv2.__version__}")
    if a.part in ("env", "all"):
        bench_speed(a.steps, a.repeats)
    if a.part in ("expert", "all"):
        bench_expert(a.seeds, 1000)


if __name__ == "__main__":
    main()
