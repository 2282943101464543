"""`vidimit learn VIDEO|DIR ...`: Algorithm 1 from expert videos to a policy (vidimit.learn.learn_command)."""

from __future__ import annotations

import argparse

DESCRIPTION = """Learn a policy from expert videos that carry no actions: detect the agent, predict the expert's
next position (LSTM), explore the env with DQN on the estimated reward, fit the dynamics, infer the expert's
actions and clone them into a CNN policy. A DIR means the video files directly inside it (its truth/ is never
read). Interrupt with Ctrl-C at any time; `--resume RUN` goes on from the last completed cycle."""


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("learn", help="learn a policy from expert videos (Algorithm 1)", description=DESCRIPTION)
    p.add_argument("inputs", nargs="*", metavar="VIDEO|DIR",
                   help="expert videos or folders of them (or state-trajectory DEMOS.npz files)")
    p.add_argument("--env", default=None, metavar="ID",
                   help="gymnasium env id, or module:ID (default vidimit/Flapper-v0)")
    p.add_argument("--env-kwargs", nargs="*", default=None, metavar="K=V",
                   help="extra env arguments; V is read as a Python literal where it is one")
    p.add_argument("--detector", default=None, metavar="SPEC",
                   help="NAME[:VARIANT] (an env's own: flapper, catcher) | template:PATH[,PATH...] | "
                        "colour:R,G,B[,TOL] | auto (learned by playing --env, seeded by --seed) (default: the env's "
                        "own, else auto)")
    p.add_argument("--out", default=None, metavar="RUN", help="run folder to create (default runs/<timestamp>)")
    p.add_argument("--force-new", action="store_true",
                   help="replace an existing run folder given as --out (only one that holds a vidimit run)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="explorer env-step budget (default: the preset's, 30000)")
    p.add_argument("--refine-steps", type=int, default=None, metavar="N",
                   help="env steps for refining the cloned policy by playing (vidimit.refine; default: the "
                        "preset's, 170000; while the kept policy still fails in a third or more of its episodes it "
                        "goes on to 3 x N, --set refine__extend_to=1 stops it at N); 0 = off, policy.pt is then the "
                        "clone")
    p.add_argument("--device", default=None, choices=("cpu", "cuda"),
                   help="torch device the predictor, the dynamics fit, the DQN explorer, the policy and refine's "
                        "fine-tuning train on (each model comes back to the CPU for step-by-step use); never required")
    p.add_argument("--frame-stride", type=int, default=None, metavar="K",
                   help="video frames per env step (e.g. 2 for a video with every frame shown twice; default: "
                        "found from the videos, and one line says what was chosen)")
    p.add_argument("--preset", default=None, metavar="NAME",
                   help="videos: default (the benchmarked settings) or tiny (seconds; for tests); "
                        "state demos: see vidimit.continuous")
    p.add_argument("--set", nargs="*", default=None, metavar="K=V",
                   help="override config fields, e.g. steps_per_cycle=2000 policy_every=1 predictor__steps=200 "
                        "(a double underscore reaches into a stage's config)")
    p.add_argument("--dynamics", default=None, metavar="PATH",
                   help="state demos only: a frozen dynamics checkpoint (one-shot transfer)")
    p.add_argument("--resume", default=None, metavar="RUN", help="continue RUN from its last completed cycle")
    p.add_argument("--truth", default=None, metavar="DIR",
                   help="diagnosis only: log the true actions of DIR/<stem>.npz beside the inferred ones "
                        "after learning (learning never reads them)")
    from vidimit.parallel import add_parallel_args

    add_parallel_args(p, "videos are detected and refine's episodes played", "videos and episodes")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    from vidimit.viewer import add_rerun_args

    add_rerun_args(p, default="save")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vidimit.learn import learn_command
    from vidimit.viewer import make_viewer_from_args

    learn_command(args.inputs, resume=args.resume, out=args.out, force_new=args.force_new, env=args.env,
                  env_kwargs=args.env_kwargs, detector=args.detector, seed=args.seed, steps=args.steps,
                  refine_steps=args.refine_steps,
                  device=args.device, preset_name=args.preset, dynamics=args.dynamics,
                  settings=args.set, frame_stride=args.frame_stride,
                  truth=args.truth, progress=not args.quiet, workers=args.workers, ray=args.ray,
                  open_viewer=lambda run_dir, name: make_viewer_from_args(args, run_dir, name=name))
    return 0
