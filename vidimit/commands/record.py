"""`vidimit record`: expert videos (with truth kept aside) from a scripted expert."""

from __future__ import annotations

import argparse
import sys


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "record",
        help="record expert episodes as videos, with the true actions and positions in DIR/truth/",
        description="Play the env's scripted expert for N episodes (seeds S, S+1, ...) and write DIR/<stem>.mp4 "
                    "(T+1 frames, frame t shown before action t), DIR/truth/<stem>.npz and DIR/manifest.json.",
    )
    p.add_argument("--env", default="vidimit/Flapper-v0", help="gymnasium env id, module:EnvId, or 'flapper'")
    p.add_argument("--episodes", type=int, default=10, help="number of episodes (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode i uses seed+i (default 0)")
    p.add_argument("--out", required=True, help="output folder (must be empty or new, unless --force); with "
                   "--demos, the demos file NAME.npz")
    p.add_argument("--demos", action="store_true",
                   help="record STATE trajectories (no video) into one demos file for `vidimit learn DEMOS.npz`: "
                        "for envs with a state expert (obstacles, Reacher-v5)")
    p.add_argument("--max-steps", type=int, default=None, help="cut episodes at this many steps (default: env limit)")
    p.add_argument("--env-kwargs", "--env-kwarg", dest="env_kwarg", nargs="*", action="extend", metavar="K=V",
                   default=[], help="keyword arguments for the env, e.g. theme=night (as in learn / evaluate)")
    p.add_argument("--force", action="store_true", help="write into a non-empty folder (replaces earlier recordings)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vidimit.record import RecordConfig, record
    from vidimit.runs import parse_kv

    if args.demos:
        return _run_demos(args, dict(parse_kv(args.env_kwarg)))
    cfg = RecordConfig(env_id=args.env, episodes=args.episodes, seed=args.seed, max_steps=args.max_steps,
                       env_kwargs=dict(parse_kv(args.env_kwarg)))
    command = "vidimit " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("vidimit") else None
    manifest = record(args.out, cfg, force=args.force, progress=not args.quiet, command=command)
    s = manifest["summary"]
    print(f"{'stem':<16} {'seed':>5} {'length':>7} {'return':>8} {'score':>6}  end")
    for e in manifest["episodes"]:
        end = "crash" if e["terminated"] else "time limit"
        print(f"{e['stem']:<16} {e['seed']:>5} {e['length']:>7} {e['return']:>8.1f} {e['score']:>6}  {end}")
    print(f"{s['episodes']} episodes, {s['survived']} survived, mean return {s['mean_return']:.2f} -> {args.out}")
    return 0


def _run_demos(args: argparse.Namespace, env_kwargs: dict) -> int:
    import numpy as np

    from vidimit.demos import record_demos_file

    d = record_demos_file(args.out, args.env, env_kwargs, args.episodes, args.seed, args.max_steps, force=args.force,
                          progress=not args.quiet)
    lengths = np.array([len(s) - 1 for s in d.states])
    returns = np.array([float(np.sum(r)) for r in d.rewards or []])
    print(f"{len(d.states)} state trajectories of {d.env_id} {d.env_kwargs or ''}: {lengths.sum()} steps "
          f"(length {lengths.min()}-{lengths.max()}), expert mean return {returns.mean():.2f}; "
          f"phi = {', '.join(d.phi_names)} (state columns {', '.join(map(str, d.phi_slice))}) -> {args.out}")
    return 0
