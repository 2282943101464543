"""Record a scripted expert: one video per episode, the truth beside it, and a manifest.

Layout of an output folder DIR:
    DIR/<stem>.mp4           mp4v at the env's fps, full frame; T+1 frames, frame t shown before action t
    DIR/truth/<stem>.npz     actions [T] int64, pos_px [T+1, 2] float32, rewards [T] float32, and more
    DIR/manifest.json        env id and kwargs, seeds, fps, size, expert, vidimit version, per-episode stats

Only evaluation and tests may read `truth/`; learning reads the videos alone. Every file is written
atomically (a temporary name, renamed when complete) and the manifest last, so a folder with a
manifest is a complete recording and an interrupted run leaves only whole files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vidimit import __version__
from vidimit.errors import InputError

MAX_PIPES = 3  # pipes in play at once in Flapper; the truth's `pipes` array is padded to this with NaN


@dataclass(frozen=True)
class RecordConfig:
    """What to record. `max_steps=None` uses the env's own limit (1000 for Flapper, the paper's setting)."""

    env_id: str = "vidimit/Flapper-v0"
    episodes: int = 10
    seed: int = 0
    max_steps: int | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise InputError(f"--episodes must be at least 1, got {self.episodes}")
        if self.max_steps is not None and self.max_steps < 1:
            raise InputError(f"--max-steps must be at least 1, got {self.max_steps}")
        if self.seed < 0:
            raise InputError(f"--seed must be >= 0, got {self.seed}")


def episode_stem(env_id: str, seed: int) -> str:
    """'vidimit/Flapper-v0', 3 -> 'flapper_s0003' (the id without module, namespace and version)."""
    name = env_id.split(":")[-1].split("/")[-1]
    name = re.sub(r"-v\d+$", "", name).lower()
    name = re.sub(r"[^a-z0-9]+", "_", name).strip("_") or "env"
    return f"{name}_s{seed:04d}"


@dataclass
class EpisodeTruth:
    """What happened in one episode, step by step (info lists have T+1 entries, actions T)."""

    seed: int
    actions: list[int] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)
    terminated: bool = False
    truncated: bool = False

    def arrays(self) -> dict[str, np.ndarray]:
        """The truth file's arrays: the contract's keys, then every scalar number `info` carries."""
        T = len(self.actions)
        out: dict[str, np.ndarray] = {
            "actions": np.asarray(self.actions, np.int64).reshape(T),
            "rewards": np.asarray(self.rewards, np.float32).reshape(T),
            "pos_px": np.array([_pos_px(i) for i in self.infos], np.float32).reshape(T + 1, 2),
            "seed": np.asarray(self.seed, np.int64),
            "terminated": np.asarray(self.terminated),
            "truncated": np.asarray(self.truncated),
        }
        first = self.infos[0]
        for key in sorted(first):
            v = first[key]
            if isinstance(v, (bool, int, float, np.number)) and all(key in i for i in self.infos):
                out[f"info_{key}"] = np.array([i[key] for i in self.infos])
        # Flapper's names as the contract spells them; another env may have any of them, or none
        for name, key, dtype in (("vy", "bird_vy", np.float32), ("angle_deg", "bird_angle_deg", np.float32),
                                 ("sprite", "bird_frame", np.int16)):
            if all(key in i for i in self.infos):
                out[name] = np.array([i[key] for i in self.infos], dtype)
        if all("pipes" in i for i in self.infos):
            width = max(1, np.asarray(first["pipes"], np.float32).reshape(len(first["pipes"]), -1).shape[1])
            pipes = np.full((T + 1, MAX_PIPES, width), np.nan, np.float32)
            for t, i in enumerate(self.infos):
                p = np.asarray(i["pipes"], np.float32).reshape(-1, width)[:MAX_PIPES]
                pipes[t, : len(p)] = p
            out["pipes"] = pipes
        return out


def _pos_px(info: dict[str, Any]) -> tuple[float, float]:
    if "pos_px" in info:
        x, y = np.asarray(info["pos_px"], np.float64).reshape(2)
        return float(x), float(y)
    if "bird_x" in info:
        return float(info["bird_x"]), float(info["bird_y"])
    raise InputError("the env's info has no 'pos_px' (nor Flapper's 'bird_x'/'bird_y'), and record writes the "
                     "agent's true position beside each video: have reset() and step() put info['pos_px'] = (x, y), "
                     "the agent's centre in frame pixels")


def run_episode(env: Any, expert: Any, seed: int, max_steps: int | None, on_frame: Any = None) -> EpisodeTruth:
    """Play one episode; `on_frame(frame_rgb)` gets all T+1 rendered frames in order (frame t before action t),
    whatever the env observes (the video is what a camera would see, not the observation)."""
    from vidimit.envs import action_start
    from vidimit.explorer import render_rgb

    start = action_start(env)  # the expert plays the env's own actions; vidimit records indices
    obs, info = env.reset(seed=seed)
    expert.reset()
    truth = EpisodeTruth(seed=seed, infos=[info])
    if on_frame is not None:
        on_frame(render_rgb(env))
    while True:
        action = int(expert.act(obs, info)) - start
        obs, reward, terminated, truncated, info = env.step(action)
        truth.actions.append(action)
        truth.rewards.append(float(reward))
        truth.infos.append(info)
        if on_frame is not None:
            on_frame(render_rgb(env))
        if max_steps is not None and len(truth.actions) >= max_steps:
            truncated = True
        if terminated or truncated:
            truth.terminated, truth.truncated = bool(terminated), bool(truncated and not terminated)
            return truth


def _expert_description(expert: Any) -> dict[str, Any]:
    desc: dict[str, Any] = {"name": getattr(expert, "name", type(expert).__name__),
                            "class": f"{type(expert).__module__}.{type(expert).__qualname__}"}
    if dataclasses.is_dataclass(expert):
        desc["params"] = dataclasses.asdict(expert)
    return desc


def _previous_files(out: Path) -> list[Path]:
    """Files a previous `vidimit record` listed in its manifest (the only ones --force may replace or remove)."""
    try:
        old = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
        eps = old["episodes"]
        return [out / e[k] for e in eps for k in ("video", "truth")]
    except (OSError, ValueError, KeyError, TypeError):
        return []


def record(out_dir: str | Path, cfg: RecordConfig, force: bool = False, progress: bool = True,
           command: str | None = None) -> dict[str, Any]:
    """Record `cfg.episodes` expert episodes (seeds cfg.seed + i) into `out_dir`; returns the manifest.

    Checks everything it can (env id, expert, output folder) before writing anything.
    """
    from tqdm import tqdm

    from vidimit.envs import action_start, make_env, resolve_env_id
    from vidimit.envs.experts import get_expert
    from vidimit.explorer import render_rgb
    from vidimit.runs import atomic_save_npz, atomic_write_json, check_output_dir
    from vidimit.video import VideoWriter

    env_id = resolve_env_id(cfg.env_id)
    try:
        env = make_env(env_id, render_mode="rgb_array", **cfg.env_kwargs)
    except InputError:
        raise
    except ValueError as e:  # an env's own argument check, e.g. a bad Flapper theme
        raise InputError(f"env {env_id!r}: {e}") from None
    try:
        expert = get_expert(env_id, env)
        _pos_px(env.reset(seed=cfg.seed)[1])  # the truth needs the agent's position: check before writing anything
        h, w = render_rgb(env, env_id).shape[:2]
        out = Path(out_dir)
        previous = _previous_files(out) if force else []
        out = check_output_dir(out, force=force)
        fps = float(env.metadata.get("render_fps", 30))
        if force:  # the folder is no longer a complete recording until the new manifest is written
            with contextlib.suppress(FileNotFoundError):
                (out / "manifest.json").unlink()
        episodes: list[dict[str, Any]] = []
        bar = tqdm(range(cfg.episodes), desc="record", unit="episode", disable=not progress, dynamic_ncols=True)
        for i in bar:
            seed = cfg.seed + i
            stem = episode_stem(env_id, seed)
            video_rel, truth_rel = f"{stem}.mp4", f"truth/{stem}.npz"
            with VideoWriter(out / video_rel, fps, (w, h)) as writer:
                truth = run_episode(env, expert, seed, cfg.max_steps, on_frame=writer.write)
                n_frames = writer.n_frames
            atomic_save_npz(out / truth_rel, **truth.arrays())
            ep = {"stem": stem, "seed": seed, "video": video_rel, "truth": truth_rel, "length": len(truth.actions),
                  "n_frames": n_frames, "return": round(float(np.sum(truth.rewards)), 4),
                  "score": int(truth.infos[-1].get("score", 0)), "terminated": truth.terminated,
                  "truncated": truth.truncated}
            episodes.append(ep)
            bar.set_postfix(length=ep["length"], ret=ep["return"])
        new_files = {out / e[k] for e in episodes for k in ("video", "truth")}
        for stale in previous:
            if stale not in new_files:
                with contextlib.suppress(FileNotFoundError):
                    stale.unlink()
        manifest = {
            "vidimit_version": __version__,
            "env_id": env_id,
            "env_kwargs": cfg.env_kwargs,
            "action_start": action_start(env),  # truth/ actions are indices: the env's own action is start + index
            "expert": _expert_description(expert),
            "seed": cfg.seed,
            "seeds": [e["seed"] for e in episodes],
            "max_steps": cfg.max_steps,
            "fps": fps,
            "size": {"width": int(w), "height": int(h)},
            "fourcc": "mp4v",
            "timing": "T actions, T+1 frames: frame t is shown before action t",
            "truth_keys": sorted(truth.arrays()),
            "command": command,
            "episodes": episodes,
            "summary": {
                "episodes": len(episodes),
                "survived": sum(1 for e in episodes if not e["terminated"]),
                "mean_length": float(np.mean([e["length"] for e in episodes])),
                "mean_return": float(np.mean([e["return"] for e in episodes])),
            },
        }
        atomic_write_json(out / "manifest.json", manifest)
        return manifest
    finally:
        env.close()
