"""Reacher (paper 3.1, Figure 3b): DDPG alone vs DDPG + vidimit's model-based updates, with the true reward.

gymnasium's MuJoCo Reacher-v5 stands in for roboschool's reacher. 500 state trajectories of 100 steps from the
analytic expert (envs/reacher_expert.py: inverse kinematics + PD); phi = the joint angles (as cos, sin: obs
columns 0-3) and joint velocities (columns 6, 7). Both learners run the same loop (vidimit.continuous.
run_algorithm1 with reward="true": DDPG, switching frequency 5 episodes, the same seed) and are evaluated after
every 5 explorer episodes on the same 20 test episodes (reset seeds 10000-10019; 5 were too few: the ranking of
two policies flipped between test sets); vidimit additionally fits f on the replay buffer and applies eq. 4 to the
shared actor after each 5 episodes. The explorer plays Reacher-v5's own 50-step episodes.

Figures: ddpg_final_return (mean eval return over DDPG's last 10% of episodes), ddpg_episodes (its budget),
vidimit_episodes_to_ddpg_final (first explorer-episode count at which vidimit's eval return, averaged over 3
consecutive evaluations, reaches ddpg_final_return; null if never). Writes bench/results/reacher.json and
bench/results/reacher.png. Default: 2000 DDPG episodes, 1000 vidimit episodes; `--quick`: 250 each.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from _stamp import stamp  # noqa: E402


def episodes_to_reach(curve: list[tuple[int, float]], level: float, window: int = 3) -> int | None:
    """First episode count where the running mean of `window` evaluations reaches `level`."""
    rets = np.array([r for _, r in curve])
    for i in range(len(curve)):
        lo = max(0, i - window + 1)
        if rets[lo:i + 1].mean() >= level:
            return int(curve[i][0])
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="250 episodes per learner (minutes)")
    ap.add_argument("--episodes", type=int, default=None, help="explorer episodes per learner (default 2000)")
    ap.add_argument("--vidimit-episodes", type=int, default=None,
                    help="explorer episodes for DDPG + vidimit (default: half of DDPG's; the claim is about its "
                         "first 1/4, and its model-based updates make an episode cost about 2.5 of DDPG's)")
    ap.add_argument("--demos", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench_reacher"), help="work folder (replaced)")
    ap.add_argument("--results", default=None, help="results JSON (default bench/results/reacher[_quick].json)")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from vidimit import continuous as C  # noqa: N812
    from vidimit.demos import record_state_demos, save_demos
    from vidimit.envs.reacher_expert import DEMO_STEPS, PHI_NAMES, PHI_SLICE, heuristic
    from vidimit.runs import atomic_write_json

    episodes = args.episodes or (250 if args.quick else 2000)
    sw = 5
    work = Path(args.out)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    t0 = time.time()
    demos = record_state_demos("Reacher-v5", {}, heuristic, args.demos, 0, PHI_SLICE, PHI_NAMES,
                               max_steps=DEMO_STEPS)
    save_demos(work / "reacher.npz", demos)
    t_demos = time.time() - t0
    expert = C.rollout_returns(heuristic, "Reacher-v5", {}, 20)

    base = {"policy_hidden": (128, 64), "dynamics_hidden": 128, "reward": "true", "switching_frequency": sw,
            "cycles": episodes // sw, "ddpg_noise": 0.1, "ddpg_gamma": 0.99, "ddpg_learning_starts": 500,
            "dynamics_first_steps": 2000, "dynamics_steps": 300, "mb_steps": 500, "mb_min_transitions": 2500,
            "eval_episodes": 20, "final_eval_episodes": 50}
    results, times = {}, {}
    vid_episodes = args.vidimit_episodes or (episodes if args.quick else episodes // 2)
    for name, mb in (("ddpg", False), ("vidimit", True)):
        n_cycles = (episodes if not mb else vid_episodes) // sw
        cfg = C.preset("default", **{**base, "cycles": n_cycles}, mb_updates=mb)
        t0 = time.time()
        s = C.learn_from_demos([work / "reacher.npz"], work / name, cfg, seed=args.seed)
        times[name] = time.time() - t0
        results[name] = s
        print(f"{name}: final eval {s['eval_mean_return']:.2f} after {s['explorer_episodes']} episodes "
              f"({times[name]:.0f}s)")

    ddpg_curve = [tuple(x) for x in results["ddpg"]["curve"]]
    vid_curve = [tuple(x) for x in results["vidimit"]["curve"]]
    tail = max(1, len(ddpg_curve) // 10)
    ddpg_final = float(np.mean([r for _, r in ddpg_curve[-tail:]]))
    reach = episodes_to_reach(vid_curve, ddpg_final)
    ddpg_reach = episodes_to_reach(ddpg_curve, ddpg_final)
    ratio = None if reach is None else reach / episodes
    print(f"\nReacher-v5, true reward, {episodes} DDPG / {vid_episodes} vidimit explorer episodes, eval every {sw} "
          f"episodes ({base['eval_episodes']} test episodes)")
    print(f"{'':8s} {'final (last 10%)':>17s} {'episodes to DDPG final':>23s}")
    vid_final = float(np.mean([r for _, r in vid_curve[-max(1, len(vid_curve) // 10):]]))
    print(f"{'expert':8s} {expert['mean_return']:17.2f} {'-':>23s}")
    print(f"{'ddpg':8s} {ddpg_final:17.2f} {ddpg_reach!s:>23s}")
    print(f"{'vidimit':8s} {vid_final:17.2f} {reach!s:>23s}")
    print(f"vidimit reaches DDPG's final return in {reach} episodes = {ratio} of DDPG's budget (target <= 0.25)")
    print(f"times: demos {t_demos:.0f}s, ddpg {times['ddpg']:.0f}s, vidimit {times['vidimit']:.0f}s")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(*zip(*ddpg_curve, strict=True), label="DDPG")
    ax.plot(*zip(*vid_curve, strict=True), label="DDPG + vidimit model-based updates")
    ax.axhline(expert["mean_return"], color="gray", ls=":", label="expert")
    ax.axhline(ddpg_final, color="C0", ls="--", lw=0.8)
    ax.set_xlabel("explorer episodes")
    ax.set_ylabel(f"test return ({base['eval_episodes']} episodes)")
    ax.set_title("Reacher-v5, true reward")
    ax.legend()
    fig.tight_layout()
    suffix = "_quick" if args.quick else ""
    png = ROOT / "bench" / "results" / f"reacher{suffix}.png"
    fig.savefig(png, dpi=100)

    out = {
        "ddpg_final_return": ddpg_final, "ddpg_episodes": episodes, "vidimit_episodes_to_ddpg_final": reach,
        "vidimit_episodes": vid_episodes, "ddpg_episodes_to_own_final": ddpg_reach,
        "vidimit_fraction_of_ddpg_episodes": ratio, "vidimit_final_return": vid_final,
        "expert_return": expert["mean_return"], "ddpg_curve": ddpg_curve, "vidimit_curve": vid_curve,
        "demos": args.demos, "demo_steps": DEMO_STEPS, "quick": args.quick, "seed": args.seed,
        "seconds": {"demos": t_demos, **times},
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in base.items()},
        **stamp(),
    }
    res_path = Path(args.results) if args.results else ROOT / "bench" / "results" / f"reacher{suffix}.json"
    atomic_write_json(res_path, out)
    print(f"wrote {res_path} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
