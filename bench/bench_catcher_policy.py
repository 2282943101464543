"""Why a cloned policy plays worse than it agrees: retrain the CNN policy with a setting, agree offline, play.

    .venv/bin/python bench/bench_catcher_policy.py --set frame_mean=False noise_floor=0      # BC from truth/
    .venv/bin/python bench/bench_catcher_policy.py --frames env --set early_stop=False       # on the env's frames
    .venv/bin/python bench/bench_catcher_policy.py --run runs/bench-game-catcher-s0          # a run's inferred actions

Trains `PolicyConfig(**--set)` (seed --seed) on the recordings' videos with their TRUE actions (truth/), or with
RUN's inferred actions (--run), and reports, besides the return over --episodes episodes from seed 1000:
- agreement with the expert on the video frames it was trained on, and on the ENV's frames of the same states
  (each recorded episode replayed in the env from its seed with its true actions: the same states, the env's own
  rendering): the gap between the two is what the video codec costs the policy;
- on-policy agreement: in its own play, how often the policy chose what the scripted expert would have chosen in
  the state it was in (the expert reads the env's state; the policy never sees it).
--frames env trains on those env frames instead (no codec at all: the policy's ceiling on this data).
Diagnostics of why it plays worse than it agrees (Catcher's figures in BENCHMARKS.md):
- --probe (Catcher only): states the expert's data hardly has, the paddle standing still with an object falling
  d px to its side: how often the policy presses towards it, by |d| (the expert: always, beyond 3 px);
- --oracle-rounds N: N rounds of DAgger labelled by the SCRIPTED expert (an upper bound: vidimit has no expert to
  ask), to tell the states the clone never saw from what the network cannot learn;
- --labels-run RUN: in the policy's own states, RUN's model-based DAgger label (refine method "dagger": f and the
  predictor) against the scripted expert's action: would refine's DAgger teach the right thing?
--policy CKPT plays a checkpoint instead of training one (e.g. RUN/policy_bc.pt, the clone of a learn).
Any built-in game with a scripted expert works (--env, --videos); the figures in BENCHMARKS.md are Catcher's.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def env_frames80(env_id: str, seed: int, actions: np.ndarray) -> np.ndarray:
    """[T+1, 80, 80]: the env's own frames of a recorded episode, replayed from its seed with its actions."""
    from vidimit.explorer import make_env, render_rgb
    from vidimit.frames import preprocess

    env = make_env(env_id, {})
    env.reset(seed=int(seed))
    out = [preprocess(render_rgb(env, env_id))]
    for a in actions:
        env.step(int(a))
        out.append(preprocess(render_rgb(env, env_id)))
    env.close()
    return np.stack(out)


def agreement(policy, frames: list[np.ndarray], actions: list[np.ndarray]) -> tuple[float, list[float]]:
    from vidimit.frames import stack_frames

    pred = np.concatenate([policy.act_batch(stack_frames(f)[: len(a)]) for f, a in zip(frames, actions, strict=True)])
    lab = np.concatenate(actions)
    recall = [float(np.mean(pred[lab == c] == c)) for c in range(policy.n_actions) if np.any(lab == c)]
    return float(np.mean(pred == lab)), recall


@dataclass(frozen=True)
class Step:
    """One env step of `beside_expert`: the state before it (its rgb frame and frame stack), the policy's action
    (taken), the scripted expert's action there (only asked), the reward and the state after it."""

    episode: int
    t: int
    frame: np.ndarray
    stack: np.ndarray
    action: int
    expert_action: int
    reward: float
    next_frame: np.ndarray
    next_stack: np.ndarray
    done: bool


def beside_expert(policy, env_id: str, episodes: int, seed: int) -> Iterator[Step]:
    """The policy plays `episodes` greedy episodes from `seed` up; in every state it visits the scripted expert is
    asked what it would do there, and never acts. What `play`, `oracle_episodes` and `model_labels` each read."""
    from vidimit.envs.experts import get_expert
    from vidimit.explorer import make_env, render_rgb
    from vidimit.frames import FrameStacker

    for i in range(episodes):
        env = make_env(env_id, {})
        expert = get_expert(env_id, env)
        obs, info = env.reset(seed=seed + i)
        expert.reset()
        stacker = FrameStacker()
        frame = render_rgb(env, env_id)
        stack = stacker.reset(frame)
        t = 0
        while True:
            a = int(policy.act_batch(stack[None])[0])
            e = int(expert.act(obs, info))
            obs, r, term, trunc, info = env.step(a)
            next_frame = render_rgb(env, env_id)
            next_stack = stacker.push(next_frame)
            done = bool(term or trunc)
            yield Step(i, t, frame, stack, a, e, float(r), next_frame, next_stack, done)
            if done:
                break
            frame, stack, t = next_frame, next_stack, t + 1
        env.close()


