"""Algorithm 1 of the paper: imitation from expert videos that carry no actions, as ONE loop (`learn`).

    1. detect the agent in every expert video -> Track -> phi (vidimit.detectors, vidimit.phi)
    2. fit the next-phi predictor on the experts' (phi, frame) histories             (vidimit.predictor)
    3. for cycle k = 1, 2, ...:
         explore `steps_per_cycle` env steps with DQN on the estimated reward         (vidimit.explorer, .reward)
             -> (phi, a, phi', r) into the prioritised replay buffer                  (vidimit.replay)
         fit the dynamics f(phi, a) -> phi' on the buffer (warm start)                (vidimit.dynamics)
             (the first fit chooses how many previous actions f also sees: 0 unless the controls lag)
         infer the experts' actions a*_t = argmin_a |phi_{t+1} - f(phi_t, a)|         (vidimit.inference)
             (with an action history: the sequence that minimises the summed errors, by Viterbi)
         train the CNN policy on (expert frames, a*) when it is time                   (vidimit.policy)
       until the env-step budget is spent, or the inferred actions stop changing
       (fewer than `converge_tol` of them changed for `converge_patience` cycles in a row).

`learn` is that loop, top to bottom, and each of its steps is a function below it with the step's name:
open_env, read_experts, fit_predictor, make_explorer, then per cycle explore, fit_dynamics, infer_expert_actions,
log_inference, save_cycle, clone_policy, and at the end log_inferred_actions and summarise. The run folder's
resume state and checkpoint commit are vidimit.runs'; reading the expert videos is vidimit.expert_data's.

`steps_per_cycle` is the paper's switching frequency between the model-free and model-based parts. The policy
does not feed back into exploration (the explorer is its own DQN, as in the paper), so training it every cycle
would only cost time: by default (`policy_every = 0`) it is trained once, after the last cycle, on the final
inferred actions; `policy_every = k` also trains it every k cycles.

The run folder (see README): config.json (resolved), tracks/, predictor.pt, dynamics.pt, policy.pt,
inferred/<stem>.npz, metrics.jsonl, plots/*.png, summary.json, run.rrd (viewer), and for --resume:
state.json (the last completed stage / cycle; written last, atomically) and checkpoint/ (the replay buffer and
the explorer of that cycle). Every file is written atomically, so a Ctrl-C at any point leaves the files of the
last completed cycle; `learn(..., resume=True)` goes on from there. A resumed run is complete and valid, but
not bit-identical to an uninterrupted one (the DQN's own frame replay and the env's episode restart).

Learning never reads truth/ (nor the env's `info`): phi comes from the detector on frames only.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.dynamics import DynamicsConfig
from vidimit.errors import InputError
from vidimit.expert_data import ExpertVideo, load_experts
from vidimit.explorer import ExplorerConfig
from vidimit.inference import InferenceConfig
from vidimit.phi import PhiConfig
from vidimit.policy import PolicyConfig
from vidimit.predictor import PredictorConfig
from vidimit.refine import RefineConfig, judged, z_level
from vidimit.replay import ReplayConfig
from vidimit.reward import RewardConfig
from vidimit.runs import (
    MetricsLog,
    atomic_path,
    atomic_save_npz,
    atomic_write_json,
    commit_checkpoint,
    format_rows,
    load_npz,
    new_run_dir,
    parse_kv,
    read_metrics,
    read_run_config,
    resume_state,
    write_state,
)

DEFAULT_ENV = "vidimit/Flapper-v0"
LEARN_FORMAT = 1
REFINE_FILE = "refine.json"  # refine's figures; written when refine has finished
SUREST_DIR = "surest"  # the f and inferred actions of the cycle whose inference was surest so far


@dataclass(frozen=True)
class LearnConfig:
    """Everything `learn` does, resolved and written to RUN/config.json.

    budget_steps: total explorer env steps (<= 50,000 by the issue; the default finishes in ~10 min on 2 cores).
    steps_per_cycle: explorer steps between two model-based updates (the switching frequency).
    policy_every: also train the policy every k cycles (0: only after the last cycle).
    converge_tol / converge_patience / min_cycles: stop once the inferred actions change on fewer than
    converge_tol of the steps for converge_patience consecutive cycles (and at least min_cycles ran).
    min_confidence: inferred actions whose margin (phi units) is below this are left out of policy training.
    threads: torch CPU threads (1 keeps results reproducible and leaves a core for the env and detector).
    frame_stride: video frames per env step (a 60 fps capture of a game that steps at 15: 4); 0 finds it from
    the videos' repeated pictures, checked against the env's own frames (vidimit.stride).
    match_levels: the policy sees the env's frames at the videos' grey levels (a codec shifts them; `at_env_levels`:
    its input mean moves by vidimit.frames.level_offset, refine's expert samples by the same); the predictor sees
    the videos as they are. A run made before it existed is resumed without it.
    """

    env_id: str = DEFAULT_ENV
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    detector: str | None = None
    seed: int = 0
    device: str = "cpu"
    budget_steps: int = 30_000
    steps_per_cycle: int = 5_000
    policy_every: int = 0
    converge_tol: float = 0.001
    converge_patience: int = 2
    min_cycles: int = 2
    min_confidence: float = 0.0
    threads: int = 1
    frame_stride: int = 0  # video frames per env step; 0: found from the videos (vidimit.stride)
    match_levels: bool = True  # the policy at the videos' grey levels in the env (at_env_levels)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    explorer: ExplorerConfig = field(default_factory=ExplorerConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    phi: PhiConfig = field(default_factory=PhiConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)  # vidimit.refine; refine.env_steps = 0: off

    def __post_init__(self) -> None:
        if self.budget_steps < 1 or self.steps_per_cycle < 1:
            raise InputError(f"--steps must be >= 1 (got budget {self.budget_steps}, cycle {self.steps_per_cycle})")
        if self.frame_stride < 0:
            raise InputError(f"--frame-stride must be >= 1 (or 0: find it from the videos), got {self.frame_stride}")


PRESETS = ("default", "tiny")


def preset(name: str, **overrides: Any) -> LearnConfig:
    """`default` (the benchmark settings) or `tiny` (the whole loop in well under a minute, for tests)."""
    if name == "default":
        cfg = LearnConfig()
    elif name == "tiny":
        cfg = LearnConfig(
            budget_steps=2_000, steps_per_cycle=1_000, min_cycles=2,
            predictor=PredictorConfig(steps=40, eval_every=20, hidden=32),
            explorer=ExplorerConfig(learning_starts=300, buffer_size=2_000, eps_decay_steps=1_500,
                                    target_update_interval=250, train_freq=8),
            dynamics=DynamicsConfig(steps=2_500),
            policy=PolicyConfig(epochs=2, evals_per_epoch=1),
            refine=RefineConfig(env_steps=1_500, rounds=2, play_episodes=2, select_episodes=2, signal_episodes=1,
                                max_episode_steps=100, epochs=1.0),
        )
    else:
        raise InputError(f"unknown --preset {name!r}; choose one of {', '.join(PRESETS)}")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


def config_to_dict(cfg: LearnConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["format"] = LEARN_FORMAT
    return d


def _sub(cls: type, d: dict[str, Any] | None) -> Any:
    """Rebuild a (frozen) config dataclass from its asdict form; lists back to tuples, unknown keys refused."""
    d = dict(d or {})
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {sorted(unknown)}")
    return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


def made_before_refine(d: dict[str, Any]) -> bool:
    """Whether RUN/config.json comes from a vidimit without refine (it has no `refine` settings)."""
    return "refine" not in d


def config_from_dict(d: dict[str, Any]) -> LearnConfig:
    """Inverse of `config_to_dict` (RUN/config.json -> LearnConfig), for --resume. A run made before refine existed
    is finished as it was configured: without refine."""
    d = dict(d)
    d.pop("format", None)
    d.pop("videos", None)
    if made_before_refine(d):
        d["refine"] = {"env_steps": 0}
    d.setdefault("match_levels", False)  # a run made before the level match is finished as it was configured
    if isinstance(d.get("refine"), dict):  # one made before the confirmation (or its clone) existed, without it
        d["refine"] = {"confirm_episodes": 0, **d["refine"]}
        d["refine"].setdefault("confirm_clone", False)
    sub = {"predictor": PredictorConfig, "reward": RewardConfig, "explorer": ExplorerConfig, "replay": ReplayConfig,
           "dynamics": DynamicsConfig, "inference": InferenceConfig, "policy": PolicyConfig, "phi": PhiConfig,
           "refine": RefineConfig}
    for k, cls in sub.items():
        if k in d:
            d[k] = _sub(cls, d[k])
    return _sub(LearnConfig, d)


# ---------------------------------------------------------------------------------------------------------------
# The loop.


class _Log:
    """metrics.jsonl + the viewer's scalar channel, as one `log(metric, step, value)` function."""

    def __init__(self, metrics: Any, viewer: Any):
        self.metrics, self.viewer = metrics, viewer

    def restart(self, stages: Sequence[str]) -> None:
        """These stages start over (metrics.jsonl's restart mark: the plots show the new try only)."""
        self.metrics.restart(stages)

    def __call__(self, metric: str, step: int, value: float) -> None:
        self.metrics.log(metric, value, step)
        v = self.viewer
        if metric == "dynamics/loss":
            v.dynamics_loss(step, value)
        elif metric == "policy/loss":
            v.policy_loss(step, value)
        elif metric == "policy/balanced_accuracy":
            v.policy_balanced_accuracy(step, value)
        elif metric.startswith("refine/"):  # against refine's env steps, a timeline of its own
            v.refine_signal(metric, step, value)
        elif metric not in ("explorer/return", "explorer/td_loss"):  # the explorer logs these two itself
            v.scalar(metric, step, value)


def learn(videos: Sequence[str | Path], cfg: LearnConfig, run_dir: str | Path, *, resume: bool = False,
          viewer: Any = None, progress: bool = True, out: Any = None,
          truth_dir: str | Path | None = None, engine: Any = None) -> dict[str, Any]:
    """Run Algorithm 1 on expert `videos` and fill `run_dir`; returns the summary (also RUN/summary.json).

    resume: go on from RUN/state.json (cfg must be the run's own, see `config_from_dict`).
    out: where the summary table is printed (default sys.stdout; progress bars go to stderr).
    truth_dir: diagnosis only (`learn --truth DIR`): after learning has finished, DIR/<stem>.npz's true actions
        are logged beside the inferred ones and their agreement goes into the summary. Nothing learned reads it.
    engine: how the videos are detected and refine's episodes played (vidimit.parallel.Engine: worker processes or
        Ray; None: in this process); no result depends on it.

    The loop reads top to bottom; each step is a function of this module with the same name.
    """
    import torch

    from vidimit.dynamics import load_dynamics
    from vidimit.inference import changed_fraction, confidence_drift_warning
    from vidimit.viewer import NullViewer

    t_start = time.perf_counter()
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    viewer = viewer if viewer is not None else NullViewer()
    torch.set_num_threads(max(1, int(cfg.threads)))
    state = resume_state(run) if resume else {}
    wall_before = float(state.get("wall_seconds", 0.0))  # a resumed run's clock goes on from where it stopped
    if not resume:
        atomic_write_json(run / "config.json", {"videos": [str(v) for v in videos], **config_to_dict(cfg)})
    metrics = MetricsLog(run / "metrics.jsonl")
    log = _Log(metrics, viewer)

    # The env first: a bad --env / --env-kwargs should fail before minutes of detection.
    env, n_actions, env_frame = open_env(cfg)

    # 1. Expert videos -> tracks -> phi (+ the 80x80 frames). cfg comes back with phi's anchor resolved.
    experts, cfg = read_experts(videos, cfg, run, env_frame, viewer, log, progress, engine)
    names = tuple(experts[0].phi.names)

    # 2. The next-phi predictor (once).
    reload_predictor = resume and (run / "predictor.pt").is_file()
    predictor = fit_predictor(experts, cfg, run, names, reload_predictor, viewer, log, progress)
    if not reload_predictor:
        write_state(run, stage="predictor", cycle=0, env_steps=0, stable=0, done=False,
                    wall_seconds=wall_before + time.perf_counter() - t_start)

    # 3. The explorer in the env, with its prioritised replay buffer (a resumed run reloads the last cycle's).
    cycle = int(state.get("cycle", 0)) if resume else 0
    buffer, explorer = make_explorer(env, cfg, run, predictor, names, cycle, viewer, log)
    dynamics = load_dynamics(run / "dynamics.pt", names=names) if cycle > 0 else None
    prev_actions = [_load_inferred(run, e.stem)[0] for e in experts] if cycle > 0 else []
    stable = int(state.get("stable", 0)) if resume else 0  # cycles in a row with (almost) no action changed
    done = bool(state.get("done", False)) if resume else False
    policy_trained_at = int(state.get("policy_cycle", -1)) if resume else -1
    merged = [tuple(g) for g in state.get("merged_actions", [])] if resume else []
    surest = state.get("surest") if resume else None  # {"cycle", "low_confidence", "merged_actions"}
    inference_cycle = int(state.get("inference_cycle", cycle)) if resume else 0
    drift = state.get("inference_warning") if resume else None
    inferred = None

    # 4. The cycles: explore, fit f, infer the expert's actions, (clone the policy), checkpoint.
    while not done:
        cycle += 1
        t_cycle = time.perf_counter()
        explore(explorer, buffer, cfg, cycle, viewer, log, progress)
        t_dyn = time.perf_counter()
        dynamics = fit_dynamics(buffer, dynamics, cfg, cycle, names, n_actions, log)
        inferred, merged = infer_expert_actions(experts, dynamics, cfg, merged)
        actions = [inf.actions for inf in inferred]
        changed = changed_fraction(prev_actions, actions)
        stable = stable + 1 if changed < cfg.converge_tol else 0
        prev_actions = actions
        converged = stable >= cfg.converge_patience and cycle >= cfg.min_cycles
        done = explorer.steps >= cfg.budget_steps or converged
        log_inference(inferred, changed, cycle, len(buffer), log)
        log("dynamics/seconds", cycle, time.perf_counter() - t_dyn)
        inference_cycle, drift = cycle, None
        lc = low_confidence_fraction(inferred)
        if surest is None or lc < float(surest["low_confidence"]):
            save_cycle(run / SUREST_DIR, dynamics, experts, inferred)
            surest = {"cycle": cycle, "low_confidence": lc, "merged_actions": [list(g) for g in merged]}
        elif done:
            drift = confidence_drift_warning(read_metrics(run / "metrics.jsonl").get(
                "inference/low_confidence_fraction", []))
            if drift is not None:  # the last f fits the expert's states worse than the surest one: go back to it
                dynamics, inferred = load_cycle(run / SUREST_DIR, experts, names)
                merged = [tuple(g) for g in surest["merged_actions"]]
                inference_cycle = int(surest["cycle"])
                sys.stderr.write(f"vidimit learn: warning: {drift}; learn goes on with cycle {inference_cycle}'s f "
                                 "and actions\n")

        # Write this cycle's outputs, then its checkpoint, then the state that points at them (last).
        save_cycle(run, dynamics, experts, inferred)
        if done or (cfg.policy_every and cycle % cfg.policy_every == 0):
            clone_policy(experts, inferred, n_actions, cfg, run, cycle, log)
            policy_trained_at = cycle
        # The checkpoint folder is committed by one rename; its own state.json is the source of truth for
        # --resume, and RUN/state.json (written after it) is a copy for people and tools.
        cycle_state = {"stage": "cycle", "cycle": cycle, "env_steps": explorer.steps, "stable": stable,
                       "done": done, "policy_cycle": policy_trained_at, "converged": bool(converged),
                       "merged_actions": [list(g) for g in merged], "surest": surest,
                       "inference_cycle": inference_cycle, "inference_warning": drift,
                       "wall_seconds": wall_before + time.perf_counter() - t_start}
        commit_checkpoint(run, {"replay.npz": buffer.save, "explorer.zip": explorer.save}, cycle_state)
        log("cycle/seconds", cycle, time.perf_counter() - t_cycle)
        write_state(run, **cycle_state)
        if progress:
            sys.stderr.write(f"cycle {cycle}: {explorer.steps} env steps, {len(buffer)} transitions, "
                             f"inferred actions changed {100 * changed:.2f}%, action-1 rate "
                             f"{100 * float(np.mean(np.concatenate(actions) == 1)):.1f}%\n")

    # 5. Refine the clone by playing (vidimit.refine): policy_bc.pt keeps the clone, policy.pt the best so far.
    refined = refine_clone(env, experts, predictor, dynamics, names, cfg, run, viewer, log, progress, engine)

    # 6. Summary (also after a resume of a finished run: it is rebuilt from the files).
    if inferred is None:
        inferred_arrays = [_load_inferred(run, e.stem) for e in experts]
    else:
        inferred_arrays = [(inf.actions, inf.confidence) for inf in inferred]
    truths = _load_truth(truth_dir, experts) if truth_dir is not None else [None] * len(experts)
    log_inferred_actions(inferred_arrays, truths, viewer)
    st = resume_state(run)
    summary = summarise(cfg, experts, names, predictor, inferred_arrays, n_actions, st,
                        env_steps=explorer.steps, cycle=cycle, replay_size=len(buffer),
                        wall_seconds=wall_before + time.perf_counter() - t_start, resumed=resume)
    summary["dynamics_history"] = int(getattr(dynamics, "history", 0))
    summary["merged_actions"] = [list(g) for g in merged]
    summary["inference_warning"] = drift  # the warning of the last cycle (from the state after a resume)
    unsure = unsure_warning(summary["inferred_low_confidence_fraction"])
    if unsure is not None:
        sys.stderr.write(f"vidimit learn: warning: {unsure}\n")
    summary["inference_cycle"] = inference_cycle  # the cycle whose f and actions the policy learned from
    checks = {"refine_final": "refine_final", "refine_confirmation": "refine_confirm"}  # refine.json key: summary's
    summary.update({k: v for k, v in refined.items() if k != "refine_candidates" and k not in checks})
    for key, name in checks.items():  # a check's outcome, not its episode lengths
        if key in refined:
            summary[f"{name}_z"] = refined[key]["z"]
            if "p" in refined[key]:  # the exact test's p (since session 26)
                summary[f"{name}_p"] = refined[key]["p"]
            summary[f"{name}_promoted"] = refined[key]["promoted"]
    if "refine_confirmation" in refined:  # what the confirmation saw, for the table: its means on the fresh seeds
        c = refined["refine_confirmation"]
        summary["refine_confirm_episodes"] = c["episodes"]
        summary["refine_confirm_mean_lengths"] = {str(c["runner_up"]): c["runner_up_mean_length"],
                                                  str(c["kept_before"]): c["kept_mean_length"]}
        if "clone" in c:  # the clone played the fresh seeds too (confirm_clone)
            summary["refine_confirm_mean_lengths"]["0"] = c["clone"]["mean_length"]
            summary["refine_confirm_clone_z"] = c["clone"]["z"]
            summary["refine_confirm_clone_p"] = c["clone"]["p"]
            summary["refine_confirm_clone_promoted"] = c["clone"]["promoted"]
    if truth_dir is not None:  # diagnosis only; computed after everything learned was written
        agree = np.concatenate([a == t for (a, _), t in zip(inferred_arrays, truths, strict=True)])
        summary["truth_agreement"] = float(np.mean(agree))
        log("inference/truth_agreement", int(summary["cycles"]), summary["truth_agreement"])
    rows = read_metrics(run / "metrics.jsonl")  # read once, after the last figure was logged
    last = {m: v[-1][1] for m, v in rows.items() if v}
    changes = rows.get("inference/changed_fraction", [])
    summary["inference_last_changed_fraction"] = float(changes[-1][1]) if len(changes) >= 2 else None
    unsettled = None if drift is not None else unsettled_warning(bool(summary["converged"]), changes)
    if unsettled is not None:
        sys.stderr.write(f"vidimit learn: warning: {unsettled}\n")
    for key in ("dynamics/val_rmse", "policy/train_balanced_accuracy", "policy/balanced_accuracy"):
        if key in last:
            summary[key.replace("/", "_")] = last[key]
    summary["video_level_offset"] = int(last["detect/level_offset"]) if "detect/level_offset" in last else 0
    metrics.close()
    plot_metrics(run)
    summary["wall_seconds"] = wall_before + time.perf_counter() - t_start
    summary["device"] = cfg.device
    if cfg.device == "cuda":  # the evidence that the models really trained on the GPU (bench/bench_gpu.py)
        summary["cuda_max_memory_mb"] = torch.cuda.max_memory_allocated() / 2**20
    atomic_write_json(run / "summary.json", summary)
    write_state(run, **{**st, "wall_seconds": summary["wall_seconds"]})
    env.close()
    print(format_summary(summary, run), file=out or sys.stdout)
    return summary


# ---------------------------------------------------------------------------------------------------------------
# The steps of `learn`, in the order it calls them.


def open_env(cfg: LearnConfig) -> tuple[Any, int, np.ndarray]:
    """The env of `cfg`, checked (Discrete actions, rgb_array frames): (env, n_actions, its first frame)."""
    from vidimit.explorer import check_env, make_env, render_rgb

    env = make_env(cfg.env_id, cfg.env_kwargs)
    n_actions = check_env(env, cfg.env_id)
    env.reset(seed=cfg.seed)
    return env, n_actions, render_rgb(env, cfg.env_id)


def read_experts(videos: Sequence[str | Path], cfg: LearnConfig, run: Path, env_frame: np.ndarray, viewer: Any,
                 log: LogFn, progress: bool, engine: Any = None) -> tuple[list[ExpertVideo], LearnConfig]:
    """Detect the agent in every video (or reload RUN/tracks/), at the env's scale: (experts, cfg with phi resolved).
    The 80x80 frames go to the run's frame store (RUN/frames/, vidimit.store) and are read back memory-mapped;
    engine spreads the videos over worker processes or Ray (vidimit.parallel).

    Videos of the env's shape at another resolution are rescaled to the env's size (one line says so); another
    shape gets a one-line warning. When phi's resolved config differs from cfg's, config.json is rewritten.
    """
    from vidimit.detectors import make_detector
    from vidimit.video import list_videos, probe_dataset, resize_to_match, same_shape_scale

    t0 = time.perf_counter()
    paths = list_videos([str(v) for v in videos])
    infos = probe_dataset(paths)
    info0 = infos[0]
    env_wh = (int(env_frame.shape[1]), int(env_frame.shape[0]))
    resize_to = resize_to_match((info0.width, info0.height), env_wh)
    other_shape = (info0.width, info0.height) != env_wh and resize_to is None  # not a rescaled copy of the env's
    if (info0.width, info0.height) != env_wh:
        if not other_shape:  # the same picture at another resolution: see it at the env's scale
            scale = same_shape_scale((info0.width, info0.height), env_wh)
            sys.stderr.write(f"vidimit learn: the videos are {info0.width}x{info0.height} and {cfg.env_id} renders "
                             f"{env_wh[0]}x{env_wh[1]}: frames are rescaled x{scale:.3f} before detection, so phi "
                             "is in the env's pixels\n")
        else:  # legal, but the usual cause of a blind explorer
            sys.stderr.write(f"vidimit learn: warning: the videos are {info0.width}x{info0.height} but {cfg.env_id} "
                             f"renders {env_wh[0]}x{env_wh[1]}, another shape (cropped?); the detector does not "
                             "search over scale, so a sprite drawn at another scale in the env will not be found\n")
    detector = make_detector(cfg.detector, cfg.env_id, cfg.env_kwargs, cfg.seed)  # `auto` plays the env here
    experts, phi_cfg = load_experts(paths, detector, cfg.phi, run / "tracks", progress, viewer, infos,
                                    resize_to=resize_to, frames_dir=run, engine=engine)
    if phi_cfg != cfg.phi:  # config.json holds the resolved config (e.g. the anchor chosen on these videos)
        cfg = dataclasses.replace(cfg, phi=phi_cfg)
        atomic_write_json(run / "config.json", {"videos": [str(v) for v in videos], **config_to_dict(cfg)})
    experts = at_env_steps(experts, cfg, announce=progress)
    experts = at_env_levels(experts, cfg, log, announce=progress, other_shape=other_shape)
    names = tuple(experts[0].phi.names)
    if any(tuple(e.phi.names) != names for e in experts):
        raise InputError("the videos gave phi with different components; use one detector for all of them")
    log("detect/seconds", 0, time.perf_counter() - t0)
    log("detect/found_fraction", 0, float(np.mean([e.track.found_fraction for e in experts])))
    for i, e in enumerate(experts):
        for t in range(len(e.phi)):
            viewer.video_phi(i, t, e.track.pos_px[t] if e.track.found[t] else None, "agent")
    return experts, cfg


def at_env_steps(experts: Sequence[ExpertVideo], cfg: LearnConfig, announce: bool = True) -> list[ExpertVideo]:
    """The videos at one frame per env step: the frame stride given (--frame-stride) or found from the videos and the
    env's own frames (vidimit.stride; one line on stderr says what was chosen). Tracks and frames are subsampled
    once here, so every later step (phi, predictor, inference, policy) pairs one frame with one env step.
    announce=False (--quiet) keeps the line only where the stride changes what learn does (not 1, or given), so a
    quiet run that fails still says one line: its error."""
    from vidimit.explorer import make_env, render_rgb
    from vidimit.frames import preprocess
    from vidimit.phi import phi_from_track
    from vidimit.stride import StrideEstimate, estimate_stride, step_frames, subsample_track

    if cfg.frame_stride:
        est = StrideEstimate(cfg.frame_stride, tuple(0 for _ in experts), 0.0, 0.0, float("nan"), given=True)
    else:
        env = make_env(cfg.env_id, cfg.env_kwargs)  # its own env: the run's env and its RNG are left untouched
        try:
            env.reset(seed=cfg.seed)
            rng = np.random.default_rng(cfg.seed)
            frames = [preprocess(render_rgb(env, cfg.env_id))]
            for _ in range(60):
                _, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
                frames.append(preprocess(render_rgb(env, cfg.env_id)))
                if term or trunc:
                    break
        finally:
            env.close()
        est = estimate_stride([e.frames80 for e in experts], np.stack(frames))
    if announce or est.stride != 1 or est.given:
        sys.stderr.write(f"vidimit learn: {est.line()}\n")
    if est.stride == 1:
        return list(experts)
    out = []
    for e, phase in zip(experts, est.phases, strict=True):
        track = subsample_track(e.track, est.stride, phase)
        try:
            phi = phi_from_track(track, cfg.phi)
        except InputError as err:
            raise InputError(f"{e.path}: {err}") from None
        out.append(dataclasses.replace(e, track=track, phi=phi,
                                       frames80=e.frames80[step_frames(len(e.frames80), est.stride, phase)]))
    return out


def at_env_levels(experts: Sequence[ExpertVideo], cfg: LearnConfig, log: LogFn, announce: bool = True,
                  other_shape: bool = False) -> list[ExpertVideo]:
    """The experts with their `level_offset` to the env's grey levels (`cfg.match_levels`; a codec shifts them),
    measured against 200 frames of random play in an env of its own (vidimit.explorer.env_frames80; not counted in
    the env steps) and logged as detect/level_offset. The policy is trained on the video frames as they are and then
    sees env frames through its input mean moved by the offset (vidimit.policy.at_env_levels), and refine's expert
    samples are shifted by it, so play and fine-tuning meet the net's inputs at the levels it learned them. One
    past LEVEL_MAX is not a codec's and is left alone, with a warning (none for videos of another shape than the
    env's, which read_experts has warned about: their pictures differ anyway)."""
    from vidimit.explorer import env_level_offset
    from vidimit.frames import LEVEL_MAX

    if not cfg.match_levels:
        return list(experts)
    offset = env_level_offset([e.frames80 for e in experts], cfg.env_id, cfg.env_kwargs, cfg.seed)
    log("detect/level_offset", 0, offset)
    if abs(offset) > LEVEL_MAX:
        if other_shape:
            return list(experts)
        sys.stderr.write(f"vidimit learn: warning: the videos' grey levels differ from {cfg.env_id}'s frames by "
                         f"{offset:+d}, more than a codec's {LEVEL_MAX}: other art or another picture? The frames are "
                         "used as they are\n")
        return list(experts)
    if offset and announce:
        sys.stderr.write(f"vidimit learn: the videos are {abs(offset)} grey level{'s' if abs(offset) > 1 else ''} "
                         f"{'darker' if offset > 0 else 'brighter'} than {cfg.env_id}'s frames (their codec): the "
                         f"policy sees them {offset:+d} (--set match_levels=False: as they are)\n")
    return [dataclasses.replace(e, level_offset=offset) for e in experts]


def fit_predictor(experts: Sequence[ExpertVideo], cfg: LearnConfig, run: Path, names: tuple[str, ...],
                  reload: bool, viewer: Any, log: LogFn, progress: bool) -> Any:
    """The next-phi predictor on the experts' (phi, frame) histories, saved as RUN/predictor.pt (or reloaded).

    Its predictions and their error are drawn on the expert videos in the viewer.
    """
    from vidimit.predictor import load_predictor, save_predictor, train_predictor

    if reload:
        return load_predictor(run / "predictor.pt", names=names)
    t0 = time.perf_counter()
    predictor = train_predictor([e.phi.values for e in experts], [e.frames80 for e in experts], cfg.predictor,
                                cfg.seed, names=names, valid=[~e.phi.filled for e in experts], log=log,
                                progress=progress, device=cfg.device)
    save_predictor(run / "predictor.pt", predictor)
    log("predictor/seconds", 0, time.perf_counter() - t0)
    for i, e in enumerate(experts):
        pred = predictor.predict_sequence(e.phi.values, e.frames80)
        err = np.linalg.norm(pred[:-1, :2] - e.phi.values[1:, :2], axis=1)
        for t in range(len(err)):
            viewer.predictor_next_phi(i, t + 1, pred[t, :2], float(err[t]))
    return predictor


def make_explorer(env: Any, cfg: LearnConfig, run: Path, predictor: Any, names: tuple[str, ...], cycle: int,
                  viewer: Any, log: LogFn) -> tuple[Any, Any]:
    """(replay buffer, DQN explorer) on the env wrapped with the estimated reward; after cycle > 0 (a resumed
    run) both are reloaded from RUN/checkpoint/. The wrapper runs the experts' detector on the env's frames."""
    from vidimit.detectors import make_detector
    from vidimit.explorer import EstimatedRewardEnv, Explorer
    from vidimit.phi import OnlinePhi
    from vidimit.replay import ReplayBuffer

    ckpt = run / "checkpoint"
    buffer = ReplayBuffer.load(ckpt / "replay.npz", cfg.replay) if cycle > 0 else ReplayBuffer(cfg.replay)
    wrapped = EstimatedRewardEnv(env, make_detector(cfg.detector, cfg.env_id, cfg.env_kwargs, cfg.seed),
                                 OnlinePhi(cfg.phi), predictor, cfg.reward, buffer, names, env_id=cfg.env_id,
                                 viewer=viewer, log=log,
                                 frame_log_every=cfg.explorer.frame_log_every,
                                 lost_patience=cfg.explorer.lost_patience,
                                 action_history=cfg.dynamics.max_history)
    explorer = Explorer(wrapped, cfg.explorer, cfg.seed, cfg.device,
                        model_path=(ckpt / "explorer.zip") if cycle > 0 else None)
    return buffer, explorer


def explore(explorer: Any, buffer: Any, cfg: LearnConfig, cycle: int, viewer: Any, log: LogFn,
            progress: bool) -> None:
    """This cycle's env steps (at most what is left of the budget); refuses a buffer the detector left empty."""
    n = min(cfg.steps_per_cycle, cfg.budget_steps - explorer.steps)
    if n > 0:
        explorer.explore(n, log=log, viewer=viewer, progress=progress, desc=f"cycle {cycle}: explore")
    if len(buffer) < 2:
        raise InputError(f"the explorer recorded {len(buffer)} usable transitions in {explorer.steps} steps: "
                         "the detector does not find the agent in the env's frames (check --detector/--env)")


def fit_dynamics(buffer: Any, dynamics: Any, cfg: LearnConfig, cycle: int, names: tuple[str, ...], n_actions: int,
                 log: LogFn) -> Any:
    """f(phi, a) -> phi' on the whole buffer, sampled by priority; warm-started from last cycle's f.

    The first fit also decides how many previous actions f sees (`select_history`: the explorer's own held-out
    transitions; one line on stderr says what was chosen and why); later fits keep that and only warm-start.
    """
    from vidimit.dynamics import select_history, train_dynamics, with_known_history

    tr, p = buffer.as_transitions(), buffer.probabilities()
    step0 = (cycle - 1) * cfg.dynamics.steps
    if dynamics is None:
        dynamics, choice = select_history(tr, cfg.dynamics, cfg.seed + cycle, names=names, n_actions=n_actions,
                                          sample_p=p, log=log, step0=step0, device=cfg.device)
        sys.stderr.write(f"vidimit learn: {choice.line()}\n")
        return dynamics
    tr, p = with_known_history(tr, dynamics.history, p)
    return train_dynamics(tr, cfg.dynamics, cfg.seed + cycle, model=dynamics, names=names, n_actions=n_actions,
                          sample_p=p, log=log, step0=step0, device=cfg.device)


def infer_expert_actions(experts: Sequence[ExpertVideo], dynamics: Any, cfg: LearnConfig,
                         merged_before: Sequence[tuple[int, ...]]) -> tuple[list[Any], list[tuple[int, ...]]]:
    """Every expert video's actions through f (a sequence when f sees previous actions), after merging the actions
    f cannot tell apart anywhere in them; a merge is reported in one line when it first appears or changes."""
    from vidimit.inference import infer_all, merged_line

    inferred, merged = infer_all([e.phi for e in experts], dynamics, cfg.inference)
    if merged != list(merged_before):
        sys.stderr.write(f"vidimit learn: {merged_line(merged) or 'inference: no actions merged any more'}\n")
    return inferred, merged


def log_inference(inferred: Sequence[Any], changed: float, cycle: int, replay_size: int, log: LogFn) -> None:
    """The cycle's inference figures: how many actions changed, the action-1 rate, the margins, the buffer."""
    all_a = np.concatenate([inf.actions for inf in inferred])
    all_c = np.concatenate([inf.confidence for inf in inferred])
    log("inference/changed_fraction", cycle, changed)
    log("inference/action1_rate", cycle, float(np.mean(all_a == 1)))
    log("inference/mean_confidence", cycle, float(np.mean(all_c)))
    log("inference/low_confidence_fraction", cycle, low_confidence_fraction(inferred))
    log("replay/size", cycle, replay_size)


def save_cycle(run: Path, dynamics: Any, experts: Sequence[ExpertVideo], inferred: Sequence[Any]) -> None:
    """RUN/dynamics.pt and RUN/inferred/<stem>.npz of this cycle (atomically); RUN may be RUN/surest."""
    from vidimit.dynamics import save_dynamics
    run.mkdir(parents=True, exist_ok=True)
    save_dynamics(run / "dynamics.pt", dynamics)
    for e, inf in zip(experts, inferred, strict=True):
        atomic_save_npz(run / "inferred" / f"{e.stem}.npz", actions=inf.actions, confidence=inf.confidence,
                        valid=inf.valid)


def load_cycle(folder: Path, experts: Sequence[ExpertVideo], names: tuple[str, ...]) -> tuple[Any, list[Any]]:
    """What save_cycle wrote to `folder`: (f, the inferred actions of every expert video)."""
    from vidimit.dynamics import load_dynamics
    from vidimit.types import InferredActions

    out = []
    for e in experts:
        d = load_npz(folder / "inferred" / f"{e.stem}.npz", required=("actions", "confidence", "valid"))
        out.append(InferredActions(d["actions"], d["confidence"].astype(np.float32), d["valid"].astype(bool)))
    return load_dynamics(folder / "dynamics.pt", names=names), out


UNSURE_WARN = 0.02  # the fraction of unsure expert steps (margin under 1) above which learn says so


def unsure_warning(fraction: float) -> str | None:
    """One line when f could not tell the actions apart on many of the expert's steps, else None. Why: those steps
    are left out of the cloning and the rest may be wrong (Flapper seed 0 with a 16-unit f: 8.8% unsure, 98.55% of
    the actions right, the clone 0.73 of the expert, and learn said nothing); a run that infers well has under 1%."""
    if fraction < UNSURE_WARN:
        return None
    return (f"f cannot tell the actions apart on {100 * fraction:.1f}% of the expert's steps (margin under 1), so "
            "the actions there are left out or may be wrong; more exploration (--steps N) or a larger f "
            "(--set dynamics__hidden=128) may help")


UNSETTLED_WARN = 0.02  # from this fraction of the expert's steps changed in the last cycle, learn says so


def unsettled_warning(converged: bool, changes: Sequence[tuple[int, float]]) -> str | None:
    """One line when the cycles ended on the --steps budget while the inferred actions were still changing, else
    None. Why: the policy then learns from one draw of actions that the next f would have changed, and nothing
    else says so. On gymnasium's CartPole 5.7-13.0% of the actions changed in every one of its 6 cycles up to the
    budget (BENCHMARKS.md, Sessions 22-23); Flapper and Catcher converge (under 0.1% twice in a row) in 3-5 cycles.
    `changes`: the run's (cycle, changed fraction) rows; the first cycle has nothing to compare with, so a run of
    one cycle cannot tell and says nothing."""
    if converged or len(changes) < 2:
        return None
    cycle, last = int(changes[-1][0]), float(changes[-1][1])
    if last < UNSETTLED_WARN:
        return None
    return (f"the inferred actions were still changing when the --steps budget ran out ({100 * last:.1f}% of the "
            f"expert's steps changed in cycle {cycle}, the last), so the policy learned from actions that may not "
            "have settled; more exploration (--steps N) may settle them")


CHANCE_MARGIN = 0.1  # a clone whose best held-out balanced accuracy is under chance + this x (1 - chance) is told of
CHANCE_MIN_VAL = 100  # held-out frames the figure needs (a 200-step video's last tenth is too few to say)


def clone_chance_warning(stats: Any, n_actions: int) -> str | None:
    """One line when the clone cannot predict its held-out video's actions better than chance: then it will not
    play, and cloning more will not help. On gymnasium's CartPole (600x400 frames, the pole a pixel wide at 80x80)
    even BC from the true actions stays at 0.51 and plays 10 of 500 steps (BENCHMARKS.md, Sessions 22-23), and
    nothing else in learn shows it: inference was 71% right, the training accuracy 0.69."""
    if stats is None:
        return None
    acc = float(stats.best_val_balanced_accuracy)
    if stats.n_val < CHANCE_MIN_VAL or not np.isfinite(acc):
        return None
    chance = 1.0 / n_actions
    if acc >= chance + CHANCE_MARGIN * (1.0 - chance):
        return None
    return (f"the clone predicts its held-out video's actions no better than chance (balanced accuracy {acc:.2f}, "
            f"chance {chance:.2f}, {stats.n_val} frames), so it will not play: the 80x80 frames may not show what "
            "the expert acts on (a detail of a pixel or two), or the inferred actions are noise; `vidimit evaluate "
            "RUN` tells")


def low_confidence_fraction(inferred: Sequence[Any]) -> float:
    """The fraction of the expert's steps inferred with a margin under 1 (as log_inference logs it)."""
    return float(np.mean(np.concatenate([inf.confidence for inf in inferred]) < 1.0))


def clone_policy(experts: Sequence[ExpertVideo], inferred: Sequence[Any], n_actions: int, cfg: LearnConfig,
                 run: Path, cycle: int, log: LogFn) -> Any:
    """The CNN policy cloned from the expert frames and the inferred actions (confident ones only), saved as
    RUN/policy.pt with the env it plays in its meta."""
    from vidimit.policy import at_env_levels as at_env_levels_policy
    from vidimit.policy import save_policy, train_policy

    t0 = time.perf_counter()
    policy = train_policy([e.frames80 for e in experts], [inf.actions for inf in inferred],
                          [inf.valid & (inf.confidence >= cfg.min_confidence) for inf in inferred],
                          n_actions, cfg.policy, cfg.seed, device=cfg.device, log=log)
    level = experts[0].level_offset if experts else 0  # one offset for the run (at_env_levels)
    at_env_levels_policy(policy, level)
    weak = clone_chance_warning(policy.stats, n_actions)
    if weak is not None:
        sys.stderr.write(f"vidimit learn: warning: {weak}\n")
    save_policy(run / "policy.pt", policy, {"env_id": cfg.env_id, "env_kwargs": dict(cfg.env_kwargs),
                                            "detector": cfg.detector, "source": "vidimit learn", "cycle": cycle,
                                            "level_offset": level})
    log("policy/seconds", cycle, time.perf_counter() - t0)
    return policy


def refine_clone(env: Any, experts: Sequence[ExpertVideo], predictor: Any, dynamics: Any, names: tuple[str, ...],
                 cfg: LearnConfig, run: Path, viewer: Any, log: _Log, progress: bool, engine: Any = None
                 ) -> dict[str, Any]:
    """The clone (RUN/policy_bc.pt) refined by playing the env (vidimit.refine); RUN/policy.pt is the best policy
    so far at every moment (the clone first), so a Ctrl-C during refine leaves it playable. RUN/refine.json
    (written last) says refine is done; a resumed run without it restarts refine from the clone, with the same
    seeds, so it ends as an uninterrupted run would. engine: where refine's episodes play (vidimit.parallel; each
    worker makes its own env from the run's id and kwargs); no result depends on it. Returns refine's figures for
    the summary."""
    from vidimit.detectors import make_detector
    from vidimit.frames import shift_levels
    from vidimit.phi import OnlinePhi
    from vidimit.policy import load_policy, save_policy
    from vidimit.refine import EnvMaker, Signals, refine_policy
    from vidimit.runs import atomic_write_bytes

    done = run / REFINE_FILE
    if cfg.refine.env_steps <= 0:
        return {"refine_env_steps": 0}
    if done.is_file():
        return json.loads(done.read_text())
    bc = run / "policy_bc.pt"
    if not bc.is_file():  # the clone, kept before refine may replace policy.pt
        atomic_write_bytes(bc, (run / "policy.pt").read_bytes())
    clone, meta = load_policy(bc)
    log.restart(("refine", "refine_policy"))  # a resumed refine starts again from the clone: its curves too
    data = [load_npz(run / "inferred" / f"{e.stem}.npz", required=("actions", "confidence", "valid")) for e in experts]
    valid = [d["valid"].astype(bool) & (d["confidence"] >= cfg.min_confidence) for d in data]
    signals = Signals(make_detector(cfg.detector, cfg.env_id), OnlinePhi(cfg.phi), predictor, names, cfg.reward,
                      dynamics)

    def on_best(policy: Any, row: dict[str, Any]) -> None:
        save_policy(run / "policy.pt", policy, {**meta, "refine_round": int(row["round"])})

    t0 = time.perf_counter()
    expert_frames = [shift_levels(e.frames80, e.level_offset) for e in experts]  # at the env's levels, as play
    res = refine_policy(clone, env, expert_frames, [d["actions"].astype(np.int64) for d in data], valid,
                        cfg.refine, cfg.seed, signals=signals, log=log, on_best=on_best, progress=progress,
                        device=cfg.device, say=lambda line: sys.stderr.write(f"vidimit learn: refine: {line}\n"),
                        engine=engine, env_maker=EnvMaker(cfg.env_id, tuple(sorted(dict(cfg.env_kwargs).items()))))
    out = {"refine_env_steps": int(res.env_steps), "refine_best_round": int(res.best_round),
           "refine_budget": int(res.budget),
           "refine_rounds": max(0, len(res.rounds) - 1), "refine_seconds": time.perf_counter() - t0,
           "refine_method": cfg.refine.method, "refine_played_in": res.played_in,
           "refine_candidates": res.rounds}
    if res.extended is not None:
        out["refine_extended"] = res.extended
    if res.band is not None:  # the lives counter refine found in the frames (vidimit.marks)
        out["refine_lives_band"] = {"rows": [res.band.top, res.band.bottom], "marks": res.band.marks}
    if res.final is not None:
        f = res.final
        out["refine_final"] = f
        outcome = "promoted" if f["promoted"] else "not promoted"
        if not res.improved:  # one line says both: the last round lost, and nothing else won either
            outcome += ("; no round beat the clone clearly on refine's own episodes either, so policy.pt is the "
                        "clone")
        sys.stderr.write(f"vidimit learn: refine: the last candidate (round {f['round']}) against the kept one "
                         f"(round {f['kept_before']}, 0 = the clone): {judged(f, cfg.refine.final_z, cfg.refine.test)} "
                         f"(refine__final_z): {outcome}\n")
    if res.confirmation is not None:
        c = res.confirmation
        out["refine_confirmation"] = c
        sys.stderr.write(f"vidimit learn: refine: confirmation on {c['episodes']} fresh episodes: candidate "
                         f"{c['runner_up']} {c['runner_up_mean_length']:.1f} steps against the kept "
                         f"{c['kept_before']}'s {c['kept_mean_length']:.1f} "
                         f"({judged(c, cfg.refine.confirm_z, cfg.refine.test)}): "
                         f"{'promoted' if c['promoted'] else 'not promoted'}\n")
        if "clone" in c:
            k = c["clone"]
            sys.stderr.write(f"vidimit learn: refine: confirmation: the clone {k['mean_length']:.1f} steps on the "
                             f"same episodes against round {k['against']} "
                             f"({judged(k, cfg.refine.confirm_z, cfg.refine.test)}): "
                             f"{'the clone is kept' if k['promoted'] else 'round ' + str(k['against']) + ' is kept'}\n")
    if any(r.get("branch_skipped") for r in res.rounds):
        sys.stderr.write("vidimit learn: refine: the env does not replay an episode from its seed and cannot be "
                         "copied, so no branch was tried; use another refine__method\n")
    elif any(r.get("branch_replayed") for r in res.rounds):
        sys.stderr.write("vidimit learn: refine: the env cannot be copied (copy.deepcopy), so branches replayed "
                         "their episodes from the seed, which costs env steps\n")
    if res.rounds:
        out["refine_clone_mean_length"] = float(res.rounds[0]["mean_length"])
        out["refine_best_mean_length"] = float(res.rounds[res.best_round]["mean_length"])
    if not res.rounds:
        sys.stderr.write(f"vidimit learn: refine: {cfg.refine.env_steps} env steps cannot score even the clone "
                         f"({cfg.refine.select_episodes} episodes of up to {res.episode_limit} steps); refine "
                         "skipped, policy.pt is the clone\n")
    elif not res.improved and res.final is None:
        z = cfg.refine.promote_z
        clearly = ("" if z <= 0 else f" clearly (by {z:g} standard errors, refine__promote_z)" if cfg.refine.test == "z"
                   else f" clearly (exact sign-flip p <= {z_level(z):.3f}, the level of {z:g} standard errors, "
                   "refine__promote_z)")
        sys.stderr.write(f"vidimit learn: refine: no refined policy played longer{clearly} than the clone on refine's "
                         "own episodes; policy.pt is the clone\n")
    atomic_write_json(done, out)
    return out


def log_inferred_actions(inferred: Sequence[tuple[np.ndarray, np.ndarray]], truths: Sequence[np.ndarray | None],
                         viewer: Any) -> None:
    """The final inferred actions (and margins) on the expert videos, with the true ones beside them if given."""
    for i, ((a, c), true_a) in enumerate(zip(inferred, truths, strict=True)):
        for t in range(len(a)):
            viewer.inference_action(i, t, int(a[t]), float(c[t]),
                                    true_action=None if true_a is None else int(true_a[t]))


def summarise(cfg: LearnConfig, experts: Sequence[ExpertVideo], names: tuple[str, ...], predictor: Any,
              inferred: Sequence[tuple[np.ndarray, np.ndarray]], n_actions: int, state: dict[str, Any], *,
              env_steps: int, cycle: int, replay_size: int, wall_seconds: float, resumed: bool) -> dict[str, Any]:
    """summary.json's figures; `state` (the last committed cycle) wins over this process's own counters."""
    all_a = np.concatenate([a for a, _ in inferred])
    all_c = np.concatenate([c for _, c in inferred])
    return {
        "env_id": cfg.env_id, "env_kwargs": dict(cfg.env_kwargs), "detector": cfg.detector, "seed": cfg.seed,
        "n_videos": len(experts), "n_frames": int(sum(len(e.phi) for e in experts)), "phi_names": list(names),
        "detector_found_fraction": float(np.mean([e.track.found_fraction for e in experts])),
        "env_steps": int(state.get("env_steps", env_steps)), "cycles": int(state.get("cycle", cycle)),
        "converged": bool(state.get("converged", False)), "replay_size": replay_size,
        "predictor_val_error": predictor.val_error_px, "predictor_val_error_px": predictor.val_error_px,
        "predictor_val_error_const_vel_px": predictor.val_error_const_vel_px,
        "inferred_action_rates": [float(np.mean(all_a == k)) for k in range(n_actions)],
        "inferred_flap_rate": float(np.mean(all_a == 1)),
        "inferred_mean_confidence": float(np.mean(all_c)),
        "inferred_low_confidence_fraction": float(np.mean(all_c < 1.0)),
        "wall_seconds": float(state.get("wall_seconds", wall_seconds)),
        "resumed": bool(resumed),
    }

def _load_truth(truth_dir: str | Path, experts: Sequence[ExpertVideo]) -> list[np.ndarray]:
    """The true actions of every expert video from DIR/<stem>.npz (a recordings folder or its truth/)."""
    d = Path(truth_dir)
    if (d / "truth").is_dir():
        d = d / "truth"
    out = []
    for e in experts:
        a = load_npz(d / f"{e.path.stem}.npz", required=("actions",))["actions"]
        if len(a) != len(e.phi) - 1:
            raise InputError(f"{d / (e.path.stem + '.npz')}: {len(a)} true actions for a video of {len(e.phi)} frames "
                             f"(expected {len(e.phi) - 1})")
        out.append(a.astype(np.int64))
    return out


def _load_inferred(run: Path, stem: str) -> tuple[np.ndarray, np.ndarray]:
    d = load_npz(run / "inferred" / f"{stem}.npz", required=("actions", "confidence"))
    return d["actions"], d["confidence"]


def _read_metrics(run: Path) -> dict[str, list[tuple[int, float]]]:
    return read_metrics(run / "metrics.jsonl")


def plot_metrics(run: str | Path) -> list[Path]:
    """plots/<stage>.png: one figure per stage, one panel per metric, from metrics.jsonl."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run)
    metrics = read_metrics(run / "metrics.jsonl", last_attempt=True)  # a resumed stage's curve, not both tries
    by_stage: dict[str, list[str]] = {}
    checks: dict[str, list[str]] = {}  # one-off paired z's (refine's final check and confirmation): one panel
    for m, rows in metrics.items():
        if len(rows) >= 2 and not m.endswith("/seconds"):
            by_stage.setdefault(m.split("/", 1)[0], []).append(m)
        elif len(rows) == 1 and m.endswith("_z"):
            checks.setdefault(m.split("/", 1)[0], []).append(m)
    written = []
    for stage, ms in sorted(by_stage.items()):
        zs = sorted(checks.get(stage, []))
        # refine's curves all count refine's env steps: one shared axis lines the rounds up across the panels
        fig, axes = plt.subplots(len(ms) + bool(zs), 1, figsize=(7, 2.2 * (len(ms) + bool(zs))), squeeze=False,
                                 sharex=stage == "refine")
        for ax, m in zip(axes[: len(ms), 0], sorted(ms), strict=True):
            steps, values = zip(*metrics[m], strict=True)
            # a few points (refine's rounds, the cycles) are values, not a curve: each one drawn
            ax.plot(steps, values, lw=1, marker="o" if len(steps) <= 30 else None, ms=3)
            ax.set_title(m, fontsize=9)
            ax.grid(alpha=0.3)
        if zs:  # each check is one comparison, a point with its name, on the same env-step axis
            ax = axes[-1, 0]
            for m in zs:
                (step, value), = metrics[m]
                ax.plot([step], [value], marker="o", ms=5, ls="none", label=f"{m.split('/', 1)[1]} {value:+.2f}")
            ax.axhline(0.0, color="grey", lw=0.8, ls="--")
            ax.set_title(f"{stage}: the checks' paired z (> 0: the challenger played longer)", fontsize=9)
            ax.legend(fontsize=7, loc="best")
            ax.grid(alpha=0.3)
        axes[-1, 0].set_xlabel({"inference": "cycle", "refine": "refine's env steps"}.get(stage, "step"))
        fig.tight_layout()
        path = run / "plots" / f"{stage}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=80, format="png")
        plt.close(fig)
        written.append(path)
    return written


def confirmed(s: dict[str, Any]) -> str:
    """The confirmation's fresh-seed means, kept one first, for the table's refine row: the selection means before
    them are the luckiest of several, and after a swap they are not what chose policy.pt."""
    means = s.get("refine_confirm_mean_lengths")
    if not means:
        return ""
    kept = str(s["refine_best_round"])
    order = sorted((k for k in means if k != kept), key=lambda k: (k == "0", int(k)))  # the rounds, then the clone
    others = " and ".join(f"{'the clone' if k == '0' else 'round ' + k}'s {means[k]:.0f}" for k in order)
    name = "the clone" if kept == "0" else f"round {kept}"
    return f"; on {s['refine_confirm_episodes']} fresh episodes {name} {means[kept]:.0f} against {others}"


def format_summary(s: dict[str, Any], run: Path | str = "") -> str:
    rows: list[tuple[str, str]] = [
        ("run folder", str(run)),
        ("videos / frames", f"{s['n_videos']} / {s['n_frames']}"),
        ("detector found", f"{100 * s['detector_found_fraction']:.1f}% of frames"),
        ("predictor val error", f"{s['predictor_val_error_px']:.2f} px (constant velocity: "
                                f"{s['predictor_val_error_const_vel_px']:.2f} px)"),
        ("env steps / cycles", f"{s['env_steps']} / {s['cycles']}" + (" (converged)" if s["converged"] else "")),
        ("replay transitions", str(s["replay_size"])),
        ("inferred action rates", ", ".join(f"{k}: {100 * r:.1f}%" for k, r in enumerate(s["inferred_action_rates"]))),
        ("inferred mean margin", f"{s['inferred_mean_confidence']:.2f} (below 1: "
                                 f"{100 * s['inferred_low_confidence_fraction']:.2f}% of steps)"),
    ]
    if s.get("inference_cycle") and s["inference_cycle"] != s["cycles"]:
        rows.append(("actions from cycle", f"{s['inference_cycle']} of {s['cycles']} (the surest; the last cycle's f "
                                           "was unsure of more of the expert's steps)"))
    if "dynamics_val_rmse" in s:
        rows.append(("dynamics val rmse", f"{s['dynamics_val_rmse']:.3f}"))
    if "dynamics_history" in s:
        rows.append(("previous actions in f", str(s["dynamics_history"])
                     + (" (actions decoded as a sequence)" if s["dynamics_history"] else "")))
    if s.get("merged_actions"):
        rows.append(("merged actions", "; ".join("{" + ", ".join(map(str, g)) + "} as " + str(g[0])
                                                   for g in s["merged_actions"])))
    if "policy_train_balanced_accuracy" in s:
        rows.append(("policy train bal. acc.", f"{s['policy_train_balanced_accuracy']:.3f}"))
    if "policy_balanced_accuracy" in s:  # the kept (last) clone on its held-out video, against the inferred actions
        rows.append(("policy val bal. acc.", f"{s['policy_balanced_accuracy']:.3f}"))
    if s.get("refine_env_steps"):
        grew = (f" (budget grown to {s['refine_budget']}: the kept policy still failed often)"
                if s.get("refine_extended") else "")
        if s.get("refine_lives_band"):
            grew += f", each of {s['refine_lives_band']['marks'] + 1} lives a failure"
        rows.append(("refine", f"{s['refine_env_steps']} env steps{grew}, {s['refine_rounds']} rounds "
                               f"({s['refine_method']}), kept round {s['refine_best_round']} (0 = the clone): "
                               f"mean episode length {s['refine_clone_mean_length']:.0f} -> "
                               f"{s['refine_best_mean_length']:.0f} on refine's episodes{confirmed(s)}, "
                               f"{s['refine_seconds']:.0f} s"))
    else:
        rows.append(("refine", "off"))
    rows.append(("wall time", f"{s['wall_seconds']:.0f} s"))
    return format_rows(rows)



# ---------------------------------------------------------------------------------------------------------------
# `vidimit learn`: from the command line's words to a run folder and `learn` (or the state-demos learner).


def learn_command(inputs: Sequence[str], *, resume: str | None = None, out: str | None = None,
                  force_new: bool = False, env: str | None = None, env_kwargs: Sequence[str] | None = None,
                  detector: str | None = None, seed: int | None = None, steps: int | None = None,
                  refine_steps: int | None = None, device: str | None = None, preset_name: str | None = None,
                  settings: Sequence[str] | None = None, frame_stride: int | None = None,
                  dynamics: str | None = None, truth: str | None = None, progress: bool = True,
                  open_viewer: Callable[[Path, str], Any] | None = None, workers: int | None = None,
                  ray: str | None = None) -> dict[str, Any]:
    """`vidimit learn`: check everything, make (or reopen) the run folder, learn; returns the summary.

    Videos go to `learn`; state demos (every input a .npz, or --resume of a demos run) to
    vidimit.continuous.learn_demos_command. Bad input fails before a run folder is made or --force-new deletes
    an old one; a new run that fails on its input leaves no folder. env_kwargs / settings are K=V words
    (`--env-kwargs`, `--set`: STAGE__FIELD reaches into a stage's config). open_viewer(run_dir, name): the
    viewer (side channel) for the run, or None for none. Ctrl-C leaves the last completed cycle and says how to
    go on. refine_steps: refine's env-step budget (None: the preset's; 0: off). frame_stride: video frames per
    env step (None: the preset's; 0: found from the videos).
    workers / ray: how the videos are detected and refine's episodes played (vidimit.parallel.make_engine; None: the
    machine's cores); checked before anything is written.
    """
    from vidimit.parallel import make_engine

    engine = make_engine(workers, ray)  # --workers / --ray first: Ray is connected here, before any folder is made
    if truth is not None and not Path(truth).is_dir():
        raise InputError(f"--truth {truth}: no such folder (give a recordings folder or its truth/)")
    if _wants_state_demos(inputs, resume):
        from vidimit.continuous import learn_demos_command

        if refine_steps is not None:
            raise InputError("--refine-steps applies to videos (a frame-stack policy); state demos have no refine")
        return learn_demos_command(inputs, resume=resume, out=out, force_new=force_new, env=env,
                                   env_kwargs=env_kwargs, seed=seed, steps=steps, device=device,
                                   preset_name=preset_name, settings=settings, dynamics=dynamics, progress=progress,
                                   open_viewer=open_viewer)
    if dynamics:
        raise InputError("--dynamics applies to state demos (DEMOS.npz) only")
    _check_device(device)
    if resume:
        clash = [f for f, v in (("VIDEO", inputs), ("--env", env), ("--env-kwargs", env_kwargs),
                                ("--detector", detector), ("--out", out), ("--seed", seed), ("--steps", steps),
                                ("--preset", preset_name), ("--set", settings),
                                ("--refine-steps", refine_steps is not None),
                                ("--frame-stride", frame_stride is not None)) if v]
        if clash:
            raise InputError(f"--resume continues the run with its own settings (RUN/config.json); drop "
                             f"{', '.join(clash)}")
        run_dir = Path(resume)
        d = read_run_config(run_dir)
        try:
            videos = d["videos"]
            cfg = config_from_dict(d)
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(f"{run_dir / 'config.json'}: corrupt run config ({type(e).__name__}: {e})") from None
        if made_before_refine(d):
            sys.stderr.write(f"vidimit learn: {run_dir} was made before refine existed; it is finished as it was "
                             "configured, without refine (a new run refines its policy)\n")
        if device:
            cfg = dataclasses.replace(cfg, device=device)
        viewer_name = "run-resumed"
    else:
        if not inputs:
            raise InputError("no video given; pass expert videos or a folder of them (or --resume RUN)")
        from vidimit.envs import resolve_env_id
        from vidimit.video import list_videos

        videos = [str(p) for p in list_videos(inputs)]  # bad paths fail here, before a folder is made
        overrides: dict[str, Any] = {"env_id": resolve_env_id(env or DEFAULT_ENV),
                                     "env_kwargs": dict(parse_kv(env_kwargs)), "detector": detector}
        if seed is not None:
            overrides["seed"] = seed
        if device:
            overrides["device"] = device
        if steps is not None:
            if steps < 1:
                raise InputError(f"--steps must be >= 1, got {steps}")
            overrides["budget_steps"] = steps
        stride = [f"frame_stride={frame_stride}"] if frame_stride is not None else []
        cfg = apply_settings(preset(preset_name or "default", **overrides), [*(settings or []), *stride])
        if refine_steps is not None:
            if refine_steps < 0:
                raise InputError(f"--refine-steps must be >= 0 (0 turns refine off), got {refine_steps}")
            cfg = dataclasses.replace(cfg, refine=dataclasses.replace(cfg.refine, env_steps=refine_steps))
        _probe_env(cfg.env_id, cfg.env_kwargs)
        run_dir = new_run_dir(out, force_new)
        viewer_name = "run"
    from vidimit.viewer import NullViewer

    viewer = open_viewer(run_dir, viewer_name) if open_viewer is not None else NullViewer()
    try:
        return learn(videos, cfg, run_dir, resume=bool(resume), viewer=viewer, progress=progress, truth_dir=truth,
                     engine=engine)
    except KeyboardInterrupt:
        sys.stderr.write(f"\nvidimit learn: go on with `vidimit learn --resume {run_dir}`\n")
        raise
    except InputError:
        viewer.close()
        if not resume and not (run_dir / "state.json").exists():
            import shutil

            shutil.rmtree(run_dir, ignore_errors=True)  # a new run that failed on its input: leave no folder
        raise
    finally:
        viewer.close()


def apply_settings(cfg: LearnConfig, pairs: Sequence[str] | None) -> LearnConfig:
    """--set K=V: a top-level LearnConfig field, or STAGE__FIELD for a field of a stage's config."""
    for key, value in parse_kv(list(pairs or [])).items():
        stage, sep, name = key.partition("__")
        target = getattr(cfg, stage, None) if sep else cfg
        fname = name if sep else key
        if target is None or not dataclasses.is_dataclass(target) or \
                fname not in {f.name for f in dataclasses.fields(target)}:
            raise InputError(f"--set {key}: no such config field (see RUN/config.json of any run for the names)")
        _check_setting(key, getattr(target, fname), value)
        try:
            if sep:
                cfg = dataclasses.replace(cfg, **{stage: dataclasses.replace(target, **{fname: value})})
            else:
                cfg = dataclasses.replace(cfg, **{fname: value})
        except (TypeError, ValueError) as e:
            raise InputError(f"--set {key}={value!r}: {e}") from None
    return cfg


def _check_setting(key: str, current: Any, value: Any) -> None:
    """A --set value of another kind than the field's default is refused in one line: `refine__marks=maybe` would
    otherwise be a truthy string and quietly turn the feature on. Numbers may widen (an int for a float field);
    a field whose default is None takes anything its own checks accept."""
    if current is None:
        return
    want: tuple[type, ...]
    if isinstance(current, bool):
        want = (bool,)
    elif isinstance(current, int):
        want = (int,)
    elif isinstance(current, float):
        want = (int, float)
    elif isinstance(current, (tuple, list)):
        want = (tuple, list)
    elif isinstance(current, str):
        want = (str,)
    else:
        return
    if not isinstance(value, want) or (isinstance(value, bool) and bool not in want):
        raise InputError(f"--set {key}={value!r}: expected {' or '.join(t.__name__ for t in want)} like its "
                         f"default {current!r}")


def _wants_state_demos(inputs: Sequence[str], resume: str | None) -> bool:
    """State demos: every input is a .npz (several files are one demo set), or --resume of a demos run."""
    if inputs:
        return all(str(i).endswith(".npz") for i in inputs)
    if resume:
        cfg_path = Path(resume) / "config.json"
        try:
            return cfg_path.is_file() and "demos" in json.loads(cfg_path.read_text())
        except (OSError, ValueError):
            return False  # the video path says what is wrong with it
    return False


def _check_device(device: str | None) -> None:
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise InputError("--device cuda: no CUDA device is available here; use --device cpu")


def _probe_env(env_id: str, env_kwargs: dict[str, Any]) -> None:
    """Make the env once before the run folder exists: a bad --env / --env-kwargs leaves nothing behind."""
    from vidimit.explorer import check_env, make_env, render_rgb

    env = make_env(env_id, env_kwargs)
    try:
        check_env(env, env_id)
        env.reset(seed=0)
        render_rgb(env, env_id)
    finally:
        env.close()

LogFn = Callable[[str, int, float], None]
