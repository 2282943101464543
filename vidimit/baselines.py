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

import json
import sys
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
                         env_id: str | None = None, env_kwargs: Mapping[str, Any] | None = None,
                         match_levels: bool = True) -> TrainedPolicy:
    """Behaviour cloning on the videos' frames with their TRUE actions (truth/), through `train_policy`.

    `inputs`: video files or folders (as for `vidimit learn`). `frames80`: the videos' preprocessed frames
    if the caller has them already (one array per video, in `list_videos(inputs)` order). `env_id`: the env the
    policy will play; videos of its shape at another resolution are then rescaled to its size first, and the
    policy sees its frames at the videos' grey levels, as learn's does (`match_levels`; the offset from `seed`'s
    random play; given frames too).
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
    policy = train_policy(list(frames80), actions, None, n_actions, cfg or PolicyConfig(), seed=seed, log=log)
    if env_id is not None and match_levels:
        from vidimit.explorer import env_level_offset
        from vidimit.frames import LEVEL_MAX
        from vidimit.policy import at_env_levels

        offset = env_level_offset(frames80, env_id, env_kwargs, seed)
        if abs(offset) <= LEVEL_MAX:
            at_env_levels(policy, offset)
    return policy


class ExpertActor:
    """The env's scripted expert as a rollout Actor (it reads the true state in `info`); it plays the env's own
    actions, which it hands on as vidimit's indices (`vidimit.envs.ActionIndex`)."""

    def __init__(self, env_id: str, env: Any = None):
        from vidimit.envs import action_start
        from vidimit.envs.experts import get_expert

        self.expert = get_expert(env_id, env)
        self.start = action_start(env)

    def reset(self) -> None:
        self.expert.reset()

    def act(self, stack_u8: np.ndarray, obs: Any, info: dict[str, Any]) -> int:
        return int(self.expert.act(obs, info)) - self.start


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


# --------------------------------------------------------------------------------------------------------------
# `vidimit compare`: the table of every method on the same seeds


def _train_seed(src: Path) -> int:
    cfg = (src if src.is_dir() else src.parent) / "config.json"
    try:
        return int(json.loads(cfg.read_text(encoding="utf-8")).get("seed", 0))
    except (OSError, ValueError, AttributeError, TypeError):
        return 0


def _run_explorer_settings(src: Path | None) -> tuple[object, int | None, int]:
    """(ExplorerConfig, env steps, seed) of a discrete learn run folder; defaults where there is none."""
    from vidimit.explorer import ExplorerConfig

    if src is None or not src.is_dir() or not (src / "config.json").is_file():
        return ExplorerConfig(), None, _train_seed(src) if src is not None else 0
    from vidimit.learn import config_from_dict

    try:
        d = json.loads((src / "config.json").read_text(encoding="utf-8"))
        cfg = config_from_dict(d)
    except (OSError, ValueError, TypeError):
        return ExplorerConfig(), None, _train_seed(src)
    steps = None
    if (src / "summary.json").is_file():
        try:
            steps = int(json.loads((src / "summary.json").read_text(encoding="utf-8"))["env_steps"])
        except (OSError, ValueError, KeyError, TypeError):
            steps = None
    return cfg.explorer, steps or cfg.budget_steps, cfg.seed


