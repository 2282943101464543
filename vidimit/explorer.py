"""The model-free explorer (paper 2.1, 3.3): DQN on the policy's 4x80x80 frame stack, driven by the estimated reward.

Implementation: stable-baselines3's DQN (a trusted, tested implementation: replay, target network, Huber TD
loss, epsilon-greedy), behind `EstimatedRewardEnv`, a gymnasium wrapper that replaces the env's reward by the
heuristic reward of eq. (1). Nothing the method needs is missing from SB3; the one adaptation is that the learn
loop calls `DQN.learn` once per cycle, and SB3 would restart its epsilon schedule relative to each call, so
`_BudgetDQN` sets epsilon from the explorer's total step count instead (`epsilon(step, cfg)`, a pure function).
The DQN uses a narrower CNN than SB3's NatureCNN (same layer shapes, fewer channels), which is what makes
50,000 steps fit into minutes on a CPU core.

What the wrapper does each step, in order (timing as in vidimit/types.py):
  1. the env steps with action a_t; its frame t+1 comes from `env.render()` (rgb_array), never from its state;
  2. the SAME detector the expert videos went through finds the agent in that frame; `OnlinePhi` turns the
     detections into phi_{t+1} one frame at a time, with the same definition as the videos' phi;
  3. r_t = heuristic_reward(phi_hat_{t+1}, phi_{t+1}), where phi_hat_{t+1} is the predictor's output after it was
     fed this episode's (phi_0, frame_0) .. (phi_t, frame_t); r_t = 0 when the detector missed frame t+1;
  4. (phi_t, a_t, phi_{t+1}, r_t) goes to the replay buffer, unless it would teach the dynamics model something
     false: neither phi_t nor phi_{t+1} may be filled (OnlinePhi.last_filled: a missed detection, a velocity
     reaching into a miss, or the first frame of an episode, whose velocity is unobserved), and the step must
     not be terminal (a crash step's motion is cut short by the collision, e.g. the bird stopped by the ground);
  5. the predictor is fed (phi_{t+1}, frame t+1) for the next step's prediction; its LSTM state is reset with
     the env;
  6. when the detector has missed the agent in `lost_patience` consecutive frames, the episode ends (terminated,
     info["agent_lost"]): nothing more can be recorded or rewarded there (the bird pressed against the ceiling,
     or flown off the top in a game that allows it, where a detector cannot see a clipped sprite), and each
     missed frame costs a whole-frame search. For the DQN the end is worth 0 (rewards are >= 0), so it learns
     to keep the agent in view, which is where the expert's transitions are.
The DQN sees the frame stack and r_t; the env's own reward is kept in info["env_reward"] and not used.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from vidimit.errors import InputError
from vidimit.frames import FRAME_SIZE, STACK, FrameStacker, level_offset, preprocess
from vidimit.replay import ReplayBuffer
from vidimit.reward import RewardConfig, heuristic_reward, reward_dims


@dataclass(frozen=True)
class ExplorerConfig:
    """SB3 DQN settings sized for a budget of tens of thousands of steps on a CPU.

    eps_*: epsilon-greedy from eps_start to eps_end over eps_decay_steps explorer steps (across all cycles).
    channels / features: the Q-network's CNN (Nature-DQN layer shapes with fewer channels).
    """

    learning_rate: float = 2.5e-4
    buffer_size: int = 20_000
    learning_starts: int = 1_000
    batch_size: int = 32
    gamma: float = 0.97
    train_freq: int = 8  # one gradient step per 8 env steps: the CPU cost that matters in a 10-min budget
    gradient_steps: int = 1
    target_update_interval: int = 1_000
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 20_000
    channels: tuple[int, int, int] = (16, 32, 32)
    features: int = 128
    frame_log_every: int = 50  # viewer: one explorer frame every this many steps
    lost_patience: int = 5  # end the episode after this many consecutive frames without the agent (0: never)


def epsilon(step: int, cfg: ExplorerConfig) -> float:
    """Linear epsilon schedule over the explorer's total steps."""
    frac = min(max(step, 0) / max(cfg.eps_decay_steps, 1), 1.0)
    return float(cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start))


def check_env(env: Any, env_id: str) -> int:
    """The env must have Discrete actions and render RGB frames; returns the number of actions."""
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise InputError(f"env {env_id!r} has action space {env.action_space}; vidimit learn needs Discrete actions")
    if getattr(env, "render_mode", None) != "rgb_array":
        raise InputError(f"env {env_id!r} was not made with render_mode='rgb_array'")
    return int(env.action_space.n)


