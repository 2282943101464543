"""`vidimit evaluate RUN|POLICY`: play a trained policy headlessly and report its episode statistics."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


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
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vidimit.errors import InputError
    from vidimit.evaluate import env_from_meta, evaluate, format_result, resolve_policy
    from vidimit.runs import parse_kv

    env_kwargs = dict(parse_kv(args.env_kwargs)) if args.env_kwargs is not None else None
    src = Path(args.policy)
    if not src.exists():
        raise InputError(f"{src}: no such run folder or policy checkpoint")
    policy, meta = resolve_policy(src)  # a bad checkpoint fails here, before a viewer writes anything
    env_id, env_kwargs = env_from_meta(meta, args.env, env_kwargs)
    viewer = None
    if (args.rerun or "off") != "off":
        from vidimit.viewer import make_viewer_from_args

        viewer = make_viewer_from_args(args, src if src.is_dir() else src.parent, name="eval")
    try:
        res = evaluate(policy, env_id=env_id, env_kwargs=env_kwargs, episodes=args.episodes, seed=args.seed,
                       max_steps=args.max_steps, video_path=args.video, viewer=viewer, progress=not args.quiet)
    finally:
        if viewer is not None:
            viewer.close()
    out = res.to_dict()
    out["policy"] = str(src)
    if args.video:
        out["video"] = str(args.video)
    if args.json:
        sys.stdout.write(json.dumps(out) + "\n")
    else:
        sys.stdout.write(format_result(res, title=f"evaluate {src}") + "\n")
        if args.video:
            sys.stdout.write(f"video: {args.video}\n")
    return 0
