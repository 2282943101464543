"""Flat sprites and colour blobs (detectors/shape.py) on real games: Catcher's 16x4 paddle in front of a floor band of
its own colour and touching both walls, Flapper with a one-colour bird, 1-px-stroke sprites over Flapper's and the
classic-Flappy env's frames, and `colour:` specs."""

import subprocess
import sys

import numpy as np
import pytest

from vidimit.detectors import detect_video, make_detector
from vidimit.detectors.shape import ColourDetector, ShapeDetector, is_flat
from vidimit.errors import InputError
from vidimit.video import VideoWriter

CATCHER = "vidimit/Catcher-v0"
MONO = (200, 30, 200)  # a colour nothing else in Flapper's scene has


def write(path, frames):
    H, W = frames[0].shape[:2]
    with VideoWriter(path, 30, (W, H)) as w:
        for f in frames:
            w.write(f)
    return path


def catcher_episode(seed: int, steps: int, actions=None):
    """(frames, truth paddle centres [T, 2]) of Catcher played by its expert, or by a fixed action list."""
    import vidimit.envs  # noqa: F401
    from vidimit.envs import make_env
    from vidimit.envs.experts import get_expert

    env = make_env(CATCHER)
    obs, info = env.reset(seed=seed)
    expert = get_expert(CATCHER, env)
    expert.reset()
    frames, pos = [obs.copy()], [info["pos_px"]]
    for t in range(steps):
        a = int(expert.act(obs, info)) if actions is None else int(actions[t])
        obs, _, term, trunc, info = env.step(a)
        frames.append(obs.copy())
        pos.append(info["pos_px"])
        if term or trunc:
            break
    env.close()
    return frames, np.array(pos, np.float32)


def within(track_pos, truth, px=2.0):
    return np.linalg.norm(track_pos - truth, axis=1) <= px


def test_catcher_paddle_is_found_in_front_of_its_colour_band_and_at_both_walls(tmp_path):
    """The env's own detector for Catcher's flat paddle is the shape detector; an expert episode and an episode that
    pushes the paddle into both walls are found within 2 px in every frame, with the env's sprite and with a PNG
    that has a transparent margin (which reaches past the frame where the paddle touches a wall)."""
    import cv2

    from vidimit.envs.catcher import paddle_sprite

    det = make_detector(None, CATCHER)
    assert isinstance(det, ShapeDetector) and det.name == "catcher"
    frames, pos = catcher_episode(seed=0, steps=400)
    tr = detect_video(write(tmp_path / "expert.mp4", frames), det, progress=False)
    assert tr.found.all() and within(tr.pos_px, pos).mean() >= 0.99, np.nanmedian(np.abs(tr.pos_px - pos))
    walls, wpos = catcher_episode(seed=1, steps=120, actions=[2] * 40 + [1] * 60 + [0] * 20)
    assert wpos[:, 0].min() == 7.5 and wpos[:, 0].max() == 151.5  # it did touch both walls
    margin = np.zeros((12, 24, 4), np.uint8)
    margin[4:8, 4:20] = paddle_sprite()
    cv2.imwrite(str(tmp_path / "paddle.png"), cv2.cvtColor(margin, cv2.COLOR_RGBA2BGRA))
    video = write(tmp_path / "walls.mp4", walls)
    for spec in (None, f"template:{tmp_path / 'paddle.png'}"):
        tr = detect_video(video, make_detector(spec, CATCHER), progress=False)
        assert tr.found.all() and within(tr.pos_px, wpos).all(), (spec, np.flatnonzero(~within(tr.pos_px, wpos)))


