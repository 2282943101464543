import numpy as np
import pytest

from vidimit.types import InferredActions, Phi, Track, Transitions


def _track(T=5):
    pos = np.zeros((T, 2), np.float32)
    return Track(pos, np.ones(T, bool), np.zeros(T, np.float32), np.zeros(T, np.int16), np.ones(T, np.float32))


def test_track_validates_shapes_and_nan():
    assert len(_track()) == 5 and _track().found_fraction == 1.0
    with pytest.raises(ValueError, match="pos_px"):
        Track(np.zeros((4, 2)), np.ones(5, bool), np.zeros(5), np.zeros(5), np.zeros(5))
    pos = np.zeros((3, 2), np.float32)
    pos[1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Track(pos, np.ones(3, bool), np.zeros(3), np.zeros(3), np.zeros(3))


def test_phi_and_transitions_validate():
    Phi(np.zeros((4, 2), np.float32), np.zeros(4, bool), ("x", "y"))
    with pytest.raises(ValueError, match="names"):
        Phi(np.zeros((4, 2), np.float32), np.zeros(4, bool), ("x",))
    with pytest.raises(ValueError, match="finite"):
        Phi(np.full((2, 1), np.inf, np.float32), np.zeros(2, bool), ("x",))
    t = Transitions(np.zeros((3, 2)), np.zeros(3, np.int64), np.zeros((3, 2)), np.zeros(3))
    assert t.discrete and len(t) == 3
    with pytest.raises(ValueError):
        Transitions(np.zeros((3, 2)), np.zeros(2, np.int64), np.zeros((3, 2)), np.zeros(3))


def test_inferred_actions_default_valid():
    ia = InferredActions(np.zeros(4, np.int64), np.zeros(4, np.float32))
    assert ia.valid.all() and len(ia.valid) == 4