def make_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None, *, require_discrete: bool = True) -> Any:
    """`gymnasium.make(env_id, render_mode="rgb_array", **env_kwargs)` with one-line InputErrors.

    `env_id` may be `module:Id` (gymnasium imports the module first) or a short name of vidimit.envs
    ("flapper"). vidimit's own envs are registered on import of vidimit.envs. The frame-stack policy needs
    a Discrete action space; a state-vector policy (`require_discrete=False`) plays any.
    """
    from vidimit.envs import make_env as _make

    env = _make(env_id, render_mode="rgb_array", **dict(env_kwargs or {}))
    if require_discrete and not isinstance(env.action_space, gym.spaces.Discrete):
        env.close()
        raise InputError(f"env {env_id!r} has action space {env.action_space}; vidimit's policy needs Discrete")
    return env


def env_made(recipe: tuple[str, Mapping[str, Any] | None, bool]) -> None:
    """Make and close the env of (env_id, env_kwargs, require_discrete): a probe that a worker process knows the
    env (vidimit.parallel.fails_there), raising what `make_env` raises there."""
    env_id, env_kwargs, require_discrete = recipe
    make_env(env_id, env_kwargs, require_discrete=require_discrete).close()


def unknown_in_workers(env_id: str, err: Exception) -> str:
    """Why a stage plays its episodes in its own process after a worker could not make its env (`env_made`)."""
    return (f"a worker process could not make env {env_id!r} ({err}); an env registered only in this process "
            "(gymnasium.register under `if __name__ == \"__main__\":`) is unknown there; register it in a "
            "module's top level")


def render_rgb(env: Any, env_id: str = "") -> np.ndarray:
    frame = env.render()
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3:
        got = f"array {frame.shape}" if isinstance(frame, np.ndarray) else type(frame).__name__
        raise InputError(f"env {env_id!r} cannot render rgb_array frames (render() gave {got})")
    return frame if frame.dtype == np.uint8 else np.clip(frame, 0, 255).astype(np.uint8)


def env_frames80(env_id: str, env_kwargs: Mapping[str, Any] | None = None, seed: int = 0, n: int = 200) -> np.ndarray:
    """[n, 80, 80] preprocessed frames of random play in a fresh env (episodes from seed, seed+1, ...): how the env
    itself renders its scene, for `vidimit.frames.level_offset`. Its own env and RNG: a run's are left untouched."""
    env = make_env(env_id, env_kwargs)
    try:
        rng = np.random.default_rng(seed)
        ep = 0
        env.reset(seed=seed)
        out = [preprocess(render_rgb(env, env_id))]
        while len(out) < n:
            _, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
            out.append(preprocess(render_rgb(env, env_id)))
            if term or trunc:
                ep += 1
                env.reset(seed=seed + ep)
    finally:
        env.close()
    return np.stack(out)


def env_level_offset(video80: Sequence[np.ndarray], env_id: str, env_kwargs: Mapping[str, Any] | None = None,
                     seed: int = 0) -> int:
    """vidimit.frames.level_offset of the videos' frames against `env_frames80` from `seed`: learn's clone and
    `bc_from_true_actions` measure it on the same probe, so a clone and its baseline get the same offset."""
    return level_offset(video80, env_frames80(env_id, env_kwargs, seed))


def env_render_size(env_id: str, env_kwargs: dict[str, Any] | None = None) -> tuple[int, int]:
    """(width, height) of the frames `env_id` renders (after a reset with seed 0)."""
    from vidimit.envs import make_env

    env = make_env(env_id, **dict(env_kwargs or {}))
    try:
        env.reset(seed=0)
        frame = render_rgb(env, env_id)
    finally:
        env.close()
    return int(frame.shape[1]), int(frame.shape[0])


