"""Headless rollouts of a trained policy -> episode statistics.

The policy sees what it saw in the videos: the env's *rendered* RGB frame (`env.render()`, never the
observation, which for many envs is a state vector), through `vidimit.frames.FrameStacker`. Frame t is
rendered before action t is chosen, exactly the timing of the videos (see `vidimit.types`).

Each episode runs in a FRESH env seeded `seed + i`: some envs keep render state (an animation phase, a
scrolling background) across `reset`, and a fresh env makes episode i independent of the episodes before it.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from vidimit.errors import InputError

DEFAULT_ENV_ID = "vidimit/Flapper-v0"
DEFAULT_MAX_STEPS = 1000  # used only when the env has no time limit of its own


@dataclass(frozen=True)
class EvalResult:
    """Per-episode outcomes of `evaluate`.

    returns: [N] float64, the sum of the env's rewards per episode
    lengths: [N] int64, steps per episode
    scores:  [N] float64, info["score"] at each episode's end, or None where the env reports no score
    action_counts: [K] int64, how often each action was taken over all steps
    """

    env_id: str
    env_kwargs: dict[str, Any]
    seed: int
    returns: np.ndarray
    lengths: np.ndarray
    scores: np.ndarray | None
    action_counts: np.ndarray
    truncated: np.ndarray  # [N] bool: ended by a time limit (or max_steps), not by failure
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def episodes(self) -> int:
        return len(self.returns)

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns)) if self.episodes else float("nan")

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns)) if self.episodes else float("nan")

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths)) if self.episodes else float("nan")

    @property
    def std_length(self) -> float:
        return float(np.std(self.lengths)) if self.episodes else float("nan")

    @property
    def mean_score(self) -> float | None:
        return None if self.scores is None else float(np.mean(self.scores))

    @property
    def std_score(self) -> float | None:
        return None if self.scores is None else float(np.std(self.scores))

    @property
    def action_rates(self) -> list[float]:
        total = int(self.action_counts.sum())
        return [float(c) / total if total else 0.0 for c in self.action_counts]

    def to_dict(self) -> dict[str, Any]:
        return {
            "env_id": self.env_id,
            "env_kwargs": dict(self.env_kwargs),
            "seed": self.seed,
            "episodes": self.episodes,
            "mean_return": self.mean_return,
            "std_return": self.std_return,
            "mean_length": self.mean_length,
            "std_length": self.std_length,
            "mean_score": self.mean_score,
            "std_score": self.std_score,
            "action_rates": self.action_rates,
            "returns": [float(r) for r in self.returns],
            "lengths": [int(n) for n in self.lengths],
            "scores": None if self.scores is None else [float(s) for s in self.scores],
            "truncated": [bool(t) for t in self.truncated],
            "seconds": round(self.seconds, 3),
            **self.extra,
        }


def resolve_policy(policy_or_path: Any) -> tuple[Any, dict[str, Any]]:
    """A TrainedPolicy, a checkpoint file or a run folder (RUN/policy.pt) -> (policy, meta).

    For a run folder, meta falls back on RUN/config.json for env_id / env_kwargs.
    """
    from vidimit.policy import TrainedPolicy, load_policy

    if isinstance(policy_or_path, TrainedPolicy) or not isinstance(policy_or_path, str | os.PathLike):
        return policy_or_path, {}  # a policy object (frame-stack CNN or state MLP) already loaded
    p = Path(policy_or_path)
    run_dir = p if p.is_dir() else None
    if run_dir is not None:
        p = run_dir / "policy.pt"
        if not p.is_file():
            raise InputError(f"{run_dir}: no policy.pt in this run folder (did `vidimit learn` finish a cycle?)")
    if _is_state_policy(p):  # `vidimit learn DEMOS.npz` runs: an MLP on the env's state vector
        from vidimit.mlp_policy import load_mlp_policy

        policy, meta = load_mlp_policy(p)
    else:
        policy, meta = load_policy(p)
    cfg_path = (run_dir or p.parent) / "config.json"
    if ("env_id" not in meta or "env_kwargs" not in meta) and cfg_path.is_file():
        try:
            cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"{cfg_path}: not readable JSON ({e})") from None
        if isinstance(cfg, dict):
            meta.setdefault("env_id", cfg.get("env_id"))
            meta.setdefault("env_kwargs", cfg.get("env_kwargs") or {})
    return policy, meta


def _is_state_policy(path: Path) -> bool:
    """Whether a checkpoint holds vidimit.mlp_policy's state-vector MLP policy (and not a frame-stack CNN)."""
    import torch

    from vidimit.mlp_policy import POLICY_FORMAT

    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        return False  # load_policy gives the one-line error for an unreadable file
    return isinstance(ck, dict) and ck.get("format") == POLICY_FORMAT


