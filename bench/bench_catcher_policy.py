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
Any built-in game with a scripted expert works (--env, --videos); the figures in BENCHMARKS.md are Catcher's.
"""

from __future__ import annotations

import argparse
import json
import time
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


def play(policy, env_id: str, episodes: int, seed: int) -> dict:
    """Greedy episodes from `seed` up: return, length, action rates, agreement with the expert on its own states."""
    from vidimit.envs.experts import get_expert
    from vidimit.explorer import make_env, render_rgb
    from vidimit.frames import FrameStacker

    rets, lens, agree = [], [], []
    counts = np.zeros(policy.n_actions)
    for i in range(episodes):
        env = make_env(env_id, {})
        expert = get_expert(env_id, env)
        obs, info = env.reset(seed=seed + i)
        expert.reset()
        stacker = FrameStacker()
        stack = stacker.reset(render_rgb(env, env_id))
        ret, steps = 0.0, 0
        while True:
            a = int(policy.act_batch(stack[None])[0])
            agree.append(a == int(expert.act(obs, info)))
            counts[a] += 1
            obs, r, term, trunc, info = env.step(a)
            ret, steps = ret + float(r), steps + 1
            stack = stacker.push(render_rgb(env, env_id))
            if term or trunc:
                break
        env.close()
        rets.append(ret)
        lens.append(steps)
    return {"return": float(np.mean(rets)), "std": float(np.std(rets)), "mean_length": float(np.mean(lens)),
            "play_rates": (counts / counts.sum()).round(3).tolist(), "on_policy_agreement": float(np.mean(agree))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default=str(ROOT / "recordings" / "catcher"))
    ap.add_argument("--env", default="vidimit/Catcher-v0")
    ap.add_argument("--run", default=None, help="train on this run's inferred actions instead of truth/")
    ap.add_argument("--frames", choices=("video", "env"), default="video")
    ap.add_argument("--set", nargs="*", default=[], metavar="K=V")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=20)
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
    pol = train_policy(video80 if a.frames == "video" else env80, labels, valid, n, cfg, a.seed)
    train_s = time.perf_counter() - t0
    av, rv = agreement(pol, video80, truth)
    ae, re_ = agreement(pol, env80, truth)
    out = {"env": env_id, "labels": a.run or "truth", "frames": a.frames, "set": a.set, "seed": a.seed,
           "train_seconds": round(train_s, 1), "best_step": pol.stats.best_step, "steps": pol.stats.steps,
           "agreement_video_frames": round(av, 4), "recall_video_frames": np.round(rv, 3).tolist(),
           "agreement_env_frames": round(ae, 4), "recall_env_frames": np.round(re_, 3).tolist(),
           **play(pol, env_id, a.episodes, 1000)}
    print(json.dumps(out), flush=True)
    if a.json:
        with open(a.json, "a") as f:
            f.write(json.dumps(out) + "\n")


if __name__ == "__main__":
    main()
