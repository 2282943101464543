"""phi on hand-built tracks: velocities, gaps and flags, the < 50% refusal, the anchor choice, online = offline."""

import numpy as np
import pytest

from vidimit.detectors.base import Detection, pygame_rotated_size
from vidimit.errors import InputError
from vidimit.phi import OnlinePhi, PhiConfig, choose_anchor, phi_from_track, resolve_phi_config, segments
from vidimit.types import Track


def make_track(pos, found=None, tl=None, angle=None):
    pos = np.asarray(pos, np.float32)
    T = len(pos)
    found = np.ones(T, bool) if found is None else np.asarray(found, bool)
    pos = pos.copy()
    pos[~found] = np.nan
    if tl is not None:
        tl = np.asarray(tl, np.float32).copy()
        tl[~found] = np.nan
    return Track(pos_px=pos, found=found, angle_deg=np.zeros(T, np.float32) if angle is None else angle,
                 sprite=np.zeros(T, np.int16), score=found.astype(np.float32), source="hand", pos_tl_px=tl)


def test_velocity_is_backward_difference_first_zero_and_flagged():
    pos = [[10, 100], [12, 103], [15, 107], [19, 112]]
    phi = phi_from_track(make_track(pos), PhiConfig(anchor="centre"))
    assert phi.names == ("x", "y", "vx", "vy")
    np.testing.assert_allclose(phi.values[:, :2], pos)
    np.testing.assert_allclose(phi.values[:, 2:], [[0, 0], [2, 3], [3, 4], [4, 5]])
    assert phi.filled.tolist() == [True, False, False, False]


def test_history_two_adds_previous_velocity():
    pos = [[0, 0], [1, 2], [3, 5], [6, 9]]
    phi = phi_from_track(make_track(pos), PhiConfig(anchor="centre", history=2))
    assert phi.names[-2:] == ("vx1", "vy1")
    np.testing.assert_allclose(phi.values[:, 4:], [[0, 0], [0, 0], [1, 2], [2, 3]])
    assert phi.filled.tolist() == [True, True, False, False]


def test_short_gap_interpolated_and_flagged():
    pos = np.stack([np.arange(10.0), 2 * np.arange(10.0)], 1)
    found = np.ones(10, bool)
    found[4:7] = False  # 3 frames, max_gap 4: interpolated
    phi = phi_from_track(make_track(pos, found), PhiConfig(anchor="centre", max_gap=4))
    np.testing.assert_allclose(phi.values[:, :2], pos, atol=1e-5)  # linear motion: exact
    np.testing.assert_allclose(phi.values[1:, 2:], [[1, 2]] * 9, atol=1e-5)
    # the gap and the frame after it (its velocity reaches into the gap), plus frame 0
    assert np.flatnonzero(phi.filled).tolist() == [0, 4, 5, 6, 7]


def test_long_gap_is_not_interpolated_but_flagged_and_splits_segments():
    pos = np.stack([np.arange(20.0), np.arange(20.0) ** 1.5], 1)
    found = np.ones(20, bool)
    found[5:12] = False  # 7 frames > max_gap 4
    tr = make_track(pos, found)
    phi = phi_from_track(tr, PhiConfig(anchor="centre", max_gap=4))
    assert phi.filled[5:13].all() and not phi.filled[1:5].any() and not phi.filled[13:].any()
    # held, not invented: every gap value equals a real neighbour's position, velocity 0
    for t in range(5, 12):
        assert tuple(phi.values[t, :2]) in {tuple(pos[4].astype(np.float32)), tuple(pos[12].astype(np.float32))}
    assert np.all(phi.values[5:13, 2:] == 0)
    assert segments(tr, PhiConfig(max_gap=4)) == [(0, 5), (12, 20)]
    assert np.isfinite(phi.values).all()


def test_leading_and_trailing_gaps_held():
    pos = np.stack([np.arange(10.0), np.zeros(10)], 1)
    found = np.ones(10, bool)
    found[:2] = False
    found[-1] = False
    phi = phi_from_track(make_track(pos, found), PhiConfig(anchor="centre"))
    assert phi.values[0, 0] == 2 and phi.values[-1, 0] == 8
    assert phi.filled[[0, 1, 2, 9]].all()