def play(policy, env_id: str, episodes: int, seed: int) -> dict:
    """Greedy episodes from `seed` up: return, length, action rates, agreement with the expert on its own states."""
    rets, lens, agree = [], [], []
    counts = np.zeros(policy.n_actions)
    ret = 0.0
    for st in beside_expert(policy, env_id, episodes, seed):
        agree.append(st.action == st.expert_action)
        counts[st.action] += 1
        ret += st.reward
        if st.done:
            rets.append(ret)
            lens.append(st.t + 1)
            ret = 0.0
    return {"return": float(np.mean(rets)), "std": float(np.std(rets)), "mean_length": float(np.mean(lens)),
            "play_rates": (counts / counts.sum()).round(3).tolist(), "on_policy_agreement": float(np.mean(agree))}


def probe(policy, env_id: str) -> dict:
    """Catcher only: the policy's answer in states its expert's data hardly has: the paddle standing still (for the
    whole stack), one object falling `d` px (centre to centre) to its side, at several heights. Returns, by |d|,
    how often the policy pressed towards the object, and how often the expert would have."""
    from vidimit.envs.experts import get_expert
    from vidimit.explorer import make_env, render_rgb
    from vidimit.frames import FrameStacker

    env = make_env(env_id, {})
    expert = get_expert(env_id, env)
    bins = {"0-3": [], "4-8": [], "9-16": [], "17-32": [], "33+": []}
    exp_bins = {k: [] for k in bins}
    for px in (20, 50, 72, 100, 124):
        for d in range(-40, 41, 2):
            xo = px + 7 + d  # the object's centre (xo + 0.5) is d px from the paddle's (px + 7.5)
            if not 0 <= xo <= 158:
                continue
            for y0 in (25, 55, 85, 115, 145):
                obs, info = env.reset(seed=0, options={"paddle_x": px, "objects": [(xo, y0)]})
                stacker = FrameStacker()
                stack = stacker.reset(render_rgb(env, env_id))
                for _ in range(3):
                    obs, _, _, _, info = env.step(0)
                    stack = stacker.push(render_rgb(env, env_id))
                a = int(policy.act_batch(stack[None])[0])
                e = int(expert.act(obs, info))
                toward = 1 if d > 0 else 2
                ad = abs(d)
                k = "0-3" if ad <= 3 else "4-8" if ad <= 8 else "9-16" if ad <= 16 else "17-32" if ad <= 32 else "33+"
                bins[k].append(a == 0 if ad <= 3 else a == toward)
                exp_bins[k].append(e == 0 if ad <= 3 else e == toward)
    env.close()
    return {"probe_policy": {k: round(float(np.mean(v)), 3) for k, v in bins.items() if v},
            "probe_expert": {k: round(float(np.mean(v)), 3) for k, v in exp_bins.items() if v}}