class EstimatedRewardEnv(gym.Wrapper):
    """Observation: the [4, 80, 80] uint8 frame stack; reward: eq. (1); records transitions into `buffer`.

    detector: vidimit.detectors Detector; online_phi: vidimit.phi.OnlinePhi (reset / update(detection) -> [D]);
    predictor: vidimit.predictor.Predictor with context "frame"; phi_names: the phi names (for the reward dims).
    viewer: a vidimit.viewer Viewer (or None); log(metric, step, value) for per-episode figures.
    """

    def __init__(self, env: Any, detector: Any, online_phi: Any, predictor: Any, reward_cfg: RewardConfig,
                 buffer: ReplayBuffer, phi_names: tuple[str, ...], env_id: str = "", viewer: Any = None,
                 log: Callable[[str, int, float], None] | None = None, frame_log_every: int = 50,
                 lost_patience: int = 5, action_history: int = 2):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(0, 255, (STACK, FRAME_SIZE, FRAME_SIZE), np.uint8)
        self.detector, self.online_phi, self.predictor = detector, online_phi, predictor
        self.reward_cfg, self.buffer, self.env_id = reward_cfg, buffer, env_id
        self.dims = reward_dims(phi_names, reward_cfg)
        self.viewer, self.log, self.frame_log_every = viewer, log, frame_log_every
        self.lost_patience = int(lost_patience)
        self.action_history = int(action_history)  # previous actions recorded with each transition (for f)
        self._prev_actions = np.full(self.action_history, -1, np.int64)  # a_{t-1} first; -1 = before the start
        self.lost_episodes = 0
        self.stacker = FrameStacker()
        self.total_steps = 0  # env steps taken through this wrapper, all episodes
        self.episodes = 0
        self.recorded = 0
        self._reset_episode_stats()

    def _reset_episode_stats(self) -> None:
        self._ep_return, self._ep_len, self._ep_found, self._lost = 0.0, 0, 0, 0

    def _observe(self, frame: np.ndarray, first: bool) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        """-> (phi, frame stack, found, filled)."""
        det = self.detector.detect(frame)
        phi = np.asarray(self.online_phi.update(det), np.float32)
        stack = self.stacker.reset(frame) if first else self.stacker.push(frame)
        found = bool(det.found)
        self.detector_found = found
        filled = bool(getattr(self.online_phi, "last_filled", not found)) or first
        return phi, stack, found, filled

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        frame = render_rgb(self.env, self.env_id)
        self.detector.reset()
        self.online_phi.reset()
        self.predictor.reset()
        self._phi, stack, _, self._filled = self._observe(frame, first=True)
        self._pred_next = self.predictor.step(self._phi, stack[-1])
        self._prev_actions[:] = -1
        self._reset_episode_stats()
        return stack, info

    def step(self, action):
        _, env_reward, terminated, truncated, info = self.env.step(action)
        frame = render_rgb(self.env, self.env_id)
        phi_next, stack, found_next, filled_next = self._observe(frame, first=False)
        d = self.dims
        r = float(heuristic_reward(self._pred_next[d], phi_next[d], self.reward_cfg)) if found_next else 0.0
        if not self._filled and not filled_next and not terminated:
            self.buffer.add(self._phi, int(action), phi_next, r,
                            prev_actions=self._prev_actions.copy() if self.action_history else None)
            self.recorded += 1
        if self.action_history:
            self._prev_actions = np.roll(self._prev_actions, 1)
            self._prev_actions[0] = int(action)
        step = self.total_steps
        if self.viewer is not None:
            self.viewer.reward_estimated(step, r)
            if self.frame_log_every and step % self.frame_log_every == 0:
                self.viewer.explorer_frame(step, frame)
        self.total_steps += 1
        self._ep_return += r
        self._ep_len += 1
        self._ep_found += int(found_next)
        self._lost = 0 if found_next else self._lost + 1
        lost = bool(self.lost_patience) and self._lost >= self.lost_patience and not (terminated or truncated)
        if lost:
            terminated = True
            self.lost_episodes += 1
        self._filled = filled_next
        self._phi = phi_next
        self._pred_next = self.predictor.step(phi_next, stack[-1])
        if terminated or truncated:
            self.episodes += 1
            if self.log is not None:
                self.log("explorer/return", step, self._ep_return)
                self.log("explorer/episode_length", step, self._ep_len)
                self.log("explorer/found_fraction", step, self._ep_found / max(self._ep_len, 1))
            if self.viewer is not None:
                self.viewer.explorer_return(step, self._ep_return)
        info = dict(info)
        info["env_reward"] = env_reward
        info["agent_lost"] = lost
        return stack, r, terminated, truncated, info


class TrueRewardEnv(gym.Wrapper):
    """The explorer's observation (the [4, 80, 80] uint8 frame stack of the rendered frames) with the env's TRUE
    reward: the model-free baseline "DQN with the true reward" (paper Fig. 3a) sees exactly what the explorer
    sees, and only the reward differs. Nothing is recorded; there is no detector or predictor."""

    def __init__(self, env: Any, env_id: str = ""):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(0, 255, (STACK, FRAME_SIZE, FRAME_SIZE), np.uint8)
        self.env_id = env_id
        self.stacker = FrameStacker()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        return self.stacker.reset(render_rgb(self.env, self.env_id)), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        return self.stacker.push(render_rgb(self.env, self.env_id)), float(reward), terminated, truncated, info


