"""Detectors on short videos recorded with the project's own env (truth from info), a re-coloured textured variant,
a classic-FlapPyBird-style synthetic game (pygame-rotated sprite blitted by its corner), bad specs, and the CLI."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vidimit.detectors import detect_video, load_track, make_detector, save_track
from vidimit.detectors.template import TemplateDetector
from vidimit.errors import InputError
from vidimit.video import VideoWriter

ALT_THEME = dict(sky=(40, 40, 90), cloud=(90, 60, 120), city=(60, 90, 60), bush=(30, 80, 30), pipe=(180, 60, 60),
                 pipe_light=(220, 120, 120), pipe_dark=(100, 30, 30), bird_body=(80, 160, 250),
                 bird_belly=(190, 225, 255), bird_wing=(230, 240, 255), bird_beak=(250, 170, 30),
                 background_texture="noise", texture_strength=0.5)


def record(path: Path, seed: int, steps: int, theme=None):
    """An expert episode of Flapper to `path`; returns truth (pos [T+1, 2], angle [T+1], sprite [T+1])."""
    import vidimit.envs  # noqa: F401
    from vidimit.envs import make_env
    from vidimit.envs.experts import get_expert
    from vidimit.record import run_episode

    env = make_env("vidimit/Flapper-v0", theme=theme)
    with VideoWriter(path, 30, (288, 512)) as w:
        truth = run_episode(env, get_expert("vidimit/Flapper-v0", env), seed, steps, on_frame=w.write)
    env.close()
    pos = np.array([(i["bird_x"], i["bird_y"]) for i in truth.infos], np.float32)
    return pos, np.array([i["bird_angle_deg"] for i in truth.infos]), np.array([i["bird_frame"] for i in truth.infos])


def save_png(path: Path, rgba: np.ndarray) -> Path:
    import cv2

    cv2.imwrite(str(path), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    return path


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    from vidimit.envs.flapper import FlapperTheme, bird_sprites

    d = tmp_path_factory.mktemp("det")
    day = record(d / "day.mp4", seed=0, steps=240)
    theme = FlapperTheme(**ALT_THEME)
    alt = record(d / "alt.mp4", seed=1, steps=240, theme=theme)
    pngs = [save_png(d / f"bird{i}.png", s) for i, s in enumerate(bird_sprites(theme))]
    return {"dir": d, "day": day, "alt": alt, "pngs": pngs}


def accuracy(track, pos):
    err = np.linalg.norm(track.pos_px - pos, axis=1)
    f = track.found
    return f.mean(), np.mean(err[f] <= 2.0), np.median(err[f])


def test_flapper_detector_meets_the_bar(videos):
    pos, angle, sprite = videos["day"]
    tr = detect_video(videos["dir"] / "day.mp4", make_detector(None, "vidimit/Flapper-v0"), progress=False)
    assert len(tr) == len(pos)
    found, within2, median = accuracy(tr, pos)
    assert found >= 0.995 and within2 >= 0.995 and median <= 1.0
    f = tr.found
    assert np.median(np.abs(tr.angle_deg[f] - angle[f])) <= 1.0
    assert np.mean(tr.sprite[f] == sprite[f]) >= 0.95
    assert tr.pos_tl_px is not None and tr.detector == "flapper"
    from vidimit.phi import choose_anchor

    assert choose_anchor(tr) == "centre"  # our env draws the rotated bird centred on its physical position


def test_template_detector_on_recoloured_textured_variant(videos):
    pos, angle, _ = videos["alt"]
    det = make_detector("template:" + ",".join(str(p) for p in videos["pngs"]))
    tr = detect_video(videos["dir"] / "alt.mp4", det, progress=False)
    found, within2, median = accuracy(tr, pos)
    assert found >= 0.995 and within2 >= 0.995 and median <= 1.0
    assert np.median(np.abs(tr.angle_deg[tr.found] - angle[tr.found])) <= 1.0
    # the default-theme sprites are the wrong colours here: a folder spec with the right ones works, same answer
    tr2 = detect_video(videos["dir"] / "alt.mp4", make_detector(f"template:{videos['dir']}"), progress=False)
    np.testing.assert_allclose(tr2.pos_px, tr.pos_px, atol=1e-4)


def test_same_video_same_track(videos):
    det = make_detector("flapper")
    a = detect_video(videos["dir"] / "day.mp4", det, progress=False)
    b = detect_video(videos["dir"] / "day.mp4", make_detector("flapper"), progress=False)
    np.testing.assert_allclose(a.pos_px, b.pos_px, atol=1e-3)
    assert (a.found == b.found).all()


def classic_sprite(wing: int) -> np.ndarray:
    """A 34x24 (even-sized, as FlapPyBird's) bird of our own drawing, in other colours than Flapper's."""
    from classic_flappy import sprite

    return sprite(wing, outline=(30, 20, 20), body=(220, 60, 60), beak=(250, 200, 30), wing_colour=(250, 230, 230))


def test_template_classic_convention_rotation_and_scrolling_texture(tmp_path):
    """Rotation -90..+45 drawn by pygame.transform.rotate and blitted by the rotated surface's top-left corner over
    a scrolling textured background: the detector's corner anchor follows the blit position."""
    import pygame

    import vidimit  # noqa: F401

    sprites = [classic_sprite(w) for w in range(3)]
    rng = np.random.default_rng(0)
    tex = np.repeat(np.repeat(rng.integers(0, 255, (70, 20, 3), np.uint8), 8, 0), 8, 1)  # 560 x 160 texture
    T = 150
    angles = np.concatenate([np.linspace(45, -90, 75), np.linspace(-90, 45, 75)]).round()
    phys = np.stack([60 + 20 * np.sin(np.arange(T) / 15), 100 + 2.0 * np.arange(T)], 1).round()
    corner, wings = [], []
    with VideoWriter(tmp_path / "classic.mp4", 30, (160, 512)) as w:
        for t in range(T):
            bg = np.roll(tex, -3 * t, axis=0)[:512].copy()  # scrolls
            surf = pygame.image.frombuffer(bg.tobytes(), (160, 512), "RGB").copy()
            wing = (t // 3) % 3
            sp = sprites[wing]
            img = pygame.image.frombuffer(sp.tobytes(), (34, 24), "RGBA")
            rot = pygame.transform.rotate(img, float(angles[t]))
            surf.blit(rot, (int(phys[t, 0]), int(phys[t, 1])))
            corner.append(phys[t])
            wings.append(wing)
            w.write(np.frombuffer(pygame.image.tobytes(surf, "RGB"), np.uint8).reshape(512, 160, 3))
    tr = detect_video(tmp_path / "classic.mp4", TemplateDetector(sprites), progress=False)
    assert tr.found.mean() >= 0.98
    f = tr.found
    err_tl = np.linalg.norm(tr.pos_tl_px[f] - np.array(corner)[f], axis=1)
    assert np.median(err_tl) <= 1.0 and np.mean(err_tl <= 2) >= 0.97
    assert np.median(np.abs(tr.angle_deg[f] - angles[f])) <= 2.0
    assert np.mean(tr.sprite[f] == np.array(wings)[f]) >= 0.9


def test_bad_specs_and_template_files(tmp_path):
    with pytest.raises(InputError, match="bad detector spec 'blob'"):
        make_detector("blob")
    with pytest.raises(InputError, match="give the sprite image"):
        make_detector("template:")
    with pytest.raises(InputError, match=r"missing\.png: no such file"):
        make_detector(f"template:{tmp_path / 'missing.png'}")
    (tmp_path / "notes.png").write_text("not an image")
    with pytest.raises(InputError, match=r"notes\.png: not an image"):
        make_detector(f"template:{tmp_path / 'notes.png'}")
    blank = np.zeros((10, 10, 4), np.uint8)
    with pytest.raises(InputError, match="opaque"):
        make_detector(f"template:{save_png(tmp_path / 'blank.png', blank)}")
    with pytest.raises(InputError, match="unknown theme"):
        make_detector("flapper:sunset")
    with pytest.raises(InputError, match="auto: cannot make env"):  # no sprites declared: auto, which must play it
        make_detector(None, "NoSuchGame-v0")
    assert make_detector("flapper:night").name == "flapper:night"


def test_track_file_round_trip(tmp_path, videos):
    tr = detect_video(videos["dir"] / "day.mp4", make_detector("flapper"), progress=False)
    save_track(tmp_path / "t.npz", tr, fps=30.0)
    back = load_track(tmp_path / "t.npz")
    np.testing.assert_array_equal(back.pos_px, tr.pos_px)
    np.testing.assert_array_equal(back.found, tr.found)
    np.testing.assert_array_equal(back.pos_tl_px, tr.pos_tl_px)
    assert back.detector == "flapper" and back.source == tr.source
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(InputError, match="not a readable"):
        load_track(tmp_path / "bad.npz")


# --- the CLI ------------------------------------------------------------------------------------------------
def vidimit(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "vidimit.cli", "detect", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=120)


def test_cli_one_video_with_preview(tmp_path, videos):
    r = vidimit(videos["dir"] / "day.mp4", "--out", tmp_path / "t.npz", "--preview", tmp_path / "p.mp4")
    assert r.returncode == 0, r.stderr
    assert "100.0%" in r.stdout and "fps" in r.stdout
    z = np.load(tmp_path / "t.npz")
    T = len(videos["day"][0])
    assert z["pos_px"].shape == (T, 2) and z["pos_px"].dtype == np.float32 and z["found"].dtype == bool
    assert {"angle_deg", "sprite", "score", "pos_tl_px", "fps"} <= set(z.files)
    from vidimit.video import open_video

    assert sum(1 for _ in open_video(tmp_path / "p.mp4")) == T


def test_cli_folder_gives_one_track_per_video(tmp_path, videos):
    d = tmp_path / "in"
    d.mkdir()
    for name in ("a.mp4", "b.mp4"):
        (d / name).write_bytes((videos["dir"] / "day.mp4").read_bytes())
    r = vidimit(d, "--out", tmp_path / "tracks")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "tracks").iterdir()) == ["a.npz", "b.npz"]
    assert "all" in r.stdout


