"""One-shot transfer on the obstacle avoider (paper 3.2): expert vs behaviour cloning vs vidimit, 2 obstacles.

1. 1000 one-obstacle expert STATE demos (800 train / 200 validation); Algorithm 1 (LSTM predictor, DDPG on the
   estimated reward, dynamics f with one hidden layer of 8 units, policy MLP (64, 64), switching frequency 5)
   gives a dynamics model.
2. That f, frozen, and 500 two-obstacle state demos: the policy is learned by eq. 4 alone (no exploration).
3. Behaviour cloning from the TRUE actions of the same 500 demos (same network, same train split, same steps).
4. Expert, BC and vidimit each play the same 50 two-obstacle test episodes (reset seeds 10000..10049).

Steps 1-3 run once per training seed (default 5 seeds): one seed's result is mostly luck (BC alone scored 129 to
187 across seeds on the same data, one collision costing about 6 points of the mean). The table gives the mean
over seeds, each seed's figure, and at how many seeds vidimit >= BC (same seed = same split and initial weights).

Writes bench/results/obstacles.json (expert, bc, vidimit mean returns and more) and prints a table.
`--quick`: 200 / 100 demos and a shorter Algorithm 1 (a few minutes); the default is the paper's setting.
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small demo sets, short Algorithm 1 (minutes)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench_obstacles"), help="work folder (replaced)")
    ap.add_argument("--results", default=None, help="results JSON (default bench/results/obstacles[_quick].json)")
    ap.add_argument("--episodes", type=int, default=50, help="test episodes per row")
    ap.add_argument("--seeds", default=None, help="training seeds, comma-separated (default 0,1,2,3,4; --quick: 0)")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from vidimit import continuous as C  # noqa: N812
    from vidimit import mlp_policy as P  # noqa: N812
    from vidimit.demos import load_demos, record_state_demos, save_demos
    from vidimit.envs.obstacles import OBSTACLES_ID, PHI_NAMES, PHI_SLICE, heuristic

    n1, n2 = (200, 100) if args.quick else (1000, 500)
    seeds = [int(x) for x in args.seeds.split(",")] if args.seeds else ([0] if args.quick else [0, 1, 2, 3, 4])
    cfg1 = C.preset("quick" if args.quick else "default")
    work = Path(args.out)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    t0 = time.time()
    save_demos(work / "one.npz", record_state_demos(OBSTACLES_ID, {"n_obstacles": 1}, heuristic, n1, 0,
                                                    PHI_SLICE, PHI_NAMES))
    # two-obstacle demos from other reset seeds than the test episodes (10000+) and the one-obstacle demos
    save_demos(work / "two.npz", record_state_demos(OBSTACLES_ID, {"n_obstacles": 2}, heuristic, n2, 100_000,
                                                    PHI_SLICE, PHI_NAMES))
    t_demos = time.time() - t0
    env2 = {"n_obstacles": 2}
    expert = C.rollout_returns(heuristic, OBSTACLES_ID, env2, args.episodes)
    demos2 = load_demos(work / "two.npz", with_actions=True)

    per_seed, times = [], []
    for seed in seeds:
        # the whole pipeline per training seed: Algorithm 1 (f), one-shot eq. 4, and BC on that seed's split
        t0 = time.time()
        s1 = C.learn_from_demos([work / "one.npz"], work / f"run1_s{seed}", cfg1, seed=seed, progress=False)
        t_alg1 = time.time() - t0
        t0 = time.time()
        cfg2 = C.preset("quick" if args.quick else "default", dynamics=str(work / f"run1_s{seed}" / "dynamics.pt"),
                        final_eval_episodes=args.episodes)
        s2 = C.learn_from_demos([work / "two.npz"], work / f"run2_s{seed}", cfg2, seed=seed, progress=False)
        t_oneshot = time.time() - t0
        vid, _ = P.load_mlp_policy(work / f"run2_s{seed}" / "policy.pt")

        # behaviour cloning from true actions: same network, same train episodes, same number of steps
        tr_idx, _ = C.split_episodes(len(demos2.states), cfg2.val_fraction, seed)
        train = demos2.subset(tr_idx)
        s_tr = np.concatenate([ep[:-1] for ep in train.states]).astype(np.float32)
        a_tr = np.concatenate(train.actions).astype(np.float32)
        mean, std = P.state_stats(train.states)
        bc = P.make_policy(demos2.state_dim, 2, cfg2.policy_hidden, mean, std, -np.ones(2), np.ones(2), seed)
        t0 = time.time()
        bc_loss = P.train_bc(bc, s_tr, a_tr, cfg2.oneshot_steps, cfg2.mb_batch, cfg2.oneshot_lr, seed)
        t_bc = time.time() - t0
        rows = {"bc": C.rollout_returns(C.policy_actor(bc), OBSTACLES_ID, env2, args.episodes),
                "vidimit": C.rollout_returns(C.policy_actor(vid), OBSTACLES_ID, env2, args.episodes)}
        per_seed.append({
            "seed": seed, "bc": rows["bc"]["mean_return"], "vidimit": rows["vidimit"]["mean_return"],
            "details": {k: {kk: vv for kk, vv in v.items() if kk != "returns"} for k, v in rows.items()},
            "algorithm1": {k: s1[k] for k in ("explorer_episodes", "eval_mean_return", "val_phi_rmse",
                                              "reward_sigma", "train_episodes", "val_episodes")},
            "oneshot_val_phi_rmse": s2["val_phi_rmse"], "bc_final_loss": bc_loss,
            "seconds": {"algorithm1": t_alg1, "oneshot": t_oneshot, "bc": t_bc}})
        times.append(t_alg1 + t_oneshot + t_bc)
        print(f"seed {seed}: bc {rows['bc']['mean_return']:.1f} ({rows['bc']['collisions']} collisions), "
              f"vidimit {rows['vidimit']['mean_return']:.1f} ({rows['vidimit']['collisions']} collisions); "
              f"Algorithm 1 {t_alg1:.0f}s, one-shot {t_oneshot:.0f}s, BC {t_bc:.0f}s", flush=True)

    def col(name: str, key: str) -> list[float]:
        return [float(p["details"][name][key]) for p in per_seed]

    bc_m, vid_m = (float(np.mean([p[k] for p in per_seed])) for k in ("bc", "vidimit"))
    print(f"\nTwo-obstacle one-shot transfer, {args.episodes} test episodes (reset seeds {C.EVAL_SEED}+), "
          f"training seeds {seeds}")
    print(f"{'':10s} {'mean return':>12s} {'per seed':>40s} {'arrivals':>9s} {'collisions':>11s}")
    print(f"{'expert':10s} {expert['mean_return']:12.1f} {'-':>40s} {expert['arrivals']:9d} {expert['collisions']:11d}")
    for name, m in (("bc", bc_m), ("vidimit", vid_m)):
        ps = " ".join(f"{p[name]:.1f}" for p in per_seed)
        print(f"{name:10s} {m:12.1f} {ps:>40s} {np.mean(col(name, 'arrivals')):9.1f} "
              f"{np.mean(col(name, 'collisions')):11.1f}")
    wins = sum(p["vidimit"] >= p["bc"] for p in per_seed)
    print(f"vidimit >= BC at {wins} of {len(seeds)} seeds; mean ratio vidimit / BC = {vid_m / bc_m:.3f}")
    expert1 = C.rollout_returns(heuristic, OBSTACLES_ID, {"n_obstacles": 1}, cfg1.final_eval_episodes)
    own = [p["algorithm1"]["eval_mean_return"] for p in per_seed]
    print(f"Algorithm 1's own policy on one obstacle ({cfg1.final_eval_episodes} episodes): "
          f"{' '.join(f'{r:.1f}' for r in own)} (expert {expert1['mean_return']:.1f})")
    print(f"times: demos {t_demos:.0f}s, per seed {np.mean(times):.0f}s")

    result = {
        "expert": expert["mean_return"], "bc": bc_m, "vidimit": vid_m,
        "aggregation": "bc and vidimit: mean over training seeds of the mean return over the test episodes",
        "vidimit_ge_bc_seeds": wins, "seeds": seeds, "per_seed": per_seed,
        "episodes": args.episodes, "quick": args.quick,
        "expert_details": {k: v for k, v in expert.items() if k != "returns"},
        "expert_one_obstacle": expert1["mean_return"],
        "demos_one_obstacle": n1, "demos_two_obstacles": n2,
        "seconds": {"demos": t_demos, "per_seed_mean": float(np.mean(times))},
        "config": {"policy_hidden": list(cfg1.policy_hidden), "dynamics_hidden": cfg1.dynamics_hidden,
                   "switching_frequency": cfg1.switching_frequency, "cycles": cfg1.cycles,
                   "oneshot_steps": cfg2.oneshot_steps, "leash_margin": cfg1.leash_margin},
        **stamp(),
    }
    res_path = Path(args.results) if args.results else ROOT / "bench" / "results" / (
        "obstacles_quick.json" if args.quick else "obstacles.json")
    from vidimit.runs import atomic_write_json

    atomic_write_json(res_path, result)
    print(f"wrote {res_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
