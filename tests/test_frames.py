"""The one preprocessing: a video frame and the env frame it was recorded from give (nearly) the same policy input."""

import numpy as np
import pytest

from vidimit.frames import FRAME_SIZE, STACK, FrameStacker, preprocess, stack_frames
from vidimit.video import VideoWriter, open_video


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    """60 steps of the Flapper expert: the env's own frames and the same frames through an mp4."""
    import vidimit.envs  # noqa: F401  (registers the env)
    from vidimit.envs import make_env
    from vidimit.envs.experts import get_expert
    from vidimit.record import run_episode

    env = make_env("vidimit/Flapper-v0")
    expert = get_expert("vidimit/Flapper-v0", env)
    frames = []
    path = tmp_path_factory.mktemp("frames") / "ep.mp4"
    with VideoWriter(path, 30, (288, 512)) as w:
        def keep(f):
            frames.append(f.copy())
            w.write(f)

        run_episode(env, expert, seed=3, max_steps=60, on_frame=keep)
    env.close()
    return np.stack(frames), open_video(path).read_all()


def test_video_frame_and_env_frame_give_the_same_policy_input(episode):
    env_frames, video_frames = episode
    assert len(env_frames) == len(video_frames) == 61
    env80 = np.stack([preprocess(f) for f in env_frames]).astype(int)
    vid80 = np.stack([preprocess(f) for f in video_frames]).astype(int)
    assert env80.shape == (61, FRAME_SIZE, FRAME_SIZE)
    signed = env80 - vid80
    diff = np.abs(signed)
    # mp4v moves raw pixels by a few grey levels, part of it a uniform ~2-level shift from its colour conversion;
    # the 80x80 area average damps the rest to well under one level
    raw = np.abs(env_frames.astype(int) - video_frames.astype(int)).mean()
    assert diff.mean() < 2.5 and diff.mean() < raw
    assert np.abs(signed - signed.mean()).mean() < 1.0
    assert np.percentile(diff, 99) <= 6
    # and the test can tell frames apart: the next env frame is much further away than the codec's error
    bias = signed.mean()
    shifted = np.abs(env80[1:] - vid80[:-1] - bias).mean()
    assert shifted > 2 * np.abs(signed - bias).mean()


def test_stacks_match_between_offline_and_online(episode):
    env_frames, video_frames = episode
    offline = stack_frames(np.stack([preprocess(f) for f in video_frames]))
    st = FrameStacker()
    online = [st.reset(env_frames[0])] + [st.push(f) for f in env_frames[1:]]
    online = np.stack(online)
    assert offline.shape == online.shape == (61, STACK, FRAME_SIZE, FRAME_SIZE)
    assert np.abs(offline.astype(int) - online.astype(int)).mean() < 2.5
    # the first stack repeats the first frame in both worlds
    assert (offline[0] == offline[0, -1]).all() and (online[0] == online[0, -1]).all()


@pytest.mark.parametrize("game, min_fraction", [("catcher", 0.3), ("flapper", 0.15)])
def test_a_2x4_object_survives_preprocessing(game, min_fraction):
    """Issue 11, item 6: at the worst of every resize phase, a 2x4-px object still changes the 80x80 input by a
    good share of its contrast (Catcher 160x210: 77 of 200 grey levels; Flapper 288x512: 14 of 68;
    bench/bench_small_objects.py), and never by less than an exact area resize shows it."""
    from _small_objects import small_object_visibility

    r = small_object_visibility(game)
    assert r["worst"] >= min_fraction * r["contrast"]
    assert r["worst"] >= r["area_worst"]