def _small_cnn_class():
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from torch import nn

    class SmallCNN(BaseFeaturesExtractor):
        """Nature-DQN layer shapes (8x8/4, 4x4/2, 3x3/1) with fewer channels: ~3x cheaper on a CPU."""

        def __init__(self, observation_space, features_dim: int = 128, channels=(16, 32, 32)):
            super().__init__(observation_space, features_dim)
            c1, c2, c3 = channels
            n_in = observation_space.shape[0]
            self.cnn = nn.Sequential(nn.Conv2d(n_in, c1, 8, stride=4), nn.ReLU(), nn.Conv2d(c1, c2, 4, stride=2),
                                     nn.ReLU(), nn.Conv2d(c2, c3, 3, stride=1), nn.ReLU(), nn.Flatten())
            with torch.no_grad():
                n = self.cnn(torch.zeros(1, *observation_space.shape)).shape[1]
            self.linear = nn.Sequential(nn.Linear(n, features_dim), nn.ReLU())

        def forward(self, obs):
            return self.linear(self.cnn(obs))

    return SmallCNN


def quiet_logger() -> Any:
    """An SB3 logger that writes nothing and makes no folder.

    Without one, every `learn` call of an SB3 model made with verbose=0 configures a logger whose folder is a new,
    empty `SB3-<date>` directory in the system's temp dir: one per learn cycle, hundreds per run of the tests.
    The explorer still reads its TD loss from `name_to_value`, which a logger with no outputs keeps."""
    from stable_baselines3.common.logger import Logger

    return Logger(folder=None, output_formats=[])


def _budget_dqn_class():
    from stable_baselines3 import DQN

    class BudgetDQN(DQN):
        """SB3 DQN whose epsilon follows the explorer's total step count across repeated `learn` calls."""

        explorer_cfg: ExplorerConfig = ExplorerConfig()

        def _on_step(self) -> None:
            super()._on_step()
            self.exploration_rate = epsilon(self.num_timesteps, self.explorer_cfg)

    return BudgetDQN


def _progress_callback(bar: Any, log: Callable[[str, int, float], None] | None, viewer: Any, every: int = 250):
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        """Advances the tqdm bar and copies SB3's TD loss into metrics.jsonl / the viewer."""

        def _on_step(self) -> bool:
            if bar is not None:
                bar.update(1)
            n = self.model.num_timesteps
            if n % every == 0:
                loss = self.model.logger.name_to_value.get("train/loss")
                if loss is not None:
                    if log is not None:
                        log("explorer/td_loss", n, float(loss))
                    if viewer is not None:
                        viewer.explorer_td_loss(n, float(loss))
                if log is not None:
                    log("explorer/epsilon", n, float(self.model.exploration_rate))
            return True

    return Progress()


class Explorer:
    """The DQN and its wrapped env, kept across the learn loop's cycles. `explore(n)` runs n more env steps."""

    def __init__(self, env: Any, cfg: ExplorerConfig, seed: int, device: str = "cpu",
                 model_path: str | Path | None = None):
        self.env, self.cfg, self.seed = env, cfg, seed
        dqn_cls = _budget_dqn_class()
        if model_path is not None:
            try:
                self.model = dqn_cls.load(str(model_path), env=env, device=device)
            except Exception as e:
                raise InputError(f"{model_path}: not a readable explorer checkpoint ({type(e).__name__})") from None
        else:
            policy_kwargs = {"features_extractor_class": _small_cnn_class(),
                             "features_extractor_kwargs": {"features_dim": cfg.features, "channels": cfg.channels},
                             "net_arch": [64]}
            self.model = dqn_cls(
                "CnnPolicy", env, learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
                learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, gamma=cfg.gamma,
                train_freq=cfg.train_freq, gradient_steps=cfg.gradient_steps,
                target_update_interval=cfg.target_update_interval, exploration_initial_eps=cfg.eps_start,
                exploration_final_eps=cfg.eps_end, policy_kwargs=policy_kwargs, seed=seed, device=device, verbose=0)
        self.model.explorer_cfg = cfg
        self.model.exploration_rate = epsilon(self.model.num_timesteps, cfg)
        self.model.set_logger(quiet_logger())  # a loaded model has none of its own (SB3 does not save it)

    @property
    def steps(self) -> int:
        return int(self.model.num_timesteps)

    def explore(self, n_steps: int, log: Callable[[str, int, float], None] | None = None, viewer: Any = None,
                progress: bool = True, desc: str = "explore") -> None:
        from tqdm import tqdm

        with tqdm(total=n_steps, desc=desc, unit="step", disable=not progress, leave=False, mininterval=0.5) as bar:
            self.model.learn(total_timesteps=int(n_steps), reset_num_timesteps=False,
                             callback=_progress_callback(bar, log, viewer), log_interval=None)

    def save(self, path: str | Path) -> None:
        """The DQN's weights and counters (not its frame replay, which is refilled after a resume)."""
        from vidimit.runs import atomic_path

        with atomic_path(path, suffix=".zip") as tmp:
            self.model.save(str(tmp), exclude=["explorer_cfg"])
