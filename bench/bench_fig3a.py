"""Flapper, the paper's Figure 3(a): vidimit against the model-free baselines and behaviour cloning.

Rows, all played on the same 20 episodes (fresh env seeded 1000+i), all on the same 4x80x80 frame stack:
- expert: the scripted expert that made recordings/flapper;
- BC, true actions: the policy network trained on the videos' TRUE actions (truth/), the upper bound;
- vidimit: the learn run's policy (actions inferred through f; the run never reads truth/);
- DQN, estimated reward: that run's own explorer (SB3 DQN on eq. 1's heuristic reward), greedy;
- DQN, true reward: the same DQN (same network, epsilon schedule, replay) trained on the env's own reward,
  evaluated every `--chunk` env steps up to `--dqn-steps` (default: 3x the run's budget), as a learning curve.
The question the figure answers: how many env steps does model-free learning need, with the TRUE reward, to
reach what vidimit reaches from unlabelled videos with its budget?

Uses RUN (default runs/demo, as `make demo` leaves it); with --learn, first runs `vidimit learn` with the
default settings on recordings/flapper into RUN. Writes bench/results/fig3a.json and bench/results/fig3a.png.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from _stamp import stamp  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default=str(ROOT / "runs" / "demo"), help="a finished discrete learn run")
    ap.add_argument("--learn", action="store_true", help="first learn RUN from recordings/flapper (default settings)")
    ap.add_argument("--recordings", default=str(ROOT / "recordings" / "flapper"))
    ap.add_argument("--dqn-steps", type=int, default=None, help="DQN-true budget (default 3x the run's env steps)")
    ap.add_argument("--chunk", type=int, default=5000, help="DQN-true is evaluated every this many env steps")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1000, help="episode i is seeded SEED+i")
    ap.add_argument("--results", default=str(ROOT / "bench" / "results" / "fig3a.json"))
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from vidimit.baselines import bc_from_true_actions, evaluate_expert, explorer_dqn, train_dqn_true_reward
    from vidimit.evaluate import evaluate, resolve_policy, rollouts
    from vidimit.learn import config_from_dict
    from vidimit.runs import atomic_write_json

    run = Path(args.run)
    t0 = time.time()
    if args.learn:
        from vidimit.cli import main as cli

        rc = cli(["learn", args.recordings, "--out", str(run), "--seed", "0", "--force-new", "--rerun", "off",
                  "--quiet"])
        if rc != 0:
            return rc
    t_learn = time.time() - t0
    summary = json.loads((run / "summary.json").read_text())
    cfg = config_from_dict(json.loads((run / "config.json").read_text()))
    budget = int(summary["env_steps"])
    dqn_steps = args.dqn_steps or 3 * budget
    env_id, env_kwargs = cfg.env_id, dict(cfg.env_kwargs)
    common = {"episodes": args.episodes, "seed": args.seed, "progress": False}

    rows: dict[str, dict] = {}

    def add(name: str, res, steps: int | None) -> None:
        rows[name] = {"mean_return": res.mean_return, "std_return": res.std_return, "mean_length": res.mean_length,
                      "env_steps": steps}
        print(f"  {name}: {res.mean_return:.2f} ± {res.std_return:.2f} (length {res.mean_length:.0f})", flush=True)

    add("expert", evaluate_expert(env_id, env_kwargs, **common), None)
    policy, _ = resolve_policy(str(run))
    t1 = time.time()
    bc = bc_from_true_actions([args.recordings], n_actions=policy.n_actions, cfg=policy.cfg, seed=cfg.seed,
                              env_id=env_id, env_kwargs=env_kwargs)
    t_bc = time.time() - t1
    add("bc_true", evaluate(bc, env_id, env_kwargs, **common), None)
    add("vidimit", evaluate(policy, env_id, env_kwargs, **common), budget)
    est = explorer_dqn(run)
    add("dqn_estimated", rollouts(est, None, env_id, env_kwargs, desc="dqn-estimated", **common), est.steps)

    curve: list[tuple[int, float]] = []

    def on_chunk(actor) -> None:
        r = rollouts(actor, None, env_id, env_kwargs, desc="dqn-true", **common)
        curve.append((actor.steps, r.mean_return))
        print(f"  dqn_true at {actor.steps} steps: {r.mean_return:.2f} ± {r.std_return:.2f}", flush=True)
        if actor.steps == budget:
            add("dqn_true_same_budget", r, actor.steps)

    t1 = time.time()
    train_dqn_true_reward(env_id, env_kwargs, dqn_steps, cfg.explorer, seed=cfg.seed, progress=False,
                          on_chunk=on_chunk, chunk=args.chunk)
    t_dqn = time.time() - t1
    best_steps, best = max(curve, key=lambda c: c[1])
    reach = next((s for s, r in curve if r >= rows["vidimit"]["mean_return"]), None)

    print(f"\nFlapper, {args.episodes} episodes (seeds {args.seed}+); vidimit and its explorer: {budget} env steps")
    print(f"{'method':34s} {'env steps':>10s} {'return':>16s} {'% of BC-true':>13s}")
    bc_ret = rows["bc_true"]["mean_return"]
    for name, label in (("expert", "expert"), ("bc_true", "BC, true actions"), ("vidimit", "vidimit (no actions)"),
                        ("dqn_estimated", "DQN, estimated reward"), ("dqn_true_same_budget", "DQN, true reward")):
        if name not in rows:
            continue
        r = rows[name]
        steps = "-" if r["env_steps"] is None else str(r["env_steps"])
        print(f"{label:34s} {steps:>10s} {r['mean_return']:8.2f} ± {r['std_return']:5.2f} "
              f"{100 * r['mean_return'] / bc_ret:12.1f}%")
    print(f"{'DQN, true reward, best of curve':34s} {best_steps:>10d} {best:8.2f} {100 * best / bc_ret:21.1f}%")
    print(f"DQN with the true reward reaches vidimit's return: "
          f"{'at ' + str(reach) + ' env steps' if reach else f'not within {dqn_steps} env steps'}")
    print(f"times: learn {t_learn:.0f}s, BC {t_bc:.0f}s, DQN-true {t_dqn:.0f}s")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.plot(*zip(*curve, strict=True), "o-", label="DQN, true reward")
    ax.plot([rows["dqn_estimated"]["env_steps"]], [rows["dqn_estimated"]["mean_return"]], "s",
            label="DQN, estimated reward (vidimit's explorer)")
    ax.plot([budget], [rows["vidimit"]["mean_return"]], "*", ms=14, label="vidimit (model-based)")
    ax.axhline(bc_ret, color="C3", ls="--", label="BC, true actions")
    ax.axhline(rows["expert"]["mean_return"], color="gray", ls=":", label="expert")
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"test return ({args.episodes} episodes)")
    ax.set_title("Flapper: model-based imitation vs model-free (paper Fig. 3a)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = Path(args.results).with_suffix(".png")
    fig.savefig(png, dpi=100)

    atomic_write_json(args.results, {
        "rows": rows, "dqn_true_curve": curve, "dqn_true_steps_to_vidimit": reach, "vidimit_env_steps": budget,
        "run": str(run), "episodes": args.episodes, "seed": args.seed,
        "seconds": {"learn": t_learn, "bc": t_bc, "dqn_true": t_dqn},
        **stamp(),
    })
    print(f"wrote {args.results} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
