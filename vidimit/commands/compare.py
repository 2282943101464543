"""`vidimit compare RUN|POLICY ...`: play several policies (and baselines) on the same seeds, side by side."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "compare", help="play several policies and baselines on the same seeds and print a side-by-side table",
        description="Evaluate each RUN|POLICY, and optionally the scripted expert (--expert) and behaviour "
                    "cloning from the true actions (--bc-true DIR, which reads DIR/truth/), on the same env and "
                    "episode seeds, and print one row per method with its return relative to the baselines.",
    )
    p.add_argument("policies", nargs="*", metavar="RUN|POLICY", help="run folders or policy checkpoints")
    p.add_argument("--expert", action="store_true", help="add the env's scripted expert (reads the true state)")
    p.add_argument("--bc-true", default=None, metavar="DIR",
                   help="add BC from the true actions of the videos in DIR (needs DIR/truth/; trained with the "
                        "first policy's settings and the run's seed)")
    p.add_argument("--dqn-estimated", action="store_true",
                   help="add the first RUN's own explorer (DQN on the estimated reward, RUN/checkpoint/explorer.zip)")
    p.add_argument("--dqn-true", action="store_true",
                   help="add the same DQN trained on the env's TRUE reward (paper Fig. 3a); with the first RUN's "
                        "explorer settings and, unless --dqn-steps, its env-step budget")
    p.add_argument("--dqn-steps", type=int, default=None, metavar="N", help="env steps for --dqn-true")
    p.add_argument("--env", default=None, metavar="ID", help="env id (default: the first policy's)")
    p.add_argument("--env-kwargs", nargs="*", default=None, metavar="K=V", help="extra env arguments")
    p.add_argument("--episodes", type=int, default=20, help="episodes per method (default 20)")
    p.add_argument("--seed", type=int, default=1000, help="episode i uses seed SEED+i (default 1000)")
    p.add_argument("--max-steps", type=int, default=None, metavar="N", help="cap on steps per episode")
    p.add_argument("--json", action="store_true", help="print only one JSON object on stdout")
    p.set_defaults(func=run)


def _train_seed(src: Path) -> int:
    cfg = (src if src.is_dir() else src.parent) / "config.json"
    try:
        return int(json.loads(cfg.read_text(encoding="utf-8")).get("seed", 0))
    except (OSError, ValueError, AttributeError, TypeError):
        return 0


def _run_explorer_settings(src: Path | None) -> tuple[object, int | None, int]:
    """(ExplorerConfig, env steps, seed) of a discrete learn run folder; defaults where there is none."""
    from vidimit.explorer import ExplorerConfig

    if src is None or not src.is_dir() or not (src / "config.json").is_file():
        return ExplorerConfig(), None, _train_seed(src) if src is not None else 0
    from vidimit.learn import config_from_dict

    try:
        d = json.loads((src / "config.json").read_text(encoding="utf-8"))
        cfg = config_from_dict(d)
    except (OSError, ValueError, TypeError):
        return ExplorerConfig(), None, _train_seed(src)
    steps = None
    if (src / "summary.json").is_file():
        try:
            steps = int(json.loads((src / "summary.json").read_text(encoding="utf-8"))["env_steps"])
        except (OSError, ValueError, KeyError, TypeError):
            steps = None
    return cfg.explorer, steps or cfg.budget_steps, cfg.seed


def run(args: argparse.Namespace) -> int:
    from vidimit.baselines import bc_from_true_actions, evaluate_expert
    from vidimit.errors import InputError
    from vidimit.evaluate import DEFAULT_ENV_ID, evaluate, resolve_policy
    from vidimit.runs import parse_kv

    if not args.policies and not args.expert and not args.bc_true and not args.dqn_true:
        raise InputError("nothing to compare: give RUN|POLICY arguments, --expert, --bc-true DIR or --dqn-true")
    if args.dqn_estimated and not (args.policies and Path(args.policies[0]).is_dir()):
        raise InputError("--dqn-estimated needs a run folder as the first RUN (it plays RUN/checkpoint/explorer.zip)")
    if args.dqn_steps is not None and args.dqn_steps < 1:
        raise InputError(f"--dqn-steps must be >= 1, got {args.dqn_steps}")
    env_kwargs = dict(parse_kv(args.env_kwargs)) if args.env_kwargs is not None else None
    loaded = []
    for s in args.policies:
        src = Path(s)
        if not src.exists():
            raise InputError(f"{src}: no such run folder or policy checkpoint")
        policy, meta = resolve_policy(src)
        loaded.append((s, src, policy, meta))
    env_id = args.env or (loaded[0][3].get("env_id") if loaded else None) or DEFAULT_ENV_ID
    if env_kwargs is None:
        env_kwargs = dict((loaded[0][3].get("env_kwargs") if loaded and not args.env else None) or {})
    common = {"episodes": args.episodes, "seed": args.seed, "max_steps": args.max_steps}
    rows: list[tuple[str, object]] = []
    if args.expert:
        rows.append(("expert", evaluate_expert(env_id, env_kwargs, progress=True, **common)))
    if args.bc_true:
        cfg = loaded[0][2].cfg if loaded else None
        seed = _train_seed(loaded[0][1]) if loaded else 0
        sys.stderr.write(f"training BC from the true actions in {args.bc_true} (seed {seed}) ...\n")
        bc = bc_from_true_actions([args.bc_true], n_actions=loaded[0][2].n_actions if loaded else 2, cfg=cfg,
                                  seed=seed, env_id=env_id, env_kwargs=env_kwargs)
        rows.append(("bc-true", evaluate(bc, env_id, env_kwargs, progress=True, **common)))
    if args.dqn_estimated:
        from vidimit.baselines import explorer_dqn
        from vidimit.evaluate import rollouts

        dqn = explorer_dqn(loaded[0][1])
        rows.append((f"dqn-estimated ({dqn.steps} steps)", rollouts(dqn, None, env_id, env_kwargs, progress=True,
                                                                    desc="dqn-estimated", **common)))
    if args.dqn_true:
        from vidimit.baselines import train_dqn_true_reward
        from vidimit.evaluate import rollouts

        ecfg, steps, seed = _run_explorer_settings(loaded[0][1] if loaded else None)
        steps = args.dqn_steps or steps
        if steps is None:
            raise InputError("--dqn-true without a run folder needs --dqn-steps N")
        sys.stderr.write(f"training DQN on the true reward for {steps} env steps (seed {seed}) ...\n")
        dqn = train_dqn_true_reward(env_id, env_kwargs, steps, ecfg, seed=seed)
        rows.append((f"dqn-true ({steps} steps)", rollouts(dqn, None, env_id, env_kwargs, progress=True,
                                                           desc="dqn-true", **common)))
    for name, _src, policy, _meta in loaded:
        rows.append((name, evaluate(policy, env_id, env_kwargs, progress=True, **common)))

    ref = {name: res.mean_return for name, res in rows if name in ("expert", "bc-true")}
    out = {"env_id": env_id, "env_kwargs": env_kwargs, "methods": []}
    for name, res in rows:
        d = {"name": name, **res.to_dict()}
        for r, v in ref.items():
            d[f"pct_of_{r.replace('-', '_')}"] = 100 * res.mean_return / v if v else None
        out["methods"].append(d)
    if args.json:
        sys.stdout.write(json.dumps(out) + "\n")
        return 0
    head = ["method", "return", "length", "score", "action rates"] + [f"% {r}" for r in ref]
    table = [head]
    for d in out["methods"]:
        score = "-" if d["mean_score"] is None else f"{d['mean_score']:.2f} ± {d['std_score']:.2f}"
        table.append([d["name"], f"{d['mean_return']:.2f} ± {d['std_return']:.2f}",
                      f"{d['mean_length']:.1f}", score, " ".join(f"{r:.3f}" for r in d["action_rates"])]
                     + [f"{d[f'pct_of_{r.replace(chr(45), chr(95))}']:.1f}" for r in ref])
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    lines = [f"compare on {env_id}{' ' + str(env_kwargs) if env_kwargs else ''}, {args.episodes} episodes, "
             f"seeds {args.seed}..{args.seed + args.episodes - 1}"]
    for k, row in enumerate(table):
        lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    sys.stdout.write("\n".join(lines) + "\n")
    return 0
