"""How much the rerun viewer costs a learn-like run, `--rerun save` against `--rerun off`, in one process.

The workload resembles `vidimit learn` on Flapper, without the training: expert videos played by the scripted
expert (frame, detection, prediction, inferred action per frame), explorer steps in the env (estimated reward
every step, TD loss every 4th, frames offered every step), dynamics and policy losses, and a few evaluation
episodes. Each part runs twice, once with a NullViewer and once with a saving viewer, on the same frames; the
difference is the logging cost: wall time, CPU time of the calling thread (what the training loop waits for) and
CPU time of the process (the JPEG encoder thread included). The learning itself (LSTM, DQN, CNN) is left out, so
these are the viewer's absolute costs, to set against a learn run's wall time.

    .venv/bin/python bench/bench_viewer.py                 # ~1 min on 2 cores
    .venv/bin/python bench/bench_viewer.py --videos 20 --frames 1000 --explorer-steps 100000   # size bound
    .venv/bin/python bench/bench_viewer.py --recordings recordings/flapper                    # the demo's size
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import vidimit  # noqa: F401  (headless pygame)


def rollout_frames(n_frames: int, seed: int) -> tuple[list[np.ndarray], list[tuple[float, float]], list[int]]:
    """A Flapper episode played by the scripted expert: frames, bird centres, actions (restarts when it ends)."""
    import gymnasium as gym

    import vidimit.envs  # noqa: F401
    from vidimit.envs.experts import get_expert

    env = gym.make("vidimit/Flapper-v0", render_mode="rgb_array")
    expert = get_expert("vidimit/Flapper-v0", env)
    obs, info = env.reset(seed=seed)
    expert.reset()
    frames, pos, acts = [obs], [(info["bird_x"], info["bird_y"])], []
    while len(frames) < n_frames:
        a = expert.act(obs, info)
        obs, _, term, trunc, info = env.step(a)
        acts.append(int(a))
        frames.append(obs)
        pos.append((info["bird_x"], info["bird_y"]))
        if term or trunc:
            obs, info = env.reset(seed=seed + len(frames))
            expert.reset()
    env.close()
    acts.append(0)
    return frames, pos, acts


class _Clock:
    """Wall time, this thread's CPU (what the training loop waits for) and the process's CPU (all threads, the
    JPEG encoder's included) per stage. CPU times are less disturbed than wall time by other jobs on the cores."""

    def __init__(self) -> None:
        self.rows: dict[str, tuple[float, float, float]] = {}

    def start(self) -> None:
        self._t = (time.perf_counter(), time.thread_time(), time.process_time())

    def stop(self, name: str) -> None:
        now = (time.perf_counter(), time.thread_time(), time.process_time())
        self.rows[name] = tuple(b - a for a, b in zip(self._t, now, strict=True))


def workload(viewer, frames, pos, acts, args) -> dict[str, tuple[float, float, float]]:
    """Every logging call a learn run makes, timed per stage (the frames are precomputed and shared)."""
    c = _Clock()
    n = len(frames)
    c.start()
    for k in range(args.videos):  # as learn should: announce every video first, for an even frame stride
        viewer.video_start(k, args.frames, name=f"expert_{k:04d}.mp4")
    for k in range(args.videos):
        for i in range(args.frames):
            f = frames[(i + 37 * k) % n]
            p = pos[(i + 37 * k) % n]
            viewer.video_frame(k, i, f)
            viewer.video_phi(k, i, p if i % 50 else None, "bird")
            viewer.predictor_next_phi(k, i, (p[0] + 0.5, p[1] - 1.0), 1.1)
            viewer.inference_action(k, i, acts[i % n], 0.3, true_action=acts[i % n])
    c.stop("videos")
    c.start()
    for s in range(args.explorer_steps):
        viewer.reward_estimated(s, 0.5)
        viewer.explorer_frame(s, frames[s % n])
        if s % 4 == 0:
            viewer.explorer_td_loss(s, 0.1)
        if s % 200 == 199:
            viewer.explorer_return(s, 12.0)
    c.stop("explorer")
    c.start()
    for s in range(args.train_steps):
        viewer.dynamics_loss(s, 0.2)
        viewer.policy_loss(s, 0.6)
        if s % 10 == 0:
            viewer.policy_balanced_accuracy(s, 0.8)
    c.stop("train scalars")
    c.start()
    for ep in range(args.eval_episodes):
        for s in range(args.frames):
            viewer.eval_frame(ep, s, frames[s % n])
            viewer.eval_action(ep, s, acts[s % n])
        viewer.eval_return(ep, 10.0)
    c.stop("eval")
    c.start()
    viewer.close()  # waits for the encoder thread's queue
    c.stop("close")
    return c.rows


def demo_size(recordings: str, announce: bool, explorer_steps: int = 30_000, frame_every: int = 50) -> None:
    """The demo's .rrd, without the learning: every frame of the shipped videos with detection, prediction and
    inferred action as learn logs them, explorer frames (1 per `frame_every` steps) and a reward per step.
    `announce`: call video_start for every video first (one even video stride)."""
    from vidimit.video import list_videos, open_video
    from vidimit.viewer import make_viewer

    paths = list_videos([recordings])
    with tempfile.TemporaryDirectory() as d:
        v = make_viewer("save", Path(d))
        t0 = time.perf_counter()
        lengths = []
        if announce:
            from vidimit.video import probe_dataset

            for i, info in enumerate(probe_dataset(paths)):
                v.video_start(i, info.n_frames, name=Path(info.path).name)
        frame = None
        for i, p in enumerate(paths):
            n = 0
            for n, f in enumerate(open_video(p), 1):
                v.video_frame(i, n - 1, f)
                frame = f
            lengths.append(n)
        for i, n in enumerate(lengths):
            for t in range(n):
                v.video_phi(i, t, (74.0, 200.0 + t % 50), "agent")
                if t:
                    v.predictor_next_phi(i, t, (74.0, 201.0 + t % 50), 1.0)
                if t < n - 1:
                    v.inference_action(i, t, t % 2, 0.5)
        for s in range(explorer_steps):
            v.reward_estimated(s, 0.3)
            if s % frame_every == 0:
                v.explorer_frame(s, frame)
        v.close()
        size = (Path(d) / "run.rrd").stat().st_size / 1e6
    print(f"demo frames ({len(paths)} videos, {sum(lengths)} frames, video_start {'yes' if announce else 'no'}): "
          f"{v.n_logged.get('video/frame', 0)} expert frames kept, {v.n_logged.get('explorer/frame', 0)} explorer "
          f"frames, run.rrd {size:.1f} MB, {time.perf_counter() - t0:.0f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=10)
    ap.add_argument("--frames", type=int, default=400, help="frames per video (and per eval episode)")
    ap.add_argument("--distinct", type=int, default=400, help="distinct env frames rendered (then reused)")
    ap.add_argument("--explorer-steps", type=int, default=20000)
    ap.add_argument("--train-steps", type=int, default=2000, help="dynamics / policy training steps")
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--recordings", default=None, metavar="DIR",
                    help="instead: the .rrd size of the demo's frames from these videos (e.g. recordings/flapper)")
    args = ap.parse_args()
    if args.recordings:
        demo_size(args.recordings, announce=False)
        demo_size(args.recordings, announce=True)
        return

    from vidimit.viewer import NullViewer, make_viewer

    frames, pos, acts = rollout_frames(min(args.distinct, args.frames), seed=0)
    off = workload(NullViewer(), frames, pos, acts, args)
    with tempfile.TemporaryDirectory() as d:
        v = make_viewer("save", Path(d))
        on = workload(v, frames, pos, acts, args)
        size_mb = (Path(d) / "run.rrd").stat().st_size / 1e6
        n_logged = dict(v.n_logged)
        thin = {k: s.thin for k, s in v._streams.items()}

    print(f"\nworkload: {args.videos} videos x {args.frames} frames, {args.explorer_steps} explorer steps, "
          f"{args.train_steps} train steps, {args.eval_episodes} eval episodes x {args.frames} steps")
    print(f"{'stage':<14} {'off wall':>9} {'save wall':>9} {'main-thread cpu':>16} {'process cpu':>12}  (seconds)")
    for k in on:
        print(f"{k:<14} {off[k][0]:9.3f} {on[k][0]:9.3f} {on[k][1] - off[k][1]:16.3f} {on[k][2] - off[k][2]:12.3f}")
    tot = [sum(on[k][i] - off[k][i] for k in on) for i in range(3)]
    print(f"{'save - off':<14} {'':>9} {tot[0]:9.3f} {tot[1]:16.3f} {tot[2]:12.3f}")
    frames_logged = sum(n_logged.get(p, 0) for p in ("video/frame", "explorer/frame", "eval/frame"))
    per = ", ".join(f"{p.split('/')[0]} {n_logged.get(p, 0)}" for p in ("video/frame", "explorer/frame", "eval/frame"))
    print(f"\nrows logged: {sum(n_logged.values())} ({frames_logged} JPEG frames: {per}; thinning {thin})")
    print(f"run.rrd: {size_mb:.1f} MB")
    n_frames = args.videos * args.frames
    print(f"logging cost: {tot[0]:.2f} s wall, {tot[1]:.2f} s on the calling thread (of {tot[2]:.2f} s CPU in all; "
          f"the JPEG encoder thread has the rest): {1e3 * on['videos'][1] / n_frames:.2f} ms of calling thread per "
          f"expert frame (frame + detection + prediction + inferred action), "
          f"{1e6 * on['explorer'][1] / args.explorer_steps:.0f} us per explorer step")


if __name__ == "__main__":
    main()