def test_cli_bad_inputs_one_line_exit_2_nothing_written(tmp_path, videos):
    good = videos["dir"] / "day.mp4"
    (tmp_path / "text.mp4").write_text("nope " * 50)
    (tmp_path / "empty.mp4").write_bytes(b"")
    small = tmp_path / "sizes"
    small.mkdir()
    (small / "a.mp4").write_bytes(good.read_bytes())
    with VideoWriter(small / "b.mp4", 30, (64, 48)) as w:
        w.write(np.zeros((48, 64, 3), np.uint8))
    from vidimit.video import open_video

    with VideoWriter(tmp_path / "v.avi", 30, (288, 512)) as w:  # 60 frames of the bird, MJPG
        for f in open_video(good).read_all(60):
            w.write(f)
    data = (tmp_path / "v.avi").read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: len(data) // 2])
    blank = tmp_path / "blank"  # a video without the bird: the detector finds nothing
    blank.mkdir()
    with VideoWriter(blank / "sky.mp4", 30, (288, 512)) as w:
        for _ in range(20):
            w.write(np.full((512, 288, 3), (78, 192, 202), np.uint8))
    cases = {
        "missing": ([tmp_path / "missing.mp4"], "no such file"),
        "not a video": ([tmp_path / "text.mp4"], "not a video"),
        "empty": ([tmp_path / "empty.mp4"], "empty file"),
        "truncated": ([tmp_path / "cut.avi"], "truncated video"),
        "sizes": ([small], "differs from"),
        "bad spec": ([good, "--detector", "nonsense"], "bad detector spec"),
        "missing template": ([good, "--detector", f"template:{tmp_path / 'nope.png'}"], "no such file"),
        "non-image template": ([good, "--detector", f"template:{tmp_path / 'text.mp4'}"], "not an image"),
        "finds nothing": ([blank / "sky.mp4"], "found the agent in none"),
    }
    for name, (args, msg) in cases.items():
        out = tmp_path / f"out_{name.replace(' ', '_')}"
        r = vidimit(*args, "--out", out / "t.npz" if len(args) == 1 and Path(args[0]).is_file() else out,
                    "--preview", tmp_path / f"prev_{name.replace(' ', '_')}.mp4")
        assert r.returncode == 2, (name, r.stdout, r.stderr)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and msg in lines[0], (name, r.stderr)
        assert not out.exists(), name
        assert not (tmp_path / f"prev_{name.replace(' ', '_')}.mp4").exists(), name
    # the truncated one is accepted when asked, with the frames that decode
    r = vidimit(tmp_path / "cut.avi", "--out", tmp_path / "partial.npz", "--allow-partial")
    assert r.returncode == 0, r.stderr
    z = np.load(tmp_path / "partial.npz")
    assert 0 < len(z["found"]) < 60 and z["found"].all() and bool(z["truncated"])