class Actor(Protocol):
    """What `rollouts` drives: `reset()` at each episode start, then `act(stack_u8, obs, info) -> int` per step.

    A learned policy uses only the frame stack; the scripted expert (a baseline) uses `info`.
    """

    def reset(self) -> None: ...

    def act(self, stack_u8: np.ndarray, obs: Any, info: dict[str, Any]) -> int: ...


class StatePolicyActor:
    """A state-vector policy (vidimit.continuous) as an Actor: it acts on the env's observation, not on frames."""

    def __init__(self, policy: Any):
        self.policy = policy

    def reset(self) -> None:
        pass

    def act(self, stack_u8: np.ndarray, obs: Any, info: dict[str, Any]) -> Any:
        return self.policy.act(np.asarray(obs, np.float32))


class PolicyActor:
    """A TrainedPolicy as an Actor: greedy on the calibrated logits of the frame stack."""

    def __init__(self, policy: Any):
        self.policy = policy
        self.n_actions = int(policy.n_actions)

    def reset(self) -> None:
        """Stateless: the frame stack is all it sees."""

    def act(self, stack_u8: np.ndarray, obs: Any, info: dict[str, Any]) -> int:
        return int(self.policy.act(stack_u8))


def env_from_meta(meta: Mapping[str, Any], env_id: str | None, env_kwargs: Mapping[str, Any] | None
                  ) -> tuple[str, dict[str, Any]]:
    """The env to play in: the one given, else the checkpoint's (with its kwargs), else the flapper."""
    if env_id is None:
        env_id = meta.get("env_id") or DEFAULT_ENV_ID
        if env_kwargs is None:
            env_kwargs = meta.get("env_kwargs") or {}
    return env_id, dict(env_kwargs or {})


def evaluate(policy_or_path: Any, env_id: str | None = None, env_kwargs: Mapping[str, Any] | None = None,
             episodes: int = 20, seed: int = 0, max_steps: int | None = None, video_path: str | None = None,
             viewer: Any = None, progress: bool = True, engine: Any = None, device: str = "cpu") -> EvalResult:
    """Play `episodes` episodes, each in a fresh env seeded `seed + i`; the policy acts greedily.

    env_id / env_kwargs default to the checkpoint's meta (or the run's config.json), then to the flapper.
    `max_steps` caps an episode (on top of the env's own time limit); without either, 1000 steps.
    `video_path` writes every episode's rendered frames, one after another, to one video file.
    """
    policy, meta = resolve_policy(policy_or_path)
    env_id, env_kwargs = env_from_meta(meta, env_id, env_kwargs)
    if hasattr(policy, "n_actions"):
        actor, n_actions = PolicyActor(policy), int(policy.n_actions)
    else:
        actor, n_actions = StatePolicyActor(policy), None
    return rollouts(actor, n_actions, env_id, env_kwargs, episodes=episodes, seed=seed,
                    max_steps=max_steps, video_path=video_path, viewer=viewer, progress=progress, engine=engine,
                    device=device)