def oracle_episodes(policy, env_id: str, episodes: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """An UPPER BOUND only (the product has no expert to ask): the policy plays; each state it visits is labelled
    with the scripted expert's action there (DAgger, Ross et al. 2011). [T+1, 80, 80] frames, [T] labels."""
    frames, labels = [], []
    for st in beside_expert(policy, env_id, episodes, seed):
        if st.t == 0:
            fr, lab = [st.stack[-1]], []
        lab.append(st.expert_action)
        fr.append(st.next_stack[-1])
        if st.done:
            frames.append(np.stack(fr))
            labels.append(np.asarray(lab, np.int64))
    return frames, labels


def model_labels(policy, run: Path, env_id: str, episodes: int, seed: int) -> dict:
    """What refine's model-based DAgger would teach: the policy plays greedily; in each state it visits, RUN's model
    label (argmin_a |f(phi_t, a, actions before) - the predictor's next phi|, `vidimit.refine.Signals.label`) is set
    beside the scripted expert's action. Returns how often they agree, overall, where the policy's own action was
    wrong, and where the label is confident (margin >= RefineConfig().dagger_min_margin)."""
    import sys

    sys.path.insert(0, str(ROOT / "bench"))
    from refine_proto import run_inputs

    from vidimit.refine import RefineConfig

    _, _, _, _, sig = run_inputs(run)
    min_margin = RefineConfig().dagger_min_margin
    lab, exp, act, conf = [], [], [], []
    taken: list[int] = []
    for st in beside_expert(policy, env_id, episodes, seed):
        if st.t == 0:
            sig.reset(st.frame, st.stack[-1])
            taken = []
        label, margin = sig.label(taken[::-1])
        lab.append(label)
        conf.append(margin >= min_margin)
        exp.append(st.expert_action)
        act.append(st.action)
        taken.append(st.action)
        sig.step(st.next_frame, st.next_stack[-1])
    lab, exp, act, conf = (np.asarray(x) for x in (lab, exp, act, conf))
    wrong = act != exp
    return {"label_steps": len(lab), "label_vs_expert": round(float(np.mean(lab == exp)), 4),
            "label_vs_expert_where_policy_wrong": round(float(np.mean(lab[wrong] == exp[wrong])), 4),
            "label_confident_fraction": round(float(np.mean(conf)), 4),
            "label_vs_expert_confident": round(float(np.mean(lab[conf] == exp[conf])), 4),
            "policy_vs_expert": round(float(np.mean(~wrong)), 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default=str(ROOT / "recordings" / "catcher"))
    ap.add_argument("--env", default="vidimit/Catcher-v0")
    ap.add_argument("--run", default=None, help="train on this run's inferred actions instead of truth/")
    ap.add_argument("--frames", choices=("video", "env"), default="video")
    ap.add_argument("--set", nargs="*", default=[], metavar="K=V")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--probe", action="store_true", help="Catcher: also the still-paddle probe (see probe)")
    ap.add_argument("--oracle-rounds", type=int, default=0,
                    help="then this many DAgger rounds labelled by the scripted expert (an upper bound, not vidimit)")
    ap.add_argument("--oracle-episodes", type=int, default=10, help="episodes per oracle round (seeds 5000 up)")
    ap.add_argument("--policy", default=None, help="play this checkpoint instead of training one (e.g. a run's clone)")
    ap.add_argument("--labels-run", default=None,
                    help="also score RUN's model-based DAgger labels against the expert in the policy's own states")
    ap.add_argument("--save", default=None, help="save the trained policy here (a checkpoint)")
    ap.add_argument("--json", default=None, help="append the result as one line to this file")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from vidimit.baselines import load_frames80, load_true_actions
    from vidimit.envs import make_env, resolve_env_id
    from vidimit.policy import PolicyConfig, train_policy
    from vidimit.runs import parse_kv
    from vidimit.video import list_videos

    env_id = resolve_env_id(a.env)
    videos = list_videos([a.videos])
    truth = load_true_actions(videos)
    seeds = list(range(len(videos)))  # vidimit record: episode i from seed i, unless the manifest says otherwise
    manifest = Path(a.videos) / "manifest.json"
    if manifest.is_file():
        seeds = [int(s) for s in json.loads(manifest.read_text()).get("seeds", seeds)]
    video80 = [load_frames80(v) for v in videos]
    env80 = [env_frames80(env_id, s, t) for s, t in zip(seeds, truth, strict=True)]
    if a.run:
        inf = [np.load(Path(a.run) / "inferred" / f"{v.stem}.npz") for v in videos]
        labels, valid = [i["actions"] for i in inf], [i["valid"] for i in inf]
    else:
        labels, valid = truth, None
    cfg = PolicyConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in parse_kv(a.set).items()})
    n = int(make_env(env_id).action_space.n)
    t0 = time.perf_counter()
    if a.policy:
        from vidimit.policy import load_policy

        pol = load_policy(a.policy)[0]
    else:
        pol = train_policy(video80 if a.frames == "video" else env80, labels, valid, n, cfg, a.seed)
    train_s = time.perf_counter() - t0
    rounds = []
    if a.oracle_rounds:
        tr_frames = list(video80 if a.frames == "video" else env80)
        tr_labels = list(labels)
        tr_valid = None if valid is None else list(valid)
        for r in range(a.oracle_rounds):
            rounds.append({"round": r, **play(pol, env_id, a.episodes, 1000)})
            print(json.dumps(rounds[-1]), flush=True)
            f, lab = oracle_episodes(pol, env_id, a.oracle_episodes, 5000 + r * a.oracle_episodes)
            tr_frames += f
            tr_labels += lab
            if tr_valid is not None:
                tr_valid += [np.ones(len(x), bool) for x in lab]
            pol = train_policy(tr_frames, tr_labels, tr_valid, n, cfg, a.seed)
    av, rv = agreement(pol, video80, truth)
    ae, re_ = agreement(pol, env80, truth)
    out = {"env": env_id, "policy": a.policy, "labels": a.run or "truth", "frames": a.frames, "set": a.set,
           "seed": a.seed, "train_seconds": round(train_s, 1),
           "best_step": pol.stats.best_step if pol.stats else None, "steps": pol.stats.steps if pol.stats else None,
           "agreement_video_frames": round(av, 4), "recall_video_frames": np.round(rv, 3).tolist(),
           "agreement_env_frames": round(ae, 4), "recall_env_frames": np.round(re_, 3).tolist(),
           **({"oracle_rounds": rounds} if rounds else {}),
           **(model_labels(pol, Path(a.labels_run), env_id, 5, 1000) if a.labels_run else {}),
           **(probe(pol, env_id) if a.probe else {}), **play(pol, env_id, a.episodes, 1000)}
    if a.save:
        from vidimit.policy import save_policy

        save_policy(a.save, pol, {"env_id": env_id, "env_kwargs": {}})
    print(json.dumps(out), flush=True)
    if a.json:
        with open(a.json, "a") as f:
            f.write(json.dumps(out) + "\n")


if __name__ == "__main__":
    main()
