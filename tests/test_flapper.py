"""The Flapper env: gymnasium's checker, determinism, the classic physics, rendering and themes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import vidimit.envs
from vidimit.envs import FLAPPER_ID, make_env
from vidimit.envs import flapper as F  # noqa: N812
from vidimit.errors import InputError

FAR = [(2000, 150)]  # a pipe far off screen: the bird flies free


def make(**kw) -> gym.Env:
    return gym.make(FLAPPER_ID, render_mode="rgb_array", **kw)


def start(env: gym.Env, **options):
    return env.reset(seed=0, options=options)


def test_check_env():
    env = make()
    check_env(env.unwrapped, skip_render_check=False)
    assert env.spec.max_episode_steps == 1000
    assert env.unwrapped.metadata["render_fps"] == 30


def test_registration_forms_and_make_env_errors():
    assert gym.make("vidimit.envs:vidimit/Flapper-v0").spec.id == FLAPPER_ID
    assert make_env("flapper").spec.id == FLAPPER_ID
    with pytest.raises(InputError, match="unknown env"):
        make_env("vidimit/NoSuchEnv-v0")
    with pytest.raises(InputError, match="no module named 'no_such_module_xyz'"):
        make_env("no_such_module_xyz:Thing-v0")
    assert vidimit.envs.resolve_env_id("flapper") == FLAPPER_ID


def _rollout(env: gym.Env, seed: int, n: int) -> tuple[list[np.ndarray], list[dict]]:
    rng = np.random.default_rng(123)  # a fixed, action-only random sequence
    obs, info = env.reset(seed=seed)
    frames, infos = [obs], [info]
    for _ in range(n):
        obs, _, term, trunc, info = env.step(int(rng.random() < 0.08))
        frames.append(obs)
        infos.append(info)
        if term or trunc:
            break
    return frames, infos


def _same(a: tuple, b: tuple) -> None:
    fa, ia = a
    fb, ib = b
    assert len(fa) == len(fb)
    for x, y in zip(fa, fb, strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(ia, ib, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


def test_same_seed_same_frames_and_truth():
    _same(_rollout(make(), 7, 150), _rollout(make(), 7, 150))
    fa, _ = _rollout(make(), 7, 5)
    fb, _ = _rollout(make(), 8, 5)
    assert not np.array_equal(fa[0], fb[0])  # different seeds, different pipes/start


def test_reset_seed_resets_render_state_too():
    env = make()
    _rollout(env, 3, 77)  # leaves wing phase, ground scroll, pipes, rotation mid-way
    env.step(1)
    _same(_rollout(env, 11, 120), _rollout(make(), 11, 120))


def test_observation_is_render_and_info_keys():
    env = make()
    obs, info = env.reset(seed=0)
    assert obs.shape == (512, 288, 3) and obs.dtype == np.uint8
    np.testing.assert_array_equal(env.render(), obs)
    obs, *_, info = env.step(0)
    np.testing.assert_array_equal(env.render(), obs)
    for k in ("bird_x", "bird_y", "bird_vy", "bird_angle_deg", "bird_frame", "pipes", "score"):
        assert k in info
    assert info["pipes"].dtype == np.float32 and info["pipes"].shape[1] == 3
    assert info["bird_x"] == 74.0
    np.testing.assert_array_equal(info["pipes"][:, 2] - info["pipes"][:, 1], 100)


def test_start_state_is_the_classic():
    env = make()
    for seed in range(20):
        _, info = env.reset(seed=seed)
        assert 255 - 8 <= info["bird_y"] <= 255 + 8
        assert info["bird_vy"] == -9 and info["bird_rot_deg"] == 45
        np.testing.assert_array_equal(info["pipes"][:, 0], [488, 632])
        assert np.all((info["pipes"][:, 1] >= 80) & (info["pipes"][:, 1] <= 221))


def test_flap_sets_minus_9_without_gravity():
    env = make()
    start(env, bird_y=200, bird_vy=4, pipes=FAR)
    _, r, term, _, info = env.step(1)
    assert info["bird_vy"] == -9 and info["bird_y"] == 191
    assert info["bird_rot_deg"] == 45 and info["bird_angle_deg"] == 20
    assert r == pytest.approx(0.1) and not term


def test_gravity_and_terminal_speed():
    env = make()
    start(env, bird_y=100, bird_vy=0, pipes=FAR)
    ys, vys = [100.0], []
    for _ in range(14):
        _, _, term, _, info = env.step(0)
        assert not term
        ys.append(info["bird_y"])
        vys.append(info["bird_vy"])
    assert vys == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 10, 10, 10, 10]
    np.testing.assert_array_equal(np.diff(ys), vys)  # the new speed moves the bird in the same step


def test_rotation_follows_the_classic():
    env = make()
    start(env, bird_y=150, bird_vy=-9, pipes=FAR)
    rots = [env.step(0)[4]["bird_rot_deg"] for _ in range(10)]
    assert rots == [42, 39, 36, 33, 30, 27, 24, 21, 18, 15]
    _, _, _, _, info = env.step(0)
    assert info["bird_angle_deg"] == 12
    env.reset(seed=0, options={"bird_y": 60, "bird_vy": -9, "pipes": FAR})
    for _ in range(60):  # free fall from near the top: rotation bottoms out at -90 before the ground
        info = env.step(0)[4]
    assert info["bird_rot_deg"] == -90 and info["bird_angle_deg"] == -90


def test_wing_cycle_every_3_steps():
    env = make()
    start(env, bird_y=150, pipes=FAR)
    seq = [env.step(i % 9 == 0)[4]["bird_frame"] for i in range(13)]  # flap now and then to stay up
    assert seq == [0, 0, 1, 1, 1, 2, 2, 2, 1, 1, 1, 0, 0]


def test_top_clamp():
    env = make()
    start(env, bird_y=20, bird_vy=-9, pipes=FAR)
    frame, _, term, _, info = env.step(1)  # would put the sprite's top row at 8 - 9 < 0
    assert info["bird_y"] == 12 and info["bird_vy"] == 0 and not term
    frame, _, _, _, info = env.step(1)  # flapping at the ceiling keeps it there
    assert info["bird_y"] == 12 and info["bird_vy"] == 0
    _, _, _, _, info = env.step(0)
    assert info["bird_vy"] == 1 and info["bird_y"] == 13
    assert frame.shape == (512, 288, 3)


def test_pipe_scoring_when_centres_cross():
    env = make()
    # pipe centre x + 25.5: at x=52 it is right of the bird centre (74); one step later (x=48) it has crossed
    start(env, bird_y=200, bird_vy=-3, pipes=[(52, 150)])
    _, r, term, _, info = env.step(0)
    assert not term and info["score"] == 1 and r == pytest.approx(1.1)
    _, r, _, _, info = env.step(0)
    assert info["score"] == 1 and r == pytest.approx(0.1)


def test_crash_on_pipe_and_on_ground():
    env = make()
    start(env, bird_y=200, bird_vy=-1, pipes=[(96, 20)])  # gap 20..120: the lower pipe covers the bird's rows
    _, r, term, _, _ = env.step(0)
    assert not term  # pipe at x=92: just right of the bird's last column (91)
    _, r, term, _, _ = env.step(0)
    assert term and r == 0.0  # x=88: touches the beak
    start(env, bird_y=200, bird_vy=0, pipes=[(94, 150)])  # the same pipe with the bird in its gap: no crash
    for _ in range(5):
        assert not env.step(0)[2]
    start(env, bird_y=370, bird_vy=9, pipes=FAR)
    _, r, term, _, info = env.step(0)
    assert not term and info["bird_y"] == 380  # bottom row 392
    _, r, term, _, info = env.step(0)
    assert term and r == 0.0 and info["bird_y"] == 390  # rows 378..402: the classic test top + h >= 403
    assert env.step(1)[2]  # stepping past the end stays terminated


def test_pipes_spawn_and_leave_like_the_classic():
    env = make()
    start(env, bird_y=200, pipes=[(8, 150), (152, 160)])
    info = env.step(0)[4]  # first pipe now at x=4 (in 1..4): a new pipe appears at 298
    np.testing.assert_array_equal(info["pipes"][:, 0], [4, 148, 298])
    assert 80 <= info["pipes"][2, 1] <= 221
    start(env, bird_y=200, bird_vy=-9, pipes=[(-49, 150), (95, 160)])
    info = env.step(1)[4]  # x=-53 < -52: gone
    np.testing.assert_array_equal(info["pipes"][:, 0], [91])


def _bird_bbox(env: gym.Env, frame: np.ndarray) -> tuple[float, float, int, int]:
    """Centre and size of the pixels that differ from the same scene without the bird."""
    rows, cols = np.nonzero(np.any(frame != env.unwrapped._compose_scene(), axis=-1))
    return (cols.min() + cols.max()) / 2, (rows.min() + rows.max()) / 2, np.ptp(cols) + 1, np.ptp(rows) + 1


def test_rotated_sprite_is_drawn_centred_on_the_bird_centre():
    env = make()
    start(env, bird_y=120, bird_vy=-9, pipes=FAR)
    for _ in range(15):  # rotation 45 - 15*3 = 0: drawn unrotated
        frame, _, _, _, info = env.step(0)
    assert info["bird_angle_deg"] == 0
    alpha = F.bird_sprites()[info["bird_frame"]][..., 3] > 0
    rows, cols = np.nonzero(alpha)
    # sprite offsets from its centre pixel (17, 12) of the content's extreme rows/columns
    dx0, dx1, dy0, dy1 = cols.min() - 17, cols.max() - 17, rows.min() - 12, rows.max() - 12
    cx, cy, w, h = _bird_bbox(env, frame)
    assert (cx, cy) == (info["bird_x"] + (dx0 + dx1) / 2, info["bird_y"] + (dy0 + dy1) / 2)
    assert (w, h) == (dx1 - dx0 + 1, dy1 - dy0 + 1)
    for _ in range(30):  # nose down at -90 (a quarter turn clockwise): (dx, dy) -> (-dy, dx) about the centre
        frame, _, _, _, info = env.step(0)
    assert info["bird_angle_deg"] == -90
    alpha = F.bird_sprites()[info["bird_frame"]][..., 3] > 0
    rows, cols = np.nonzero(alpha)
    dx0, dx1, dy0, dy1 = cols.min() - 17, cols.max() - 17, rows.min() - 12, rows.max() - 12
    cx, cy, w, h = _bird_bbox(env, frame)
    assert abs(cx - (info["bird_x"] - (dy0 + dy1) / 2)) <= 1
    assert abs(cy - (info["bird_y"] + (dx0 + dx1) / 2)) <= 1
    assert abs(w - (dy1 - dy0 + 1)) <= 2 and abs(h - (dx1 - dx0 + 1)) <= 2


def test_ground_scrolls_4px_per_step_with_period_48():
    env = make()
    f0, _ = start(env, bird_y=150, pipes=FAR)
    frames = [f0] + [env.step(i % 9 == 0)[0] for i in range(12)]
    g = [f[F.BASE_Y + 5:F.BASE_Y + 40] for f in frames]
    np.testing.assert_array_equal(g[1][:, :-4], g[0][:, 4:])  # moved 4 px left
    np.testing.assert_array_equal(g[12], g[0])  # 12 steps x 4 px = one 48 px period


def test_themes_and_sprites():
    sprites = F.bird_sprites()
    assert len(sprites) == 3
    for s in sprites:
        assert s.shape == (25, 35, 4) and s.dtype == np.uint8
        assert set(np.unique(s[..., 3])) <= {0, 255}
    assert not np.array_equal(sprites[0], sprites[2])  # the wing moves
    red = F.FlapperTheme(bird_body=(200, 0, 0))
    assert not np.array_equal(F.bird_sprites(red)[0], sprites[0])
    np.testing.assert_array_equal(F.bird_sprites(red.to_dict())[0], F.bird_sprites(red)[0])  # JSON-style dict
    default = make().reset(seed=0)[0]
    night = make(theme="night").reset(seed=0)[0]
    noisy = make(theme=F.FlapperTheme(background_texture="noise")).reset(seed=0)[0]
    assert not np.array_equal(default, night) and not np.array_equal(default, noisy)
    np.testing.assert_array_equal(default[F.BASE_Y:], noisy[F.BASE_Y:])  # texture only behind the scene
    with pytest.raises(ValueError):
        F.FlapperTheme(sky=(300, 0, 0))
    with pytest.raises(ValueError):
        F.FlapperTheme(background_texture="no-such-texture")
    with pytest.raises(ValueError):
        F.resolve_theme("no-such-preset")


def test_human_mode_runs_headless():
    env = make_env(FLAPPER_ID, render_mode="human")
    env.reset(seed=0)
    env.step(1)
    env.close()


def test_default_pipes_and_bird_stand_out_from_the_sky_in_grayscale():
    """The policy sees grey 80x80 frames: the classic's green pipe is nearly the sky's grey; ours must not be."""
    import cv2

    env = make()
    frame, info = start(env, bird_y=250, pipes=[(150, 120)])
    gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(int)
    sky = gray[60, 250]
    assert abs(gray[60, 150 + 20] - sky) >= 30  # upper pipe body
    assert abs(gray[300, 150 + 20] - sky) >= 30  # lower pipe body
    assert abs(gray[int(info["bird_y"]), int(info["bird_x"]) - 3] - sky) >= 25  # bird body