@dataclass(frozen=True)
class EpisodeJob:
    """One evaluation episode, self-contained so it plays the same in this process, a worker process or a Ray
    task (vidimit.parallel): a fresh env seeded `seed` (the episode's own; seed + i of the run), the actor reset."""

    index: int
    seed: int
    actor: Any
    env_id: str
    env_kwargs: dict[str, Any]
    max_steps: int | None
    need_discrete: bool
    n: int  # the env's action count (0: a continuous action space)
    device: str = "cpu"  # where a frame-stack policy's net runs (evaluate --device)


@dataclass(frozen=True)
class EpisodeResult:
    """One episode's outcome; score None where the env reports none. action_counts: [n] int64."""

    ret: float
    length: int
    truncated: bool
    score: float | None
    action_counts: np.ndarray


def play_episode(job: EpisodeJob, writer: Any = None, viewer: Any = None) -> EpisodeResult:
    """Play one episode (the per-episode function `rollouts` maps); writer / viewer: this process only."""
    import torch

    from vidimit.explorer import make_env, render_rgb
    from vidimit.frames import FrameStacker

    # One sample per forward pass: torch's thread pool only adds overhead, and on a busy machine its spinning
    # threads cost 30 ms a step instead of under 1 ms (measured with 2 threads under load).
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    discrete = job.n > 0
    counts = np.zeros(job.n, np.int64)
    actor, i = job.actor, job.index
    if job.device != "cpu" and hasattr(getattr(actor, "policy", None), "to"):
        actor.policy.to(job.device)
    env = make_env(job.env_id, job.env_kwargs, require_discrete=job.need_discrete)
    try:
        limit = job.max_steps
        if limit is None:
            spec_limit = getattr(env.spec, "max_episode_steps", None) if env.spec else None
            limit = spec_limit or DEFAULT_MAX_STEPS
        obs, info = env.reset(seed=job.seed)
        actor.reset()
        frame = render_rgb(env, job.env_id)
        stacker = FrameStacker()
        stack = stacker.reset(frame)
        if writer is not None:
            writer.open(env, frame)
        ret, steps, truncated = 0.0, 0, False
        while True:
            if writer is not None:
                writer.write(frame)
            if viewer is not None:
                viewer.eval_frame(i, steps, frame)
            action = actor.act(stack, obs, info)
            if discrete:
                action = int(action)
                counts[action] += 1
            if viewer is not None:
                viewer.eval_action(i, steps, action)
            obs, reward, term, trunc, info = env.step(action)
            ret += float(reward)
            steps += 1
            frame = render_rgb(env, job.env_id)  # frame t+1, what action t led to
            stack = stacker.push(frame)
            if term or trunc or steps >= limit:
                truncated = bool(trunc or (steps >= limit and not term))
                break
        if writer is not None:
            writer.write(frame)  # the final frame, so the video shows how the episode ended
    finally:
        env.close()
        torch.set_num_threads(prev_threads)
    score = float(info["score"]) if isinstance(info, dict) and "score" in info else None
    return EpisodeResult(ret=ret, length=steps, truncated=truncated, score=score, action_counts=counts)


class _LazyVideo:
    """The --video writer, opened on the first episode's first frame (its size and the env's fps)."""

    def __init__(self, path: str):
        self.path, self.writer = path, None

    def open(self, env: Any, frame: np.ndarray) -> None:
        if self.writer is None:
            from vidimit.video import VideoWriter

            fps = float(env.metadata.get("render_fps") or 30)
            self.writer = VideoWriter(self.path, fps, (frame.shape[1], frame.shape[0]))

    def write(self, frame: np.ndarray) -> None:
        self.writer.write(frame)  # type: ignore[union-attr]