def test_found_below_half_names_the_fraction():
    found = np.zeros(10, bool)
    found[:4] = True
    with pytest.raises(InputError, match=r"40\.0% of 10 frames"):
        phi_from_track(make_track(np.zeros((10, 2)), found))
    found[4] = True  # exactly half is accepted
    phi_from_track(make_track(np.zeros((10, 2)), found))


# --- the anchor: two hand-built tracks of the classic Flappy physics, one per drawing convention -------------
def flappy_run(T=300, seed=0, w=34, h=24):
    """Classic FlapPyBird: vy += 1 (max 10) unless flapping (vy = -9); rotation 45 on a flap, -3/step to -90,
    drawn angle min(rot, 20). Returns physical y [T], drawn angle [T]."""
    rng = np.random.default_rng(seed)
    y, vy, rot = 250.0, -9.0, 45.0
    ys, angs = [], []
    for _ in range(T):
        ys.append(y)
        angs.append(min(rot, 20.0))
        flap = y > 260 + rng.integers(-20, 20) and vy > 0
        if flap:
            vy, rot = -9.0, 45.0
        else:
            vy = min(vy + 1, 10.0)
            rot = max(rot - 3, -90.0)
        y += vy
    return np.array(ys), np.array(angs, np.float32)


def corner_and_centre(phys_y, angles, convention, w=34, h=24, x=60.0):
    sizes = np.array([pygame_rotated_size(w, h, a) for a in angles], np.float32)
    half = (sizes - 1) / 2
    phys = np.stack([np.full(len(phys_y), x), phys_y], 1).astype(np.float32)
    if convention == "centre":  # our env: the rotated sprite is centred on the physical position
        return phys, phys - half
    return phys + half, phys  # classic: the rotated surface's top-left corner is the physical position


@pytest.mark.parametrize("convention", ["centre", "topleft"])
def test_anchor_choice_finds_the_physical_anchor(convention):
    ys, angs = flappy_run()
    centre, tl = corner_and_centre(ys, angs, convention)
    rng = np.random.default_rng(1)
    noise = rng.normal(0, 0.1, centre.shape).astype(np.float32)  # detector noise, same on both anchors
    tr = make_track(centre + noise, tl=tl + noise, angle=angs)
    assert choose_anchor(tr) == convention
    cfg = resolve_phi_config([tr], PhiConfig())
    assert cfg.anchor == convention
    # with the right anchor the vertical acceleration is gravity (1), 0 at terminal speed, or a flap's jump
    def regular(anchor):
        acc = np.diff(phi_from_track(tr, PhiConfig(anchor=anchor)).values[1:, 3])
        allowed = np.array([0.0, 1.0, *range(-19, -9)])
        return np.mean(np.abs(acc[:, None] - allowed[None]).min(1) < 0.5)

    wrong = "topleft" if convention == "centre" else "centre"
    assert regular(convention) > 0.98
    assert regular(wrong) < regular(convention) - 0.05


def test_anchor_centre_without_corner():
    assert choose_anchor(make_track(np.zeros((10, 2)))) == "centre"
    with pytest.raises(InputError, match="top-left"):
        phi_from_track(make_track(np.zeros((10, 2))), PhiConfig(anchor="topleft"))


@pytest.mark.parametrize("history", [1, 2])
def test_online_equals_offline_on_found_frames(history):
    ys, angs = flappy_run(120, seed=3)
    centre, tl = corner_and_centre(ys, angs, "centre")
    found = np.ones(len(ys), bool)
    found[[30, 31, 70]] = False
    tr = make_track(centre, found, tl=tl)
    cfg = PhiConfig(anchor="centre", history=history)
    off = phi_from_track(tr, cfg)
    on = OnlinePhi(cfg)
    rows, flags = [], []
    for t in range(len(ys)):
        d = Detection(x=float(centre[t, 0]), y=float(centre[t, 1]), found=True) if found[t] else Detection()
        rows.append(on.update(d))
        flags.append(on.last_filled)
    rows = np.array(rows)
    assert flags == off.filled.tolist()
    ok = ~off.filled
    np.testing.assert_allclose(rows[ok], off.values[ok], atol=1e-4)
    on.reset()
    first = on.update(Detection(x=1.0, y=2.0, found=True))
    np.testing.assert_allclose(first[:4], [1, 2, 0, 0]) and on.last_filled


def test_bad_config():
    with pytest.raises(InputError):
        PhiConfig(anchor="middle")
    with pytest.raises(InputError):
        PhiConfig(history=3)