def test_colour_blob_with_the_motion_prior_on_two_games(tmp_path):
    """`colour:R,G,B` on Catcher (the paddle's colour fills the floor band too: the band is larger and static, the
    paddle moves) and on Flapper with a one-colour bird (it rotates; the blob's centroid stays on its centre)."""
    import vidimit.envs  # noqa: F401
    from vidimit.envs import make_env
    from vidimit.envs.catcher import PADDLE_COLOR
    from vidimit.envs.experts import get_expert
    from vidimit.envs.flapper import FlapperTheme
    from vidimit.record import run_episode

    frames, pos = catcher_episode(seed=2, steps=300)
    det = make_detector("colour:{},{},{}".format(*PADDLE_COLOR))
    assert isinstance(det, ColourDetector)
    tr = detect_video(write(tmp_path / "catcher.mp4", frames), det, progress=False)
    assert within(tr.pos_px, pos).mean() >= 0.99
    theme = FlapperTheme(bird_body=MONO, bird_belly=MONO, bird_wing=MONO, outline=MONO, bird_beak=MONO,
                         bird_eye=MONO, bird_pupil=MONO)
    env = make_env("vidimit/Flapper-v0", theme=theme)
    fl: list[np.ndarray] = []
    truth = run_episode(env, get_expert("vidimit/Flapper-v0", env), 0, 300, on_frame=lambda f: fl.append(f))
    env.close()
    fpos = np.array([(i["bird_x"], i["bird_y"]) for i in truth.infos], np.float32)
    tr = detect_video(write(tmp_path / "mono.mp4", fl), make_detector("colour:200,30,200,40"), progress=False)
    assert tr.found.all() and within(tr.pos_px, fpos).mean() >= 0.99
    assert tr.detector == "colour:200,30,200,40"


def outline_sprite(size: int = 15, stroke: int = 1) -> np.ndarray:
    """A one-colour hollow diamond drawn with a `stroke`-px line (a vector-style ship): RGBA [size, size, 4]."""
    import cv2

    m = np.zeros((size, size), np.uint8)
    c = size // 2
    pts = np.array([(c, 0), (size - 1, c), (c, size - 1), (0, c)], np.int32)
    cv2.polylines(m, [pts], True, 255, stroke)
    out = np.zeros((size, size, 4), np.uint8)
    out[..., :3] = MONO
    out[..., 3] = m
    return out


@pytest.mark.parametrize("game", ["flapper", "classic"])
def test_thin_stroke_sprite_and_its_static_copy(tmp_path, game):
    """A 1-px-stroke one-colour sprite drawn at the agent's true positions into a real episode of Flapper and of the
    classic-Flappy env (scrolling, textured backgrounds), with a second, static copy of it in the sky: the sprite is
    flat (the shape detector takes it), the copy never wins, the moving one is found within 2 px."""
    from test_detectors import episode_frames, paste

    sp = outline_sprite()
    assert is_flat(sp)
    frames, pos, _ = episode_frames(game, seed=1, steps=250)
    centre = pos if game == "flapper" else pos + np.array([17.0, 12.0])  # the classic's truth is its blit corner
    centre = centre + np.array([40.0, 0.0])  # beside the bird, not on it
    for f, (x, y) in zip(frames, centre, strict=True):
        paste(f, sp, round(x) - 7, round(y) - 7)
        paste(f, sp, 200 if game == "flapper" else 180, 60)
    video = write(tmp_path / "v.mp4", frames)
    png = tmp_path / "ship.png"
    import cv2

    cv2.imwrite(str(png), cv2.cvtColor(sp, cv2.COLOR_RGBA2BGRA))
    det = make_detector(f"template:{png}")
    assert isinstance(det, ShapeDetector)
    tr = detect_video(video, det, progress=False)
    truth = np.round(centre)
    assert tr.found.mean() >= 0.99 and within(tr.pos_px, truth).mean() >= 0.99


def test_bad_colour_specs_are_one_line_exit_2(tmp_path):
    for arg in ("", "1,2", "300,0,0", "a,b,c", "10,20,30,-1"):
        with pytest.raises(InputError, match="R,G,B"):
            make_detector(f"colour:{arg}")
    assert make_detector("color:1,2,3").name == "colour:1,2,3"  # both spellings, one name
    r = subprocess.run([sys.executable, "-m", "vidimit.cli", "detect", str(tmp_path / "none.mp4"), "--detector",
                        "colour:1,2", "--out", str(tmp_path / "t.npz")], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