def compare_command(policies: Sequence[str], *, expert: bool = False, bc_true: str | None = None,
                    dqn_estimated: bool = False, dqn_true: bool = False, dqn_steps: int | None = None,
                    env: str | None = None, env_kwargs: Sequence[str] | None = None, episodes: int = 20,
                    seed: int = 1000, max_steps: int | None = None, as_json: bool = False) -> dict[str, Any]:
    """`vidimit compare RUN|POLICY ...`: every policy and the baselines asked for, on the same env and episode
    seeds; prints the side-by-side table (or one JSON object) and returns it as a dict.

    bc_true: a recordings folder (its truth/) to train BC from the true actions on, with the first policy's
    settings and run seed. dqn_estimated: the first RUN's own explorer. dqn_true: the same DQN on the env's true
    reward, with the first RUN's explorer settings and env-step budget unless dqn_steps.
    """
    from vidimit.evaluate import DEFAULT_ENV_ID, evaluate, resolve_policy
    from vidimit.runs import parse_kv

    if not policies and not expert and not bc_true and not dqn_true:
        raise InputError("nothing to compare: give RUN|POLICY arguments, --expert, --bc-true DIR or --dqn-true")
    if dqn_estimated and not (policies and Path(policies[0]).is_dir()):
        raise InputError("--dqn-estimated needs a run folder as the first RUN (it plays RUN/checkpoint/explorer.zip)")
    if dqn_steps is not None and dqn_steps < 1:
        raise InputError(f"--dqn-steps must be >= 1, got {dqn_steps}")
    kwargs = dict(parse_kv(env_kwargs)) if env_kwargs is not None else None
    loaded = []
    for name in policies:
        src = Path(name)
        if not src.exists():
            raise InputError(f"{src}: no such run folder or policy checkpoint")
        policy, meta = resolve_policy(src)
        loaded.append((name, src, policy, meta))
    env_id = env or (loaded[0][3].get("env_id") if loaded else None) or DEFAULT_ENV_ID
    if kwargs is None:
        kwargs = dict((loaded[0][3].get("env_kwargs") if loaded and not env else None) or {})
    common = {"episodes": episodes, "seed": seed, "max_steps": max_steps}
    rows: list[tuple[str, object]] = []
    if expert:
        rows.append(("expert", evaluate_expert(env_id, kwargs, progress=True, **common)))
    if bc_true:
        cfg = loaded[0][2].cfg if loaded else None
        train_seed = _train_seed(loaded[0][1]) if loaded else 0
        sys.stderr.write(f"training BC from the true actions in {bc_true} (seed {train_seed}) ...\n")
        bc = bc_from_true_actions([bc_true], n_actions=loaded[0][2].n_actions if loaded else 2, cfg=cfg,
                                  seed=train_seed, env_id=env_id, env_kwargs=kwargs)
        rows.append(("bc-true", evaluate(bc, env_id, kwargs, progress=True, **common)))
    if dqn_estimated:
        dqn = explorer_dqn(loaded[0][1])
        rows.append((f"dqn-estimated ({dqn.steps} steps)", rollouts(dqn, None, env_id, kwargs, progress=True,
                                                                    desc="dqn-estimated", **common)))
    if dqn_true:
        ecfg, steps, train_seed = _run_explorer_settings(loaded[0][1] if loaded else None)
        steps = dqn_steps or steps
        if steps is None:
            raise InputError("--dqn-true without a run folder needs --dqn-steps N")
        sys.stderr.write(f"training DQN on the true reward for {steps} env steps (seed {train_seed}) ...\n")
        dqn = train_dqn_true_reward(env_id, kwargs, steps, ecfg, seed=train_seed)
        rows.append((f"dqn-true ({steps} steps)", rollouts(dqn, None, env_id, kwargs, progress=True,
                                                           desc="dqn-true", **common)))
    for name, _src, policy, _meta in loaded:
        rows.append((name, evaluate(policy, env_id, kwargs, progress=True, **common)))

    ref = {name: res.mean_return for name, res in rows if name in ("expert", "bc-true")}
    base = len(rows) - len(loaded) if loaded else 0  # the first RUN|POLICY, else the first row
    out = {"env_id": env_id, "env_kwargs": kwargs, "methods": [], "paired_against": rows[base][0]}
    for i, (name, res) in enumerate(rows):
        d = {"name": name, **res.to_dict()}
        for r, v in ref.items():
            d[f"pct_of_{r.replace('-', '_')}"] = 100 * res.mean_return / v if v else None
        if i != base:
            d["paired"] = paired_returns(res.returns, rows[base][1].returns)
        out["methods"].append(d)
    if as_json:
        sys.stdout.write(json.dumps(out) + "\n")
        return out
    paired = len(rows) > 1
    head = (["method", "return", "length", "score", "action rates"] + [f"% {r}" for r in ref]
            + (["vs the first: paired diff (z; better/equal/worse)"] if paired else []))
    table = [head]
    for d in out["methods"]:
        score = "-" if d["mean_score"] is None else f"{d['mean_score']:.2f} ± {d['std_score']:.2f}"
        pr = d.get("paired")
        vs = "-" if pr is None else (f"{pr['mean_diff']:+.2f} ± {_fmt(pr['se'], '.2f')} (z {_fmt(pr['z'], '+.2f')}; "
                                     f"{pr['better']}/{pr['equal']}/{pr['worse']})")
        table.append([d["name"], f"{d['mean_return']:.2f} ± {d['std_return']:.2f}",
                      f"{d['mean_length']:.1f}", score, " ".join(f"{r:.3f}" for r in d["action_rates"])]
                     + [f"{d[f'pct_of_{r.replace(chr(45), chr(95))}']:.1f}" for r in ref] + ([vs] if paired else []))
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    lines = [f"compare on {env_id}{' ' + str(kwargs) if kwargs else ''}, {episodes} episodes, "
             f"seeds {seed}..{seed + episodes - 1}"]
    for k, row in enumerate(table):
        lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    if paired:
        close = [d["name"] for d in out["methods"]
                 if d.get("paired") and d["paired"]["z"] is not None and abs(d["paired"]["z"]) < 2]
        lines.append(f"paired: every method on the same {episodes} seeds, its return minus {rows[base][0]}'s, ± its "
                     "standard error" + (f"; within 2 standard errors, so {episodes} episodes cannot tell them "
                                         f"apart: {', '.join(close)}" if close else ""))
    sys.stdout.write("\n".join(lines) + "\n")
    return out


def _fmt(v: float | None, spec: str) -> str:
    """A figure for a table, "-" where there is none."""
    return "-" if v is None else format(v, spec)


def paired_returns(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """a against b, episode by episode on the same seeds: the mean difference, its standard error, the paired z
    (vidimit.refine.paired_z) and how many episodes a did better, the same, worse. Two policies' means on 50
    episodes differ by a few points by luck alone; the pairing removes the seeds' share of it."""
    from vidimit.refine import paired_z

    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else None  # None: one episode has no spread
    z = paired_z(a, b) if len(d) > 1 else None
    z = None if z is None or not np.isfinite(z) else z  # +-inf (every episode by the same amount) is no JSON
    return {"mean_diff": float(d.mean()), "se": se, "z": z, "better": int((d > 0).sum()),
            "equal": int((d == 0).sum()), "worse": int((d < 0).sum())}
