"""Any built-in env's scripted expert over many seeds, against random play: is it a good enough teacher?

    .venv/bin/python bench/bench_expert.py --env catcher --seeds 300

Prints episodes that reached the time limit, lives lost (where the env counts them), mean return of the expert
and of uniformly random actions on the same seeds, the expert's action rates and its time per decision.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def play(env, policy, seed: int) -> tuple[float, int, int, list[int], float]:
    obs, info = env.reset(seed=seed)
    lives0 = info.get("lives")
    ret, acts, t_act = 0.0, [], 0.0
    while True:
        t0 = time.perf_counter()
        a = int(policy(obs, info))
        t_act += time.perf_counter() - t0
        acts.append(a)
        obs, r, term, trunc, info = env.step(a)
        ret += float(r)
        if term or trunc:
            lost = 0 if lives0 is None else int(lives0 - info["lives"])
            return ret, int(not term), lost, acts, t_act


def main() -> None:
    from vidimit.envs import make_env, resolve_env_id
    from vidimit.envs.experts import get_expert

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="catcher")
    p.add_argument("--seeds", type=int, default=300)
    a = p.parse_args()
    env_id = resolve_env_id(a.env)
    env = make_env(env_id, render_mode=None)
    expert = get_expert(env_id, env)
    rng = np.random.default_rng(0)
    n_act = int(env.action_space.n)
    rows = {"expert": [], "random": []}
    all_acts: list[int] = []
    t_total, n_steps = 0.0, 0
    for seed in range(a.seeds):
        expert.reset()
        ret, full, lost, acts, t_act = play(env, expert.act, seed)
        rows["expert"].append((ret, full, lost))
        all_acts += acts
        t_total, n_steps = t_total + t_act, n_steps + len(acts)
        rows["random"].append(play(env, lambda o, i: rng.integers(n_act), seed)[:3])
    print(f"{env_id}, seeds 0..{a.seeds - 1}")
    print(f"{'player':<8} {'time limit':>11} {'lives lost':>11} {'mean return':>12}")
    for name, r in rows.items():
        r = np.array(r, np.float64)
        print(f"{name:<8} {int(r[:, 1].sum()):>7} / {a.seeds:<3} {int(r[:, 2].sum()):>11} {r[:, 0].mean():>12.2f}")
    rates = np.bincount(all_acts, minlength=n_act) / max(len(all_acts), 1)
    print("expert action rates: " + ", ".join(f"{k}: {100 * v:.1f}%" for k, v in enumerate(rates)))
    print(f"expert time per decision: {1e6 * t_total / max(n_steps, 1):.1f} us")


if __name__ == "__main__":
    main()