def rollouts(actor: Actor, n_actions: int | None, env_id: str, env_kwargs: Mapping[str, Any] | None = None,
             episodes: int = 20, seed: int = 0, max_steps: int | None = None, video_path: str | None = None,
             viewer: Any = None, progress: bool = True, desc: str = "evaluate", engine: Any = None,
             device: str = "cpu") -> EvalResult:
    """Play `episodes` episodes with `actor`, episode i in a fresh env seeded `seed + i` (see `evaluate`).

    `n_actions`: what the actor was made for (InputError if the env's action space differs); None = any.
    engine: spread the episodes over worker processes or Ray (vidimit.parallel; the actor must pickle); each
    episode's result is the same on every engine. A video or a viewer that logs frames plays in this process.
    """
    from tqdm import tqdm

    from vidimit.envs import action_start
    from vidimit.explorer import env_made, make_env, unknown_in_workers
    from vidimit.parallel import Engine, fails_there, held, picklable, pmap

    if episodes < 1:
        raise InputError(f"--episodes must be >= 1, got {episodes}")
    if max_steps is not None and max_steps < 1:
        raise InputError(f"--max-steps must be >= 1, got {max_steps}")
    env_kwargs = dict(env_kwargs or {})
    need_discrete = n_actions is not None
    probe = make_env(env_id, env_kwargs, require_discrete=need_discrete)  # fail on a bad id / kwargs / space first
    discrete = hasattr(probe.action_space, "n")  # a Box (continuous) space: no per-action counts
    n = int(probe.action_space.n) if discrete else 0
    start = action_start(probe)
    probe.close()
    if n_actions is not None and n != n_actions:
        raise InputError(f"env {env_id!r} has {n} actions, the policy was trained for {n_actions}")
    jobs = [EpisodeJob(index=i, seed=seed + i, actor=actor, env_id=env_id, env_kwargs=env_kwargs,
                       max_steps=max_steps, need_discrete=need_discrete, n=n, device=device) for i in range(episodes)]
    engine = engine or Engine()
    side = video_path is not None or (viewer is not None and getattr(viewer, "enabled", False))
    if not side and (engine.ray or engine.workers > 1) and not picklable(actor):
        side = True  # an actor that cannot travel to another process (a state policy's local class) plays here
    t0 = time.perf_counter()
    here = side or (engine.ray is None and engine.workers == 1)
    with held(None if here else engine):  # the probe's worker is one of the map's
        if not here and (err := fails_there(env_made, (env_id, env_kwargs, need_discrete), engine)) is not None:
            sys.stderr.write(f"vidimit: {desc}: the episodes play in this process, not on {engine.describe()}: "
                             f"{unknown_in_workers(env_id, err)}\n")
            here = True
        if not here:
            results = pmap(play_episode, jobs, engine, desc=desc, unit="ep", progress=progress)
            if viewer is not None:
                for job, r in zip(jobs, results, strict=True):
                    viewer.eval_return(job.index, r.ret)
    if here:
        # in this process: the frames go to one writer / viewer, in episode order
        writer = _LazyVideo(video_path) if video_path is not None else None
        results = []
        bar = tqdm(jobs, desc=desc, unit="ep", disable=not progress, leave=False)
        try:
            for job in bar:
                r = play_episode(job, writer, viewer)
                results.append(r)
                if viewer is not None:
                    viewer.eval_return(job.index, r.ret)
                bar.set_postfix(ret=f"{r.ret:.1f}", len=r.length)
            if writer is not None and writer.writer is not None:
                writer.writer.close()
        except BaseException:
            if writer is not None and writer.writer is not None:
                writer.writer.abort()
            raise
        finally:
            bar.close()
    has_score = all(r.score is not None for r in results)
    return EvalResult(
        env_id=env_id, env_kwargs=env_kwargs, seed=int(seed), returns=np.asarray([r.ret for r in results], np.float64),
        lengths=np.asarray([r.length for r in results], np.int64),
        scores=np.asarray([r.score for r in results], np.float64) if has_score else None,
        action_counts=np.sum([r.action_counts for r in results], axis=0).astype(np.int64) if n
        else np.zeros(0, np.int64),
        truncated=np.asarray([r.truncated for r in results], bool), seconds=time.perf_counter() - t0,
        extra={"action_start": start} if start else {},
    )


