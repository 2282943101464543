"""Continuous actions from state demonstrations (paper 2.2, eq. 4; experiments 3.1 and 3.2).

The discrete pipeline infers one action per expert pair by trying every action through the dynamics model.
With continuous actions the policy itself is the encoder: its action for s_t goes through the FROZEN dynamics
f and the policy is trained to make f(phi_t, pi(s_t)) land on the expert's phi_{t+1} (eq. 4, first term),
by back-propagating through f. Algorithm 1 alternates this with fits of f on what a model-free explorer (DDPG,
stable-baselines3) met in the env, `switching_frequency` explorer episodes apart. The policy and the DDPG
actor are ONE network: the model-based update writes into the actor, as in the paper (3.2: "the same policy
network for both model-based and model-free policy").

Shared stages (not forked): vidimit.dynamics (f, one hidden layer), vidimit.predictor (LSTM, context="state"),
vidimit.reward (eq. 1), vidimit.replay (reward-prioritised buffer). One-shot transfer (`dynamics=RUN/dynamics.pt`):
f is loaded, frozen, and only eq. 4 runs: no predictor, no exploration.

Entry point for `vidimit learn DEMOS.npz`: `learn_demos_command` (run folder and checks), which calls
`learn_from_demos(demo_paths, out_dir, cfg, seed, device, resume, viewer)`. The policy MLP and its training steps
(eq. 4, gradient inference, BC) are vidimit.mlp_policy; DDPG's env wrapper is vidimit.ddpg_explorer.
Run folder: config.json, policy.pt (an MLP checkpoint, `mlp_policy.load_mlp_policy`), dynamics.pt, predictor.pt
(when explored with the estimated reward), metrics.jsonl, curve.json (eval return against explorer episodes),
summary.json.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.ddpg_explorer import copy_actor_into_policy, copy_policy_into_actor, explorer_env_class
from vidimit.demos import StateDemos, load_demo_files
from vidimit.errors import InputError
from vidimit.mlp_policy import (
    expert_pairs,
    make_policy,
    model_based_update,
    phi_error,
    save_mlp_policy,
    state_stats,
)

EVAL_SEED = 10_000  # evaluation episodes use reset seeds EVAL_SEED + i: never a demo's seed (demos start at 0)


@dataclass(frozen=True)
class ContinuousConfig:
    """Algorithm 1 for continuous actions. Defaults: the paper's obstacle-avoider settings (3.2).

    policy_hidden: MLP widths, shared by the model-based policy and the DDPG actor (and the critic).
    dynamics_hidden: units of f's one hidden layer (paper: 8). dynamics_steps: Adam steps per refit (warm start);
    dynamics_first_steps: the first fit; dynamics_final_steps: the last fit on the whole buffer (the saved f).
    cycles: Algorithm 1 iterations k; switching_frequency: explorer episodes per cycle (paper: 5).
    mb_steps/mb_batch/mb_lr: eq. 4 updates per cycle (one-shot: `oneshot_steps` at `oneshot_lr`, cosine-annealed).
    reward: "estimated" (eq. 1 from the predictor) or "true" (the env's reward, reacher experiment 3.1).
    ddpg_noise: std of DDPG's Gaussian action noise, in half-widths of the action box (wide: f needs to see
    small and large actions alike).
    reward_sigma: eq. 1's sigma in phi units; None = half the expert's median per-step phi change.
    mb_updates: False = DDPG alone (the baseline of Figure 3b), same loop otherwise.
    mb_min_transitions: no f fit / eq. 4 update before the buffer holds this many transitions (an f fit on a
    handful of episodes points the policy the wrong way, and the shared actor then costs DDPG episodes).
    dynamics: path of a frozen dynamics checkpoint -> one-shot transfer (no predictor, no exploration).
    val_fraction: demo episodes held out (paper: 800 / 200) for the reported errors.
    eval_episodes: test episodes after each cycle (the curve) and `final_eval_episodes` at the end.
    max_episode_steps: evaluation (and explorer) episode length (None: the env's own).
    explore_episode_steps: explorer episode length; None = 1.5 x the longest demo (at most the env's own).
    env_id, env_kwargs: override the env stored in the demos file (None: the demos' own).
    final_mb_steps: Algorithm 1 ends with this many eq. 4 steps through the final f (annealed, at oneshot_lr);
    None = oneshot_steps with the estimated reward, 0 with the true reward (`final_mb_steps(cfg)`).
    leash_margin: with the estimated reward, an explorer episode ends (terminated) as soon as phi leaves the
    box the expert's phi spans, widened by this fraction of its range on each side (None: never). Outside
    it f is never used (eq. 4 evaluates it at expert states only), and the heuristic reward is not to be
    trusted there: the predictor, which never saw the expert there, finds motion along an arena wall
    predictable, so unleashed DDPG learns to slide along walls and fills the buffer with clipped motion
    (39% of it on the obstacle avoider) that f's 8 units then spend themselves on. Ending the episode there
    costs the explorer its future (positive) reward, which is the incentive to stay. Not applied with the
    true reward (an early end could then be a reward of its own).
    """

    policy_hidden: tuple[int, ...] = (64, 64)
    dynamics_hidden: int = 8
    dynamics_steps: int = 600
    dynamics_first_steps: int = 2000
    dynamics_final_steps: int = 4000
    cycles: int = 40
    switching_frequency: int = 5
    mb_steps: int = 200
    mb_batch: int = 256
    mb_lr: float = 1e-3
    oneshot_steps: int = 20000
    oneshot_lr: float = 2e-3
    reward: str = "estimated"
    reward_k: float = 1.0
    reward_sigma: float | None = None
    mb_updates: bool = True
    mb_min_transitions: int = 1000
    predictor_steps: int = 600
    ddpg_lr: float = 1e-3
    ddpg_noise: float = 0.5
    ddpg_batch: int = 256
    ddpg_learning_starts: int = 200
    ddpg_gamma: float = 0.98
    replay_alpha: float = 0.6
    dynamics: str | None = None
    val_fraction: float = 0.2
    eval_episodes: int = 5
    final_eval_episodes: int = 50
    max_episode_steps: int | None = None
    explore_episode_steps: int | None = None
    env_id: str | None = None
    env_kwargs: dict[str, Any] | None = None
    leash_margin: float | None = 0.05
    final_mb_steps: int | None = None

    def __post_init__(self) -> None:
        if self.reward not in ("estimated", "true"):
            raise InputError(f"reward must be 'estimated' or 'true', got {self.reward!r}")
        if self.switching_frequency < 1 or self.cycles < 0:
            raise InputError("switching_frequency must be >= 1 and cycles >= 0")


PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    # a few minutes on 2 cores
    "quick": {"cycles": 10, "dynamics_first_steps": 1000, "dynamics_steps": 300, "dynamics_final_steps": 2000,
              "mb_steps": 150,
              "oneshot_steps": 6000, "predictor_steps": 200, "final_eval_episodes": 20},
    # seconds: tests
    "tiny": {"cycles": 2, "switching_frequency": 2, "dynamics_first_steps": 200, "dynamics_steps": 50,
             "dynamics_final_steps": 100,
             "mb_steps": 30, "oneshot_steps": 150, "predictor_steps": 20, "eval_episodes": 1,
             "final_eval_episodes": 3, "ddpg_learning_starts": 20, "max_episode_steps": 60},
}


def final_mb_steps(cfg: ContinuousConfig) -> int:
    """Steps of the closing eq. 4 fit of Algorithm 1: `cfg.final_mb_steps`, or by default `oneshot_steps` with
    the estimated reward (imitation: the policy should end as the model-based fit) and none with the true reward
    (there DDPG may improve on the expert, and the shared actor is left as the loop made it)."""
    if cfg.final_mb_steps is not None:
        return int(cfg.final_mb_steps)
    return cfg.oneshot_steps if cfg.reward == "estimated" else 0


def preset(name: str = "default", **overrides: Any) -> ContinuousConfig:
    """A named preset ("default", "quick", "tiny") with field overrides (e.g. from `--set K=V`)."""
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    fields = set(ContinuousConfig.__dataclass_fields__)
    bad = sorted(set(overrides) - fields)
    if bad:
        raise InputError(f"unknown continuous setting(s) {', '.join(bad)}; known: {', '.join(sorted(fields))}")
    kw = {**PRESETS[name], **overrides}
    if "policy_hidden" in kw:
        kw["policy_hidden"] = tuple(int(h) for h in kw["policy_hidden"])
    return ContinuousConfig(**kw)


# ----------------------------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------------------------
def make_env(env_id: str, env_kwargs: dict[str, Any] | None = None, max_episode_steps: int | None = None,
             render_mode: str | None = None):
    """vidimit.envs.make_env (one-line InputErrors) with an optional time limit."""
    from vidimit.envs import make_env as _make

    kw = dict(env_kwargs or {})
    if max_episode_steps is not None:
        kw["max_episode_steps"] = int(max_episode_steps)
    return _make(env_id, render_mode=render_mode, **kw)


def rollout_returns(act: Callable[[Any, np.ndarray], np.ndarray], env_id: str, env_kwargs: dict[str, Any] | None,
                    episodes: int, seed: int = EVAL_SEED, max_episode_steps: int | None = None,
                    viewer=None) -> dict[str, Any]:
    """Play `act(env, obs) -> action` for `episodes` episodes (reset seeds seed + i); the true returns.

    Works for the expert (`heuristic`), a policy (`lambda env, o: policy.act(o)`) or anything alike, so the
    table's three rows are measured by the same code on the same seeds.
    """
    env = make_env(env_id, env_kwargs, max_episode_steps)
    returns, lengths, collisions, arrivals = [], [], 0, 0
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        ret, n = 0.0, 0
        while True:
            obs, r, term, trunc, info = env.step(act(env, obs))
            ret += float(r)
            n += 1
            if term or trunc:
                break
        returns.append(ret)
        lengths.append(n)
        collisions += int(bool(info.get("collided", False)))
        arrivals += int(bool(info.get("arrived", False)))
        if viewer is not None:
            viewer.eval_return(i, ret)
    env.close()
    return {"mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
            "returns": [float(r) for r in returns], "mean_length": float(np.mean(lengths)),
            "collisions": collisions, "arrivals": arrivals, "episodes": episodes}


def policy_actor(policy) -> Callable[[Any, np.ndarray], np.ndarray]:
    return lambda env, obs: policy.act(obs)


# ----------------------------------------------------------------------------------------------------------------
# Algorithm 1 and one-shot transfer
# ----------------------------------------------------------------------------------------------------------------
def _auto_sigma(phis: Sequence[np.ndarray]) -> float:
    steps = np.concatenate([np.linalg.norm(np.diff(p, axis=0), axis=1) for p in phis])
    return float(max(0.5 * np.median(steps), 1e-3))


def _check_state_width(env, demos: StateDemos) -> None:
    if env.observation_space.shape != (demos.state_dim,):
        raise InputError(f"{demos.source}: states have {demos.state_dim} columns, but env {demos.env_id} "
                         f"{demos.env_kwargs} observes {env.observation_space.shape}")


def demos_for_run(demos: StateDemos, cfg: ContinuousConfig) -> StateDemos:
    """The demos with `cfg`'s env override applied, checked against that env (it must exist and observe states
    as wide as the demos'), so `vidimit learn` can refuse them before it makes or replaces a run folder."""
    if cfg.env_id is not None or cfg.env_kwargs is not None:
        demos = replace(demos, env_id=cfg.env_id or demos.env_id,
                        env_kwargs=cfg.env_kwargs if cfg.env_kwargs is not None else demos.env_kwargs)
    if not demos.env_id:
        raise InputError(f"{demos.source}: no env_id in the demos file; it is needed to explore and evaluate")
    env = make_env(demos.env_id, demos.env_kwargs)
    try:
        _check_state_width(env, demos)
    finally:
        env.close()
    return demos


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode indices (train, validation), shuffled by seed; validation gets round(val_fraction * n) (>= 1 if n>1)."""
    perm = np.random.default_rng(seed).permutation(n)
    n_val = min(max(round(val_fraction * n), 1 if n > 1 else 0), n - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def run_algorithm1(demos: StateDemos, cfg: ContinuousConfig, seed: int, *, log: Callable[[str, int, float], None],
                   viewer=None, dynamics=None, progress: bool = False) -> dict[str, Any]:
    """Algorithm 1 with DDPG: predictor (if reward="estimated"), then `cycles` x [explore `switching_frequency`
    episodes, fit f on the replay buffer, eq. 4 update of the shared actor], evaluating after each cycle.

    `dynamics` given: frozen, one-shot transfer (eq. 4 only). Returns a dict with policy, dynamics, predictor,
    curve ([(explorer episodes, eval mean return)]) and figures.
    """
    import torch
    from tqdm import tqdm

    from vidimit.dynamics import DynamicsConfig, train_dynamics
    from vidimit.explorer import quiet_logger
    from vidimit.replay import ReplayBuffer, ReplayConfig

    rng = np.random.default_rng(seed)
    tr_idx, val_idx = split_episodes(len(demos.states), cfg.val_fraction, seed)
    train, val = demos.subset(tr_idx), demos.subset(val_idx)
    s_tr, p_tr, n_tr = expert_pairs(train.states, demos.phi_slice)
    s_va, p_va, n_va = expert_pairs(val.states, demos.phi_slice)
    env = make_env(demos.env_id, demos.env_kwargs, cfg.max_episode_steps)
    explore_steps = cfg.explore_episode_steps
    if explore_steps is None and cfg.max_episode_steps is None:
        # the expert never needed more than T_max steps; exploring much longer mostly leaves the explorer
        # pressed against a wall, and f would spend its few units on the wall instead of the open arena
        env_limit = env.spec.max_episode_steps if env.spec is not None else None
        explore_steps = math.ceil(1.5 * max(len(ep) - 1 for ep in demos.states))
        explore_steps = min(explore_steps, env_limit) if env_limit else explore_steps
    _check_state_width(env, demos)
    A = int(env.action_space.shape[0])
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    mean, std = state_stats(train.states)
    policy = make_policy(demos.state_dim, A, cfg.policy_hidden, mean, std, low, high, seed)
    out: dict[str, Any] = {"policy": policy, "predictor": None, "curve": [], "train_episodes": len(tr_idx),
                           "val_episodes": len(val_idx)}

    if dynamics is not None:  # one-shot transfer: f frozen, no exploration
        if dynamics.action_dim != A:
            raise InputError(f"dynamics checkpoint takes {dynamics.action_dim}-D actions; env has {A}-D actions")
        try:
            loss = model_based_update(policy, dynamics, s_tr, p_tr, n_tr, cfg.oneshot_steps, cfg.mb_batch,
                                      cfg.oneshot_lr, rng, log=log, progress=progress, desc="one-shot eq. 4")
        except KeyboardInterrupt:
            out.update(interrupted=True, dynamics=dynamics)
            env.close()
            return out
        out.update(dynamics=dynamics, mb_loss=loss, val_phi_rmse=phi_error(policy, dynamics, s_va, p_va, n_va))
        log("policy/val_phi_rmse", cfg.oneshot_steps, out["val_phi_rmse"])
        env.close()
        return out

    from stable_baselines3 import DDPG
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes
    from stable_baselines3.common.noise import NormalActionNoise

    predictor, reward_cfg, reward_idx, leash = None, None, None, None
    if cfg.reward == "estimated":
        from vidimit.predictor import PredictorConfig, train_predictor
        from vidimit.reward import RewardConfig

        pcfg = PredictorConfig(context="state", steps=cfg.predictor_steps, error_dims=None,
                               eval_every=max(cfg.predictor_steps // 5, 1), val_fraction=cfg.val_fraction)
        # the predictor's own 80/20 split is by trajectory too; it sees all demos and validates on its 20%
        phis = demos.phis()
        predictor = train_predictor(phis, [s.astype(np.float32) for s in demos.states], pcfg, seed,
                                    names=demos.phi_names, log=log, progress=progress)
        sigma = cfg.reward_sigma if cfg.reward_sigma is not None else _auto_sigma(phis)
        reward_cfg = RewardConfig(k=cfg.reward_k, sigma=sigma, dims=None)
        reward_idx = np.arange(len(demos.phi_names))
        out["predictor"], out["reward_sigma"] = predictor, sigma
        if cfg.leash_margin is not None:  # the box the expert's phi spans, widened by the margin
            allphi = np.concatenate(phis)
            lo, hi = allphi.min(0), allphi.max(0)
            leash = (lo - cfg.leash_margin * (hi - lo), hi + cfg.leash_margin * (hi - lo))

    buffer = ReplayBuffer(ReplayConfig(alpha=cfg.replay_alpha if predictor is not None else 0.0))
    if explore_steps is not None:
        env.close()
        env = make_env(demos.env_id, demos.env_kwargs, explore_steps)
    wrapped = explorer_env_class()(env, demos.phi_slice, mean, std, buffer, predictor, reward_cfg, reward_idx,
                                           leash=leash)
    noise = NormalActionNoise(np.zeros(A), cfg.ddpg_noise * (high - low) / 2.0)
    ddpg = DDPG("MlpPolicy", wrapped, learning_rate=cfg.ddpg_lr, batch_size=cfg.ddpg_batch, gamma=cfg.ddpg_gamma,
                learning_starts=cfg.ddpg_learning_starts, action_noise=noise, seed=seed, device="cpu", verbose=0,
                policy_kwargs={"net_arch": {"pi": list(cfg.policy_hidden), "qf": list(cfg.policy_hidden)}})
    ddpg.set_logger(quiet_logger())
    # the shared network starts as the DDPG actor's initial weights (identical layout; the state is
    # standardised by the wrapper for DDPG and inside the policy for everyone else)
    copy_actor_into_policy(policy, ddpg)
    mb_opt = torch.optim.Adam(policy.parameters(), lr=cfg.mb_lr)
    dcfg = DynamicsConfig(hidden=cfg.dynamics_hidden, steps=cfg.dynamics_first_steps)
    dyn = None
    try:
        for k in tqdm(range(cfg.cycles), desc="cycles", disable=not progress):
            # 4: explore (DDPG learns from its reward as it goes)
            ddpg.learn(total_timesteps=10**9, reset_num_timesteps=False,
                       callback=StopTrainingOnMaxEpisodes(cfg.switching_frequency))
            n_eps = len(wrapped.episode_returns)
            for j, (ret, est) in enumerate(zip(wrapped.episode_returns[-cfg.switching_frequency:],
                                               wrapped.estimated_returns[-cfg.switching_frequency:], strict=True)):
                ep = n_eps - cfg.switching_frequency + j
                log("explorer/true_return", ep, ret)
                log("explorer/estimated_return", ep, est)
                if viewer is not None:
                    viewer.explorer_return(ep, ret)
            copy_actor_into_policy(policy, ddpg)
            if cfg.mb_updates and len(buffer) >= cfg.mb_min_transitions:
                # 5: fit f on the replay buffer (warm start after the first fit; prioritised by estimated reward)
                tr = buffer.as_transitions()
                warm = replace(dcfg, steps=cfg.dynamics_steps, lr=dcfg.lr * 0.3)  # a refit, not a fresh start
                dyn = train_dynamics(tr, dcfg if dyn is None else warm, seed + k,
                                     model=dyn, names=demos.phi_names, sample_p=buffer.probabilities(), log=log,
                                     step0=k * 10_000)
                # 6: eq. 4 on the expert pairs, f frozen; written back into the DDPG actor
                loss = model_based_update(policy, dyn, s_tr, p_tr, n_tr, cfg.mb_steps, cfg.mb_batch, cfg.mb_lr, rng,
                                          optimizer=mb_opt, log=log, step0=k * cfg.mb_steps)
                copy_policy_into_actor(policy, ddpg)
                val_err = phi_error(policy, dyn, s_va, p_va, n_va)
                log("policy/val_phi_rmse", n_eps, val_err)
                if viewer is not None:
                    viewer.policy_loss(k, loss)
            ev = rollout_returns(policy_actor(policy), demos.env_id, demos.env_kwargs, cfg.eval_episodes, EVAL_SEED,
                                 cfg.max_episode_steps)
            out["curve"].append((n_eps, ev["mean_return"]))
            log("eval/return", n_eps, ev["mean_return"])
            if viewer is not None:
                viewer.scalar("eval/return", n_eps, ev["mean_return"])
    except KeyboardInterrupt:
        # Ctrl-C: hand back what the cycles made so far (the shared actor, the last f); learn_from_demos saves
        # them so the run folder can be evaluated, and re-raises
        out.update(interrupted=True, dynamics=dyn, explorer_episodes=len(wrapped.episode_returns),
                   replay_size=len(buffer), leashed_episodes=wrapped.leashed)
        env.close()
        return out
    if len(buffer) >= 2:
        # the f this run leaves behind (for one-shot transfer) gets one last, full-length fit on the whole buffer;
        # DDPG alone (mb_updates False) still leaves an f of what it explored
        dyn = train_dynamics(buffer.as_transitions(), replace(dcfg, steps=cfg.dynamics_final_steps), seed, model=dyn,
                             names=demos.phi_names, sample_p=buffer.probabilities(), log=log, step0=10**7)
    polish = final_mb_steps(cfg)
    if polish and cfg.mb_updates and dyn is not None:
        # Algorithm 1's output is the model-based policy: one last eq. 4 fit through the final f, from fresh
        # weights and annealed, exactly as a one-shot transfer with this f would fit it. Without it the policy is
        # whatever DDPG's last updates on the heuristic reward left: on the one-obstacle task (expert 170.5, BC
        # 148.2 / 134.0 at seeds 0 / 1) that was 37.8 / 98.2; the fit from the actor's weights gave 114.2 /
        # 131.5, from fresh weights 143.9 / 127.1
        fresh = make_policy(demos.state_dim, A, cfg.policy_hidden, mean, std, low, high, seed)
        policy.load_state_dict(fresh.state_dict())
        out["polish_mb_loss"] = model_based_update(policy, dyn, s_tr, p_tr, n_tr, polish, cfg.mb_batch,
                                                   cfg.oneshot_lr, rng, log=log, step0=10**7, progress=progress,
                                                   desc="final eq. 4 fit")
    out.update(dynamics=dyn, explorer_episodes=len(wrapped.episode_returns), replay_size=len(buffer), ddpg=ddpg,
               leashed_episodes=wrapped.leashed,
               buffer=buffer, explore_episode_steps=explore_steps)
    if dyn is not None:
        out["val_phi_rmse"] = phi_error(policy, dyn, s_va, p_va, n_va)
    env.close()
    return out


def learn_from_demos(demo_paths: Sequence[str | Path], out_dir: str | Path, cfg: ContinuousConfig | None = None,
                     seed: int = 0, device: str = "cpu", resume: bool = False, viewer=None,
                     progress: bool = True) -> dict[str, Any]:
    """`vidimit learn DEMOS.npz ...`: Algorithm 1 on state demos, or one-shot transfer with `cfg.dynamics`.

    out_dir must exist (the CLI's check_output_dir). device: only "cpu" (these nets are tiny). resume: a finished
    run (summary.json present) is returned as it is; an unfinished one is started again from scratch.
    Returns the summary dict (also written to out_dir/summary.json).
    """
    import torch

    from vidimit.dynamics import load_dynamics, save_dynamics
    from vidimit.runs import MetricsLog, atomic_write_json

    cfg = cfg or ContinuousConfig()
    run = Path(out_dir)
    run.mkdir(parents=True, exist_ok=True)
    if resume and (run / "summary.json").is_file():
        return json.loads((run / "summary.json").read_text())
    (run / "state.json").unlink(missing_ok=True)  # an interrupted run's note; this run starts it again
    if device != "cpu":
        raise InputError(f"continuous learning runs on the CPU (tiny MLPs); got --device {device}")
    # learning never sees the actions
    demos = demos_for_run(load_demo_files([str(p) for p in demo_paths]).without_actions(), cfg)
    frozen = load_dynamics(cfg.dynamics, names=demos.phi_names) if cfg.dynamics else None
    # one thread: these nets are tiny (a batch of 256 through (64, 64)), so a second thread only adds
    # synchronisation, and on a busy machine spinning threads make every step many times slower
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    atomic_write_json(run / "config.json", {"kind": "state_demos", "demos": [str(p) for p in demo_paths],
                                            "env_id": demos.env_id, "env_kwargs": demos.env_kwargs,
                                            "phi_names": list(demos.phi_names),
                                            "phi_slice": demos.phi_slice.tolist(), "seed": seed,
                                            "continuous": asdict(cfg)})
    metrics = MetricsLog(run / "metrics.jsonl")

    def log(metric: str, step: int, value: float) -> None:
        metrics.log(metric, value, step)
        if viewer is not None:
            viewer.scalar(metric, step, value)

    try:
        res = run_algorithm1(demos, cfg, seed, log=log, viewer=viewer, dynamics=frozen, progress=progress)
    finally:
        metrics.close()
    policy = res["policy"]
    meta = {"env_id": demos.env_id, "env_kwargs": demos.env_kwargs, "phi_names": list(demos.phi_names),
            "phi_slice": demos.phi_slice.tolist(), "state_dim": demos.state_dim}
    save_mlp_policy(run / "policy.pt", policy, meta)
    if res.get("dynamics") is not None and frozen is None:
        save_dynamics(run / "dynamics.pt", res["dynamics"])
    if res.get("predictor") is not None:
        from vidimit.predictor import save_predictor

        save_predictor(run / "predictor.pt", res["predictor"])
    if res.get("interrupted"):
        # a usable folder: the policy (and f) as they were, a state.json that says so, no summary.json (so
        # --resume starts again instead of calling this run finished)
        state = {"interrupted": True, "explorer_episodes": res.get("explorer_episodes", 0), "curve": res["curve"],
                 "has_dynamics": (run / "dynamics.pt").is_file()}
        atomic_write_json(run / "state.json", state)
        raise KeyboardInterrupt
    ev = rollout_returns(policy_actor(policy), demos.env_id, demos.env_kwargs, cfg.final_eval_episodes, EVAL_SEED,
                         cfg.max_episode_steps, viewer=viewer)
    summary = {
        "kind": "state_demos", "mode": "one-shot" if frozen is not None else "algorithm1",
        "env_id": demos.env_id, "env_kwargs": demos.env_kwargs, "demo_episodes": len(demos.states),
        "train_episodes": res["train_episodes"], "val_episodes": res["val_episodes"],
        "dynamics": cfg.dynamics, "explorer_episodes": res.get("explorer_episodes", 0),
        "explorer_leashed_episodes": res.get("leashed_episodes", 0),
        "val_phi_rmse": res.get("val_phi_rmse"), "eval_mean_return": ev["mean_return"],
        "eval_std_return": ev["std_return"], "eval_episodes": ev["episodes"], "eval_collisions": ev["collisions"],
        "eval_arrivals": ev["arrivals"], "curve": res["curve"], "reward_sigma": res.get("reward_sigma"),
        "seed": seed,
    }
    summary = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in summary.items()}
    atomic_write_json(run / "summary.json", summary)
    return summary


def learn_demos_command(inputs: Sequence[str], *, resume: str | None = None, out: str | None = None,
                        force_new: bool = False, env: str | None = None, env_kwargs: Sequence[str] | None = None,
                        seed: int | None = None, steps: int | None = None, device: str | None = None,
                        preset_name: str | None = None, settings: Sequence[str] | None = None,
                        dynamics: str | None = None, progress: bool = True,
                        open_viewer: Callable[[Path, str], Any] | None = None) -> dict[str, Any]:
    """`vidimit learn DEMOS.npz [--dynamics RUN/dynamics.pt] [--out RUN] [--seed S] [--preset P] ...`.

    Called by vidimit.learn.learn_command when every input is a `.npz` (several files are one demo set) or the
    run to resume is a demos run. With `dynamics` the dynamics model is loaded frozen and the policy is learned
    by eq. 4 alone (one-shot transfer: no predictor, no exploration). `env` / `env_kwargs` override the env
    stored in the demos file. The demos and the env are checked before a run folder is made (or --force-new
    replaces one). Prints the summary table and returns the summary.
    """
    from vidimit.runs import new_run_dir, parse_kv, read_run_config

    if steps is not None:
        raise InputError("--steps does not apply to state demos (the explorer budget is cycles x switching "
                         "frequency episodes); use --preset quick|tiny or --set cycles=N")
    if resume:
        run = Path(resume)
        d = read_run_config(run)
        try:
            inputs, run_seed = d["demos"], int(d.get("seed", 0))
            cc = d["continuous"]
            cfg = ContinuousConfig(**{**cc, "policy_hidden": tuple(cc["policy_hidden"])})
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{run / 'config.json'}: corrupt run config ({type(e).__name__}: {e})") from None
    else:
        inputs = [str(p) for p in inputs]
        demos = load_demo_files(inputs)  # a bad file fails here, before a run folder is made
        overrides = dict(parse_kv(list(settings or [])))
        if dynamics:
            overrides["dynamics"] = str(dynamics)
        cfg = preset(preset_name or "default", **overrides)
        if cfg.dynamics:  # check the checkpoint against the demos' phi before making a folder
            from vidimit.dynamics import load_dynamics

            load_dynamics(cfg.dynamics, names=demos.phi_names)
        run_seed = int(seed) if seed is not None else 0
    if env:
        cfg = replace(cfg, env_id=env)
    if env_kwargs:
        cfg = replace(cfg, env_kwargs=dict(parse_kv(list(env_kwargs))))
    if not resume:  # the env must take these states before a run folder is made (or --force-new replaces one)
        demos_for_run(demos, cfg)
        run = new_run_dir(out, force_new)
    from vidimit.viewer import NullViewer

    viewer = open_viewer(run, "run") if open_viewer is not None else NullViewer()
    try:
        s = learn_from_demos(inputs, run, cfg, seed=run_seed, device=device or "cpu", resume=bool(resume),
                             viewer=viewer, progress=progress)
    except KeyboardInterrupt:
        import sys

        saved = (run / "policy.pt").is_file() and (run / "state.json").is_file()
        sys.stderr.write(f"\nvidimit learn: interrupted; {run} " + (
            f"has the policy as it was (vidimit evaluate {run}); " if saved else "has no policy yet; ")
            + f"`vidimit learn --resume {run}` starts it again\n")
        raise
    finally:
        viewer.close()
    print(format_summary(s, run))
    return s


def format_summary(s: dict[str, Any], run: str | Path = "") -> str:
    """summary.json of a state-demos run as the table `vidimit learn DEMOS.npz` prints."""
    rows = [("run folder", str(run)), ("mode", f"{s['mode']} on {s['env_id']} {s['env_kwargs'] or ''}".rstrip()),
            ("demo episodes", f"{s['demo_episodes']} ({s['train_episodes']} train / {s['val_episodes']} validation)")]
    if s["mode"] == "one-shot":
        rows.append(("dynamics", f"{s['dynamics']} (frozen; no exploration)"))
    else:
        rows.append(("explorer", f"{s['explorer_episodes']} episodes"
                                 f" ({s.get('explorer_leashed_episodes', 0)} ended by the leash)"))
    if s.get("val_phi_rmse") is not None:
        rows.append(("val phi rmse", f"{s['val_phi_rmse']:.4f} (|f(phi, pi(s)) - next phi| on validation demos)"))
    ret = f"{s['eval_mean_return']:.1f} ± {s['eval_std_return']:.1f} over {s['eval_episodes']} test episodes"
    extra = []
    if s.get("eval_collisions") or s.get("eval_arrivals"):
        extra = [f"collisions {s['eval_collisions']}", f"arrivals {s['eval_arrivals']}"]
    rows.append(("test return", ret + (f" ({', '.join(extra)})" if extra else "")))
    rows.append(("policy", str(Path(run) / "policy.pt")))
    from vidimit.runs import format_rows

    return format_rows(rows)
