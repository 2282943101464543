"""`vidimit learn VIDEO|DIR ...`: Algorithm 1 from expert videos to a policy (see vidimit/learn.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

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
                   help="flapper | template:PATH[,PATH...] | colour:R,G,B[,TOL] (default: the env's own)")
    p.add_argument("--out", default=None, metavar="RUN", help="run folder to create (default runs/<timestamp>)")
    p.add_argument("--force-new", action="store_true",
                   help="replace an existing run folder given as --out (only one that holds a vidimit run)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="explorer env-step budget (default: the preset's, 30000)")
    p.add_argument("--device", default=None, choices=("cpu", "cuda"), help="torch device for the DQN and the policy")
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
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    from vidimit.viewer import add_rerun_args

    add_rerun_args(p, default="save")
    p.set_defaults(func=run)


def _check_cuda(device: str | None) -> None:
    from vidimit.errors import InputError

    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise InputError("--device cuda: no CUDA device is available here; use --device cpu")


def _demos_hook(args: argparse.Namespace) -> int | None:
    """`vidimit learn DEMOS.npz`: state trajectories go to engineer E's vidimit.demos, if this install has it."""
    import importlib
    import importlib.util

    from vidimit.errors import InputError

    demos_input = bool(args.inputs) and all(str(i).endswith(".npz") for i in args.inputs)
    demos_resume = False
    if args.resume and not args.inputs:
        import json

        cfg_path = Path(args.resume) / "config.json"
        try:
            demos_resume = cfg_path.is_file() and "demos" in json.loads(cfg_path.read_text())
        except (OSError, ValueError):
            demos_resume = False
    if not (demos_input or demos_resume):
        if args.dynamics:
            raise InputError("--dynamics applies to state demos (DEMOS.npz) only")
        return None
    if importlib.util.find_spec("vidimit.demos") is None:
        raise InputError("state-trajectory demos need vidimit.demos, which this install lacks")
    mod = importlib.import_module("vidimit.demos")
    fn = getattr(mod, "learn_command", None)
    if fn is None:
        raise InputError("vidimit.demos has no learn_command(args); cannot learn from .npz demos")
    return int(fn(args) or 0)


def run(args: argparse.Namespace) -> int:
    from vidimit.errors import InputError
    from vidimit.runs import new_run_dir, parse_kv, read_run_config

    if args.truth is not None and not Path(args.truth).is_dir():
        raise InputError(f"--truth {args.truth}: no such folder (give a recordings folder or its truth/)")
    hooked = _demos_hook(args)
    if hooked is not None:
        return hooked
    import torch

    from vidimit.learn import DEFAULT_ENV, config_from_dict, learn, preset
    from vidimit.viewer import make_viewer_from_args

    _check_cuda(args.device)
    if args.resume:
        clash = [f for f, v in (("VIDEO", args.inputs), ("--env", args.env), ("--env-kwargs", args.env_kwargs),
                                ("--detector", args.detector), ("--out", args.out), ("--seed", args.seed),
                                ("--steps", args.steps), ("--preset", args.preset), ("--set", args.set)) if v]
        if clash:
            raise InputError(f"--resume continues the run with its own settings (RUN/config.json); drop "
                             f"{', '.join(clash)}")
        run_dir = Path(args.resume)
        d = read_run_config(run_dir)
        try:
            videos = d["videos"]
            cfg = config_from_dict(d)
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(f"{run_dir / 'config.json'}: corrupt run config ({type(e).__name__}: {e})") from None
        if args.device:
            import dataclasses

            cfg = dataclasses.replace(cfg, device=args.device)
        viewer_name = "run-resumed"
    else:
        if not args.inputs:
            raise InputError("no video given; pass expert videos or a folder of them (or --resume RUN)")
        from vidimit.video import list_videos

        videos = [str(p) for p in list_videos(args.inputs)]  # bad paths fail here, before a folder is made
        env_id = args.env or DEFAULT_ENV
        try:
            from vidimit.envs import resolve_env_id

            env_id = resolve_env_id(env_id)
        except ImportError:
            pass
        overrides = {"env_id": env_id, "env_kwargs": dict(parse_kv(args.env_kwargs)), "detector": args.detector}
        if args.seed is not None:
            overrides["seed"] = args.seed
        if args.device:
            overrides["device"] = args.device
        if args.steps is not None:
            if args.steps < 1:
                raise InputError(f"--steps must be >= 1, got {args.steps}")
            overrides["budget_steps"] = args.steps
        cfg = _apply_set(preset(args.preset or "default", **overrides), args.set)
        _probe_env(cfg.env_id, cfg.env_kwargs)
        run_dir = new_run_dir(args.out, args.force_new)
        viewer_name = "run"
    torch.set_num_threads(max(1, cfg.threads))
    viewer = make_viewer_from_args(args, run_dir, name=viewer_name)
    try:
        learn(videos, cfg, run_dir, resume=bool(args.resume), viewer=viewer, progress=not args.quiet,
              truth_dir=args.truth)
    except KeyboardInterrupt:
        import sys

        sys.stderr.write(f"\nvidimit learn: go on with `vidimit learn --resume {run_dir}`\n")
        raise
    except InputError:
        viewer.close()
        if not args.resume and not (run_dir / "state.json").exists():
            import shutil

            shutil.rmtree(run_dir, ignore_errors=True)  # a new run that failed on its input: leave no folder
        raise
    finally:
        viewer.close()
    return 0


def _apply_set(cfg, pairs: list[str] | None):
    """--set K=V: a top-level LearnConfig field, or STAGE__FIELD for a field of a stage's config."""
    import dataclasses

    from vidimit.errors import InputError
    from vidimit.runs import parse_kv

    for key, value in parse_kv(pairs).items():
        stage, sep, name = key.partition("__")
        target = getattr(cfg, stage, None) if sep else cfg
        field = name if sep else key
        if target is None or not dataclasses.is_dataclass(target) or \
                field not in {f.name for f in dataclasses.fields(target)}:
            raise InputError(f"--set {key}: no such config field (see RUN/config.json of any run for the names)")
        try:
            if sep:
                cfg = dataclasses.replace(cfg, **{stage: dataclasses.replace(target, **{field: value})})
            else:
                cfg = dataclasses.replace(cfg, **{field: value})
        except (TypeError, ValueError) as e:
            raise InputError(f"--set {key}={value!r}: {e}") from None
    return cfg


def _probe_env(env_id: str, env_kwargs: dict) -> None:
    """Make the env once before the run folder exists: a bad --env / --env-kwargs leaves nothing behind."""
    from vidimit.explorer import check_env, make_env, render_rgb

    env = make_env(env_id, env_kwargs)
    try:
        check_env(env, env_id)
        env.reset(seed=0)
        render_rgb(env, env_id)
    finally:
        env.close()