def test_classic_flappy_physics_picks_the_corner_anchor(tmp_path):
    """The classic FlapPyBird: gravity +1/step (max 10), a flap sets vy = -9 and the rotation to 45 (-3/step, drawn
    min(rot, 20)); the pygame-rotated sprite is blitted by its corner. The detector must recover that corner
    (pygame rendering is detected and reproduced) and phi must choose it as the anchor."""
    import pygame

    import vidimit  # noqa: F401
    from vidimit.phi import PhiConfig, choose_anchor, phi_from_track

    sprites = [classic_sprite(w) for w in range(3)]
    rng = np.random.default_rng(1)
    tex = np.repeat(np.repeat(rng.integers(0, 255, (70, 20, 3), np.uint8), 8, 0), 8, 1)
    y, vy, rot, rows = 200.0, -9.0, 45.0, []
    for t in range(200):
        rows.append((60, y, min(rot, 20.0), (t // 3) % 3))
        if y > 260 and vy > 0:
            vy, rot = -9.0, 45.0
        else:
            vy, rot = min(vy + 1, 10.0), max(rot - 3, -90.0)
        y += vy
    with VideoWriter(tmp_path / "classic.mp4", 30, (160, 512)) as w:
        for t, (x, yy, a, wing) in enumerate(rows):
            bg = np.roll(tex, -3 * t, axis=0)[:512].copy()
            surf = pygame.image.frombuffer(bg.tobytes(), (160, 512), "RGB").copy()
            img = pygame.image.frombuffer(sprites[wing].tobytes(), (34, 24), "RGBA")
            surf.blit(pygame.transform.rotate(img, a), (int(x), int(yy)))
            w.write(np.frombuffer(pygame.image.tobytes(surf, "RGB"), np.uint8).reshape(512, 160, 3))
    det = TemplateDetector(sprites)
    tr = detect_video(tmp_path / "classic.mp4", det, progress=False)
    assert det._render == "pygame"
    corner = np.array([(r[0], r[1]) for r in rows], np.float32)
    f = tr.found
    assert f.mean() >= 0.99
    err = np.linalg.norm(tr.pos_tl_px[f] - corner[f], axis=1)
    assert np.median(err) <= 0.3 and np.mean(err <= 1) >= 0.99
    assert choose_anchor(tr) == "topleft"
    # and with that anchor the vertical acceleration between flaps is exactly gravity or 0
    acc = np.diff(phi_from_track(tr, PhiConfig(anchor="topleft")).values[1:, 3])
    assert np.mean(np.abs(acc[np.abs(acc) < 3] - np.round(acc[np.abs(acc) < 3])) < 0.3) >= 0.97


def test_compiled_kernel_equals_the_numpy_fallback(videos):
    """The fast path's compiled loop (numba) and its numpy/OpenCV fallback compute the same table and choice."""
    from vidimit.detectors import _kernels
    from vidimit.video import open_video

    frame = open_video(videos["dir"] / "day.mp4").read_all(1)[0]
    det = make_detector("flapper")
    det.detect(frame)
    rows, vals, stds, meta, lo, hi = det._fast_batch(det._ai, det._all_sprites)
    px, py = det._last
    E, rw = det._fast_e, det._fast_rw
    x0, y0 = round(px) - E, round(py) - E
    ref = _kernels.sparse_ssd_numpy(frame, x0, y0, rw, rows, vals, det._fast_grid)
    want = _kernels._select_body(ref, stds, rows.shape[1], 5, lo, hi)
    got = _kernels.fast_eval(frame, x0, y0, rw, rows, vals, det._fast_grid, stds, 5, lo, hi)
    assert got[:2] == want[:2] and got[6] == want[6]
    np.testing.assert_allclose(np.array(got[2:6], float), np.array(want[2:6], float), rtol=0.02, atol=0.02)
    assert want[2] < 0.12 and meta[want[0]][0] == det._sprite  # and it is the right answer


def test_next_video_starts_at_the_last_start_pose_without_a_whole_frame_search(videos, tmp_path):
    """After reset the first frame is tried (strictly) where the last video's agent started; a video whose agent
    starts elsewhere still falls back to the whole-frame search and is found."""
    import vidimit.envs  # noqa: F401
    from vidimit.envs import make_env
    from vidimit.video import open_video

    det = make_detector("flapper")
    detect_video(videos["dir"] / "day.mp4", det, progress=False)
    searches = []
    orig = det._coarse_search
    det._coarse_search = lambda *a, **k: (searches.append(a[1]), orig(*a, **k))[1]
    first = next(iter(open_video(videos["dir"] / "day.mp4")))
    det.reset()
    d = det.detect(first)
    assert d.found and abs(d.y - videos["day"][0][0, 1]) <= 1.0
    assert searches == []  # found at the remembered start pose
    env = make_env("vidimit/Flapper-v0")
    _, info = env.reset(seed=0, options={"bird_y": 120.0, "bird_vy": 0.0})
    frame = env.render()
    env.close()
    det.reset()
    d = det.detect(frame)
    assert d.found and abs(d.x - info["bird_x"]) <= 1.0 and abs(d.y - info["bird_y"]) <= 1.0
    assert searches == [None]  # elsewhere: one whole-frame search


def test_cli_resize_finds_the_bird_in_a_video_of_another_resolution(tmp_path, videos):
    """A 3/4-size copy of the video: `--resize env` (or 288x512) rescales each frame to the env's size before
    detection, so the bird is found and located in the env's pixels; a bad spec is one line, exit 2."""
    import cv2

    from vidimit.video import open_video

    pos = videos["day"][0]
    small = tmp_path / "small.mp4"
    with VideoWriter(small, 30, (216, 384)) as w:
        for f in open_video(videos["dir"] / "day.mp4"):
            w.write(cv2.resize(f, (216, 384), interpolation=cv2.INTER_AREA))
    for spec in ("env", "288x512"):
        r = vidimit(small, "--resize", spec, "--out", tmp_path / f"{spec}.npz", "--quiet")
        assert r.returncode == 0, r.stderr
        z = np.load(tmp_path / f"{spec}.npz")
        err = np.linalg.norm(z["pos_px"] - pos, axis=1)
        assert z["found"].mean() >= 0.99 and np.mean(err[z["found"]] <= 2.0) >= 0.95, np.nanmedian(err)
        assert int(z["width"]) == 288 and int(z["height"]) == 512
    r = vidimit(small, "--resize", "big", "--out", tmp_path / "bad.npz")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "WxH" in r.stderr
    assert not (tmp_path / "bad.npz").exists()


# --- scenery that looks like the agent; tracks that cannot be the agent ---------------------------------------
def paste(frame: np.ndarray, rgba: np.ndarray, x: int, y: int) -> None:
    """Alpha-blend a sprite into a frame at top-left (x, y), in place."""
    h, w = rgba.shape[:2]
    a = rgba[..., 3:4].astype(np.float32) / 255
    roi = frame[y:y + h, x:x + w].astype(np.float32)
    frame[y:y + h, x:x + w] = (roi * (1 - a) + rgba[..., :3] * a + 0.5).astype(np.uint8)


def episode_frames(game: str, seed: int, steps: int):
    """(frames, truth positions [T, 2], the sprites a user would give) of an expert episode of `game`: Flapper (truth:
    the bird's centre) or the classic-Flappy test env (truth: the rotated sprite's top-left corner, as it blits)."""
    import vidimit.envs  # noqa: F401
    from vidimit.envs import make_env
    from vidimit.record import run_episode

    if game == "flapper":
        from vidimit.envs.experts import get_expert
        from vidimit.envs.flapper import bird_sprites

        env = make_env("vidimit/Flapper-v0")
        expert, sprites, key = get_expert("vidimit/Flapper-v0", env), bird_sprites(), ("bird_x", "bird_y")
    else:
        import classic_flappy

        env = classic_flappy.ClassicFlappyEnv()
        expert, sprites, key = env.expert(), [classic_flappy.sprite(w) for w in range(3)], None
    frames: list[np.ndarray] = []
    truth = run_episode(env, expert, seed, steps, on_frame=lambda f: frames.append(f.copy()))
    env.close()
    pos = [(i[key[0]], i[key[1]]) if key else i["pos_px"] for i in truth.infos]
    return frames, np.array(pos, np.float32), sprites


@pytest.mark.parametrize("game", ["flapper", "classic"])
def test_a_static_look_alike_of_the_sprite_never_wins(tmp_path, game):
    """The sprite itself, upright, drawn at a fixed place into every frame of a real episode (cut so that it starts
    with the agent turned, where the upright copy matches better than the agent). Before the motion prior the
    detector locked onto the copy for the whole video (0% within 2 px on both games). Now: the video, and the same
    frames fed one by one as the explorer does (no look ahead), follow the agent; a second pass (reset) too."""
    frames, pos, sprites = episode_frames(game, seed=0, steps=300)
    frames, pos = frames[5:], pos[5:]
    H, W = frames[0].shape[:2]
    x, y = (180, 300) if game == "flapper" else (182, 110)  # in the sky, right of the agent
    for f in frames:
        paste(f, sprites[0], x, y)
    with VideoWriter(tmp_path / "v.mp4", 30, (W, H)) as w:
        for f in frames:
            w.write(f)
    det = TemplateDetector(sprites)

    def within2(track_pos):
        return np.linalg.norm(track_pos - pos, axis=1) <= 2.0

    for _ in range(2):  # the second video starts with the model of the first (what it remembers is verified)
        tr = detect_video(tmp_path / "v.mp4", det, progress=False)
        assert within2(tr.pos_px if game == "flapper" else tr.pos_tl_px).mean() >= 0.99
    from vidimit.video import open_video

    decoded = list(open_video(tmp_path / "v.mp4"))
    for episode in range(2):  # frame by frame, as in the env: the copy may win until the model knows it is static
        det = TemplateDetector(sprites) if episode == 0 else det
        det.reset()
        got = []
        for f in decoded:
            d = det.detect(f)
            got.append((d.x, d.y) if game == "flapper" else (d.x_tl, d.y_tl))
        ok = within2(np.array(got, np.float32))
        assert ok[64:].all() and (episode == 0 or ok.all()), np.flatnonzero(~ok)  # 48 frames make a window


def test_tracks_that_never_move_or_jump_get_one_warning_line(tmp_path):
    """On both games: a video of one frozen frame (the agent never moves) and two episodes joined into one video (the
    agent jumps from where one ended to where the next starts). `vidimit detect` writes the tracks and says so in
    one line each, naming the video; an ordinary episode gets no warning."""
    runs = {}
    for game in ("flapper", "classic"):
        a, pa, sprites = episode_frames(game, seed=0, steps=120)
        b, pb, _ = episode_frames(game, seed=3, steps=200)
        k = int(np.argmax(np.linalg.norm(pb[:-60] - pa[59], axis=1)))  # where b's agent is farthest from a's
        assert np.linalg.norm(pb[k] - pa[59]) > 60
        d = tmp_path / game
        d.mkdir()
        H, W = a[0].shape[:2]
        for name, frames in (("frozen", [a[10]] * 60), ("joined", a[:60] + b[k:k + 60]), ("normal", a)):
            with VideoWriter(d / f"{name}.mp4", 30, (W, H)) as w:
                for f in frames:
                    w.write(f)
        pngs = [str(save_png(d / f"s{i}.png", s)) for i, s in enumerate(sprites)]
        r = vidimit(d, "--detector", "template:" + ",".join(pngs), "--out", tmp_path / f"{game}_tracks", "--quiet")
        assert r.returncode == 0, r.stderr
        runs[game] = [ln for ln in r.stderr.splitlines() if ln.strip()]
    for game, lines in runs.items():
        assert len(lines) == 2, (game, lines)
        frozen = [ln for ln in lines if "frozen.mp4" in ln]
        joined = [ln for ln in lines if "joined.mp4" in ln]
        assert len(frozen) == 1 and "never moves" in frozen[0] and "--preview" in frozen[0], lines
        # at the join (frame 60), or where a detector that lost the agent there finds it again, a frame or two on
        assert len(joined) == 1 and "jumps" in joined[0] and re.search(r"at frame 6[012]\b", joined[0]), lines


def test_learn_with_a_detector_that_finds_nothing_is_one_error_line(tmp_path):
    """`vidimit learn` on a video without the agent: one line naming the video and what to do, exit 2, no run."""
    d = tmp_path / "blank"
    d.mkdir()
    with VideoWriter(d / "sky.mp4", 30, (288, 512)) as w:
        for _ in range(20):
            w.write(np.full((512, 288, 3), (78, 192, 202), np.uint8))
    r = subprocess.run([sys.executable, "-m", "vidimit.cli", "learn", str(d), "--out", str(tmp_path / "run"),
                        "--preset", "tiny", "--rerun", "off", "--quiet"], capture_output=True, text=True, timeout=300)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "sky.mp4" in lines[0] and "0.0%" in lines[0] and "--detector" in lines[0] and lines[0].count("sky.mp4") == 1
    assert not (tmp_path / "run").exists()


def test_sprite_with_a_transparent_margin_is_found_where_it_touches_the_frame_edge(tmp_path):
    """Flapper's bird given as PNGs with a 12-px transparent margin, in an episode that flaps it against the ceiling:
    the margin reaches past the frame's top there, and the bird is still found within 2 px in every frame (before,
    placements had to fit inside the frame: found within 2 px in 49% of these frames). Catcher's walls:
    tests/test_shape.py."""
    import vidimit.envs  # noqa: F401
    from vidimit.envs import make_env
    from vidimit.envs.flapper import bird_sprites

    env = make_env("vidimit/Flapper-v0")
    obs, info = env.reset(seed=0)
    frames, pos = [obs], [(info["bird_x"], info["bird_y"])]
    for t in range(60):
        obs, _, _, _, info = env.step(int(t % 3 == 0))
        frames.append(obs)
        pos.append((info["bird_x"], info["bird_y"]))
    env.close()
    pos = np.array(pos, np.float32)
    assert (pos[:, 1] == 12).sum() >= 10  # the bird's top row is row 0 there
    with VideoWriter(tmp_path / "ceiling.mp4", 30, (288, 512)) as w:
        for f in frames:
            w.write(f)
    pngs = [save_png(tmp_path / f"b{i}.png", np.pad(s, ((12, 12), (12, 12), (0, 0)))) for i, s in
            enumerate(bird_sprites())]
    tr = detect_video(tmp_path / "ceiling.mp4", make_detector("template:" + ",".join(map(str, pngs))), progress=False)
    err = np.linalg.norm(tr.pos_px - pos, axis=1)
    assert tr.found.all() and (err <= 2).all(), (np.flatnonzero(~(err <= 2)), err.max())
