"""Baselines that the learned policy is measured against (these MAY read truth/; learning never does).

- `bc_from_true_actions`: the same network trained the same way (`vidimit.policy.train_policy`) on the
  same video frames, but on the TRUE actions from `DIR/truth/<stem>.npz` instead of inferred ones. The
  issue asks the learned policy to reach >= 95% of its return: this isolates what action inference costs.
- `evaluate_expert`: the scripted expert that made the videos, played through the same rollout loop
  (same fresh env per episode, same seeds), so "% of the expert" compares like with like.
- The model-free baselines of the paper's Figure 3(a), on the same 4x80x80 frame stack and with the same DQN
  (vidimit.explorer: network, schedule, budget):
  - `explorer_dqn(RUN)`, "DQN, estimated reward": the run's own explorer, played greedily. It is what
    vidimit's exploration learned by itself from the heuristic reward of eq. 1, before any model-based step.
  - `train_dqn_true_reward`, "DQN, true reward": the same DQN trained on the env's own reward, which vidimit
    never sees. It is the model-free learner vidimit has to beat with fewer env steps.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.errors import InputError
from vidimit.evaluate import EvalResult, rollouts
from vidimit.policy import PolicyConfig, TrainedPolicy, train_policy


def truth_path(video: str | Path) -> Path:
    """DIR/video.mp4 -> DIR/truth/video.npz (vidimit record's layout)."""
    v = Path(video)
    return v.parent / "truth" / f"{v.stem}.npz"


def load_true_actions(videos: Sequence[str | Path]) -> list[np.ndarray]:
    """The true actions [T] int64 of each video, from its truth file; InputError if one is missing."""
    from vidimit.runs import load_npz

    out = []
    for v in videos:
        p = truth_path(v)
        if not p.is_file():
            raise InputError(f"{v}: no truth file {p}; BC from true actions needs videos made by `vidimit record`")
        out.append(np.asarray(load_npz(p, required=("actions",))["actions"], np.int64))
    return out


def load_frames80(video: str | Path, resize_to: tuple[int, int] | None = None) -> np.ndarray:
    """All frames of a video through the one preprocessing: [T+1, 80, 80] uint8. resize_to: as `learn` rescales
    a video of another resolution (vidimit.video.resize_to_match), so BC sees the frames the run saw."""
    from vidimit.frames import preprocess
    from vidimit.video import open_video

    return np.stack([preprocess(f) for f in open_video(video, resize_to=resize_to)])


def bc_from_true_actions(inputs: Sequence[str | Path], n_actions: int = 2, cfg: PolicyConfig | None = None,
                         seed: int = 0, frames80: Sequence[np.ndarray] | None = None,
                         log: Callable[[str, int, float], None] | None = None,
                         env_id: str | None = None, env_kwargs: Mapping[str, Any] | None = None) -> TrainedPolicy:
    """Behaviour cloning on the videos' frames with their TRUE actions (truth/), through `train_policy`.

    `inputs`: video files or folders (as for `vidimit learn`). `frames80`: the videos' preprocessed frames
    if the caller has them already (one array per video, in `list_videos(inputs)` order). `env_id`: the env the
    policy will play; videos of its shape at another resolution are then rescaled to its size first, as learn does.
    """
    from vidimit.video import list_videos

    videos = list_videos([str(i) for i in inputs])
    if not videos:
        raise InputError(f"no videos in {', '.join(map(str, inputs))}")
    actions = load_true_actions(videos)
    if frames80 is None:
        resize = None
        if env_id is not None:  # the frames learn saw: rescaled as it rescales them
            from vidimit.explorer import env_render_size
            from vidimit.video import probe_dataset, resize_to_match

            info = probe_dataset(videos)[0]
            resize = resize_to_match((info.width, info.height), env_render_size(env_id, dict(env_kwargs or {})))
        frames80 = [load_frames80(v, resize) for v in videos]
    for v, f, a in zip(videos, frames80, actions, strict=True):
        if len(f) not in (len(a), len(a) + 1):
            raise InputError(f"{v}: {len(f)} frames but {len(a)} true actions in {truth_path(v)}")
    return train_policy(list(frames80), actions, None, n_actions, cfg or PolicyConfig(), seed=seed, log=log)


class ExpertActor:
    """The env's scripted expert as a rollout Actor (it reads the true state in `info`)."""

    def __init__(self, env_id: str, env: Any = None):
        from vidimit.envs.experts import get_expert

        self.expert = get_expert(env_id, env)

    def reset(self) -> None:
        self.expert.reset()

    def act(self, stack_u8: np.ndarray, obs: Any, info: dict[str, Any]) -> int:
        return int(self.expert.act(obs, info))


def evaluate_expert(env_id: str, env_kwargs: Mapping[str, Any] | None = None, episodes: int = 20, seed: int = 0,
                    max_steps: int | None = None, progress: bool = True) -> EvalResult:
    """The scripted expert's episode statistics on the same seeds and env setup that `evaluate` uses."""
    from vidimit.explorer import make_env

    env = make_env(env_id, env_kwargs)
    try:
        actor = ExpertActor(env_id, env)
    finally:
        env.close()
    return rollouts(actor, None, env_id, env_kwargs, episodes=episodes, seed=seed, max_steps=max_steps,
                    progress=progress, desc="expert")


class DQNActor:
    """A stable-baselines3 DQN on the frame stack as a rollout Actor: greedy (its epsilon plays no part)."""

    def __init__(self, model: Any, steps: int):
        self.model, self.steps = model, int(steps)

    def reset(self) -> None:
        pass

    def act(self, stack_u8: np.ndarray, obs: Any, info: dict[str, Any]) -> int:
        action, _ = self.model.predict(stack_u8, deterministic=True)
        return int(action)


def explorer_dqn(run_dir: str | Path, device: str = "cpu") -> DQNActor:
    """RUN/checkpoint/explorer.zip (the DQN `vidimit learn` explored with, on the estimated reward) as an Actor."""
    from vidimit.explorer import _budget_dqn_class

    path = Path(run_dir) / "checkpoint" / "explorer.zip"
    if not path.is_file():
        raise InputError(f"{run_dir}: no explorer checkpoint {path} (a discrete `vidimit learn` run that finished "
                         "at least one cycle has one)")
    try:
        model = _budget_dqn_class().load(str(path), device=device)
    except Exception as e:
        raise InputError(f"{path}: not a readable explorer checkpoint ({type(e).__name__})") from None
    return DQNActor(model, model.num_timesteps)


def train_dqn_true_reward(env_id: str, env_kwargs: Mapping[str, Any] | None, steps: int, cfg: Any = None,
                          seed: int = 0, device: str = "cpu", progress: bool = True,
                          on_chunk: Callable[[DQNActor], None] | None = None, chunk: int = 0) -> DQNActor:
    """The explorer's DQN (same `ExplorerConfig`, so the same network, epsilon schedule and replay) trained for
    `steps` env steps on the env's TRUE reward. `on_chunk(actor)` is called every `chunk` steps (a learning
    curve for the benchmark) and after the last step."""
    from vidimit.explorer import Explorer, ExplorerConfig, TrueRewardEnv, make_env

    if steps < 1:
        raise InputError(f"DQN steps must be >= 1, got {steps}")
    env = make_env(env_id, env_kwargs)
    explorer = Explorer(TrueRewardEnv(env, env_id), cfg or ExplorerConfig(), seed, device)
    done = 0
    try:
        while done < steps:
            n = min(chunk or steps, steps - done)
            explorer.explore(n, progress=progress, desc=f"DQN, true reward ({done}+{n} steps)")
            done += n
            if on_chunk is not None:
                on_chunk(DQNActor(explorer.model, done))
    finally:
        env.close()
    return DQNActor(explorer.model, done)
