"""`vidimit evaluate RUN|POLICY`: play a trained policy headlessly and report its episode statistics."""

from __future__ import annotations

import argparse


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate", help="play a trained policy headlessly and report return, length and score",
        description="Play a trained policy (a run folder from `vidimit learn`, or a policy.pt) for N episodes, "
                    "each in a fresh env seeded SEED+i, and report the mean and spread of the return, the "
                    "episode length and, where the env reports one, the score.",
    )
    p.add_argument("policy", metavar="RUN|POLICY", help="a run folder (uses RUN/policy.pt) or a policy checkpoint")
    p.add_argument("--env", default=None, metavar="ID",
                   help="gymnasium env id or module:Id (default: the env the policy learned in)")
    p.add_argument("--env-kwargs", nargs="*", default=None, metavar="K=V",
                   help="extra env arguments, V read as a Python literal where it is one (default: the run's)")
    p.add_argument("--episodes", type=int, default=20, help="number of episodes (default 20)")
    p.add_argument("--seed", type=int, default=1000,
                   help="episode i uses seed SEED+i (default 1000, away from the recording seeds)")
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="cap on steps per episode (default: the env's own limit, else 1000)")
    p.add_argument("--json", action="store_true", help="print only one JSON object on stdout (progress on stderr)")
    p.add_argument("--video", default=None, metavar="OUT.mp4", help="write the policy's play to this video")
    from vidimit.viewer import add_rerun_args

    add_rerun_args(p, default="off")  # save -> RUN/eval.rrd (learn's RUN/run.rrd is left alone)
    from vidimit.parallel import add_parallel_args

    add_parallel_args(p, "episodes are played")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="torch device the policy acts on")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vidimit.evaluate import evaluate_command
    from vidimit.viewer import make_viewer_from_args

    rerun_on = (args.rerun or "off") != "off"
    evaluate_command(args.policy, env=args.env, env_kwargs=args.env_kwargs, episodes=args.episodes, seed=args.seed,
                     max_steps=args.max_steps, video=args.video, as_json=args.json, progress=not args.quiet,
                     workers=args.workers, ray=args.ray, device=args.device,
                     open_viewer=(lambda folder, name: make_viewer_from_args(args, folder, name=name)) if rerun_on
                     else None)
    return 0
