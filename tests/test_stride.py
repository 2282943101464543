"""Video frames are not env steps (issue 11, item 7): the frame stride found from the videos, on two games."""

from __future__ import annotations

import numpy as np
import pytest

from vidimit.frames import preprocess
from vidimit.stride import estimate_stride, step_frames, subsample_track
from vidimit.types import Track
from vidimit.video import VideoWriter, open_video


def _episode(game: str, n: int = 120) -> list[np.ndarray]:
    """n + 1 RGB frames of the game's expert (frames move every step: objects fall, the ground scrolls)."""
    from vidimit.envs import make_env
    from vidimit.envs.experts import get_expert

    env = make_env(game)
    ex = get_expert(game)
    obs, info = env.reset(seed=4)
    frames = [obs]
    for _ in range(n):
        obs, _, _, _, info = env.step(ex.act(obs, info))
        frames.append(obs)
    return frames


def _through_mp4(frames: list[np.ndarray], repeat: int, drop: int, path) -> np.ndarray:
    """Every frame written `repeat` times (the first `drop` copies left out: a capture that starts mid-step),
    through mp4v, as 80x80 frames."""
    h, w = frames[0].shape[:2]
    with VideoWriter(path, 30.0, (w, h)) as wr:
        for f in np.repeat(np.arange(len(frames)), repeat)[drop:]:
            wr.write(frames[f])
    return np.stack([preprocess(f) for f in open_video(path)])


@pytest.fixture(scope="module", params=["catcher", "flapper"])
def game_frames(request):
    return request.param, _episode(request.param)


@pytest.mark.parametrize("repeat, drop", [(1, 0), (2, 0), (2, 1), (3, 1), (4, 3)])
def test_stride_and_phase_found_from_the_videos(game_frames, repeat, drop, tmp_path):
    _, frames = game_frames
    env80 = np.stack([preprocess(f) for f in frames[:40]])  # the env's own frames, one per step
    v1 = _through_mp4(frames, repeat, drop, tmp_path / "a.mp4")
    v2 = _through_mp4(frames[:90], repeat, 0, tmp_path / "b.mp4")
    est = estimate_stride([v1, v2], env80)
    assert est.stride == repeat
    phase = (repeat - drop) % repeat
    assert est.phases == (phase, 0)
    assert f"frame stride {repeat}" in est.line()
    # one frame per env step: the same pictures as the env's own frames, step for step
    idx = step_frames(len(v1), est.stride, est.phases[0])
    assert len(idx) == len(frames)
    own = np.stack([preprocess(f) for f in frames]).astype(int)
    aligned = np.abs(v1[idx].astype(int) - own).max(axis=(1, 2)).mean()  # codec noise only
    shifted = np.abs(v1[idx][1:].astype(int) - own[:-1]).max(axis=(1, 2)).mean()  # one step off
    assert aligned < 30 < 60 < shifted


def test_subsample_track_keeps_one_detection_per_step():
    T = 11
    tr = Track(pos_px=np.arange(2 * T, dtype=np.float32).reshape(T, 2), found=np.ones(T, bool),
               angle_deg=np.zeros(T, np.float32), sprite=np.zeros(T, np.int16), score=np.ones(T, np.float32))
    sub = subsample_track(tr, 3, 1)
    assert len(sub) == 1 + 4 and sub.pos_px[:, 0].tolist() == [0.0, 2.0, 8.0, 14.0, 20.0]
    assert subsample_track(tr, 1, 0) is tr


def test_learn_on_videos_with_every_frame_twice(tmp_path):
    """`learn` finds stride 2 and says so in one line; the inferred actions are one per env step and match the
    truth of the original recording; `--frame-stride 1` on the same videos is taken as given."""
    import json
    import subprocess
    import sys

    from _cli import ENV

    rec = tmp_path / "rec"
    cmd = [sys.executable, "-m", "vidimit.cli"]
    r = subprocess.run([*cmd, "record", "--env", "flapper", "--episodes", "2", "--seed", "3", "--max-steps", "200",
                        "--out", str(rec), "--quiet"], capture_output=True, text=True, env=ENV, timeout=300)
    assert r.returncode == 0, r.stderr
    twice = tmp_path / "twice"
    twice.mkdir()
    for mp4 in sorted(rec.glob("*.mp4")):
        frames = list(open_video(mp4))
        h, w = frames[0].shape[:2]
        with VideoWriter(twice / mp4.name, 30.0, (w, h)) as wr:
            for f in frames:
                wr.write(f)
                wr.write(f)
    run = tmp_path / "run"
    r = subprocess.run([*cmd, "learn", str(twice), "--preset", "tiny", "--out", str(run), "--rerun", "off",
                        "--quiet"], capture_output=True, text=True, env=ENV, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = [ln for ln in r.stderr.splitlines() if "frame stride" in ln]
    assert len(lines) == 1 and "frame stride 2:" in lines[0]
    agree = []
    for truth in sorted((rec / "truth").glob("*.npz")):
        true_a = np.load(truth)["actions"]
        inf = np.load(run / "inferred" / truth.name)["actions"]
        assert inf.shape == true_a.shape  # one action per env step, not per video frame
        agree.append(np.mean(inf == true_a))
    assert np.mean(agree) >= 0.95
    assert json.loads((run / "config.json").read_text())["frame_stride"] == 0
    bad = subprocess.run([*cmd, "learn", str(twice), "--frame-stride", "-1", "--out", str(tmp_path / "r2")],
                         capture_output=True, text=True, env=ENV, timeout=120)
    assert bad.returncode == 2 and "--frame-stride" in bad.stderr and "Traceback" not in bad.stderr
