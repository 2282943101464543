"""The expert frames at the env's grey levels (vidimit.frames.level_offset, learn's `at_env_levels`): the mp4 of
`vidimit record` renders Flapper's and Catcher's scenes darker than the envs do, and learn brings them back, so
that the policy sees video and env frames alike. Catcher's BC from the true actions pressed nothing in the env
without it (BENCHMARKS.md, "Session 24")."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from _cli import cli, record

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.baselines import load_frames80
from vidimit.explorer import env_frames80
from vidimit.frames import LEVEL_MAX, level_offset, shift_levels, stack_frames
from vidimit.learn import LearnConfig, config_from_dict, config_to_dict
from vidimit.policy import PolicyConfig, at_env_levels, load_policy, train_policy
from vidimit.video import list_videos


def test_the_offset_is_the_scenes_not_what_moves():
    rng = np.random.default_rng(0)
    scene = rng.integers(20, 230, (80, 80)).astype(np.int16)
    env = np.repeat(scene[None], 50, axis=0)
    video = env - 3 + rng.integers(-1, 2, env.shape)  # darker by 3, with codec-like noise
    for t in range(50):  # an agent that moves about, brighter than anything
        video[t, 10 + t % 40: 20 + t % 40, 30:40] = 255
        env[(t + 7) % 50, 50:60, 10 + t % 60: 20 + t % 60] = 0
    video, env = video.clip(0, 255).astype(np.uint8), env.astype(np.uint8)
    assert level_offset([video[:25], video[25:]], env) == 3
    assert level_offset([env], video) == -3
    assert shift_levels(video, 0) is video
    up = shift_levels(np.array([[0, 100, 254]], np.uint8), 3)
    assert up.dtype == np.uint8 and up.tolist() == [[3, 103, 255]]  # clipped, not wrapped
    assert shift_levels(np.array([[2, 100]], np.uint8), -3).tolist() == [[0, 97]]


@pytest.mark.parametrize("env_id", ["vidimit/Flapper-v0", "vidimit/Catcher-v0"])
def test_recorded_videos_are_darker_than_the_env_and_the_shift_matches_them(env_id, tmp_path):
    record(tmp_path, env_id, 2, 5, 300)
    video = [load_frames80(v) for v in list_videos([str(tmp_path)])]
    env = env_frames80(env_id, seed=0)
    assert env.shape == (200, 80, 80) and env.dtype == np.uint8
    off = level_offset(video, env)
    assert 1 <= off <= LEVEL_MAX, off  # the codec's offset (2 on OpenCV's mp4v)
    before = np.median(np.median(env, axis=0) - np.median(np.concatenate(video), axis=0).astype(float))
    after = np.median(np.median(env, axis=0) - np.median(np.concatenate([shift_levels(v, off) for v in video]),
                                                         axis=0).astype(float))
    assert abs(after) < abs(before) and abs(after) <= 0.5, (before, after)


def test_learn_brings_the_videos_to_the_env_levels_and_says_so(tmp_path):
    rec, run = tmp_path / "rec", tmp_path / "run"
    record(rec, "vidimit/Catcher-v0", 2, 20, 200)
    r = cli("learn", rec, "--env", "vidimit/Catcher-v0", "--preset", "tiny", "--steps", 500, "--refine-steps", 0,
            "--out", run, "--rerun", "off", timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((run / "summary.json").read_text())
    off = level_offset([load_frames80(v) for v in list_videos([str(rec)])], env_frames80("vidimit/Catcher-v0"))
    assert s["video_level_offset"] == off and off >= 1
    lines = [ln for ln in r.stderr.splitlines() if "(their codec)" in ln]
    assert len(lines) == 1 and f"sees them {off:+d}" in lines[0], r.stderr[-2000:]
    assert load_policy(run / "policy.pt")[1]["level_offset"] == off
    r = cli("learn", rec, "--env", "vidimit/Catcher-v0", "--preset", "tiny", "--steps", 500, "--refine-steps", 0,
            "--out", tmp_path / "off", "--rerun", "off", "--set", "match_levels=False", timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads((tmp_path / "off" / "summary.json").read_text())["video_level_offset"] == 0
    assert "(their codec)" not in r.stderr


def test_the_policy_sees_env_frames_as_it_saw_the_videos():
    """at_env_levels moves the net's input mean: env frames `offset` levels brighter give the logits that the video
    frames gave before (exactly, where nothing clips)."""
    rng = np.random.default_rng(1)
    frames = [rng.integers(10, 240, (60, 80, 80)).astype(np.uint8)]
    actions = [rng.integers(0, 3, 59)]
    cfg = dataclasses.replace(PolicyConfig(), epochs=1, val_fraction=0.0, shift_px=0)
    pol = train_policy(frames, actions, None, 3, cfg, seed=0)
    stacks = stack_frames(frames[0])[:16]
    before = pol.logits(stacks)
    assert at_env_levels(pol, 5) is pol
    same = np.abs(pol.logits(shift_levels(stacks, 5)) - before).max()  # env frames, 5 levels brighter
    moved = np.abs(pol.logits(stacks) - before).max()  # the video frames now look 5 levels darker to it
    assert moved > 0 and same < moved / 100, (same, moved)


def test_a_run_made_before_the_level_match_resumes_without_it():
    d = config_to_dict(LearnConfig())
    assert config_from_dict(d).match_levels
    d.pop("match_levels")
    assert not config_from_dict(d).match_levels