def format_result(res: EvalResult, title: str = "") -> str:
    """A small table of the episode statistics (for the terminal)."""
    def pm(m: float | None, s: float | None, fmt: str = "{:.2f}") -> str:
        if m is None or (isinstance(m, float) and math.isnan(m)):
            return "-"
        return f"{fmt.format(m)} ± {fmt.format(s)}"

    start = int(res.extra.get("action_start", 0))
    rows = [
        ("env", f"{res.env_id} {res.env_kwargs or ''}".strip()),
        ("episodes", f"{res.episodes} (seeds {res.seed}..{res.seed + res.episodes - 1})"),
        ("return", pm(res.mean_return, res.std_return)
         + f"  [min {res.returns.min():.2f}, max {res.returns.max():.2f}]"),
        ("length", pm(res.mean_length, res.std_length, "{:.1f}") + f"  ({int(res.truncated.sum())} reached the limit)"),
        ("score", pm(res.mean_score, res.std_score)),
        # labelled with the env's own actions: index a is action start + a (vidimit.envs.ActionIndex)
        ("action rates", ", ".join(f"{a + start}: {r:.3f}" for a, r in enumerate(res.action_rates))),
        ("time", f"{res.seconds:.1f} s"),
    ]
    from vidimit.runs import format_rows

    return (title + "\n" if title else "") + format_rows(rows)


def evaluate_command(policy_path: str | os.PathLike[str], *, env: str | None = None,
                     env_kwargs: list[str] | None = None, episodes: int = 20, seed: int = 1000,
                     max_steps: int | None = None, video: str | None = None, as_json: bool = False,
                     progress: bool = True, open_viewer: Any = None, workers: int | None = None,
                     ray: str | None = None, device: str = "cpu") -> dict[str, Any]:
    """`vidimit evaluate RUN|POLICY`: play it and print the table (or one JSON object); returns the result dict.

    env / env_kwargs (K=V words) override the env the policy learned in. open_viewer(folder, name): the viewer
    the play is logged to (RUN/eval.rrd), or None for none; a bad checkpoint fails before it writes anything.
    workers / ray: how the episodes are spread (vidimit.parallel.make_engine; workers None: the machine's cores);
    a video or the viewer's frames are played in this process (one line says so when that ignores --workers).
    """
    from vidimit.parallel import make_engine
    from vidimit.runs import parse_kv

    engine = make_engine(workers, ray)
    if device not in ("cpu", "cuda"):
        raise InputError(f"--device {device!r}: choose cpu or cuda")
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise InputError("--device cuda: no CUDA device is available here; use --device cpu")
    if (video or open_viewer is not None) and (engine.ray or engine.workers > 1):
        sys.stderr.write("vidimit evaluate: --video / --rerun play every episode in this process (their frames go "
                         "to one file), so --workers / --ray do not apply\n")
    kwargs = dict(parse_kv(env_kwargs)) if env_kwargs is not None else None
    src = Path(policy_path)
    if not src.exists():
        raise InputError(f"{src}: no such run folder or policy checkpoint")
    policy, meta = resolve_policy(src)  # a bad checkpoint fails here, before a viewer writes anything
    env_id, kwargs = env_from_meta(meta, env, kwargs)
    viewer = open_viewer(src if src.is_dir() else src.parent, "eval") if open_viewer is not None else None
    try:
        res = evaluate(policy, env_id=env_id, env_kwargs=kwargs, episodes=episodes, seed=seed, max_steps=max_steps,
                       video_path=video, viewer=viewer, progress=progress, engine=engine, device=device)
    finally:
        if viewer is not None:
            viewer.close()
    out = res.to_dict()
    out["policy"] = str(src)
    if video:
        out["video"] = str(video)
    if as_json:
        sys.stdout.write(json.dumps(out) + "\n")
    else:
        sys.stdout.write(format_result(res, title=f"evaluate {src}") + "\n")
        if video:
            sys.stdout.write(f"video: {video}\n")
    return out
