"""`vidimit compare RUN|POLICY ...`: play several policies (and baselines) on the same seeds, side by side."""

from __future__ import annotations

import argparse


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


def run(args: argparse.Namespace) -> int:
    from vidimit.baselines import compare_command

    compare_command(args.policies, expert=args.expert, bc_true=args.bc_true, dqn_estimated=args.dqn_estimated,
                    dqn_true=args.dqn_true, dqn_steps=args.dqn_steps, env=args.env, env_kwargs=args.env_kwargs,
                    episodes=args.episodes, seed=args.seed, max_steps=args.max_steps, as_json=args.json)
    return 0
