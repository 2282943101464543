"""Action inference under known dynamics, including the off-by-one pin between frames and actions."""

import numpy as np
from _flappy_physics import TrueDynamics, expert_policy, phi_of, rollout

from vidimit.inference import (
    agreement,
    balanced_agreement,
    changed_fraction,
    confidence_drift_warning,
    infer_actions,
)
from vidimit.types import Phi


def _expert(seed=0, T=600):
    rng = np.random.default_rng(seed)
    ys, acts = rollout(expert_policy(250.0), T, rng)
    return ys, acts, rng


def test_aligned_inference_recovers_true_actions_and_shift_does_not():
    ys, acts, _rng = _expert()
    assert 0.05 < acts.mean() < 0.5, "the synthetic expert should flap sometimes, not always"
    inf = infer_actions(phi_of(ys), TrueDynamics())
    assert len(inf) == len(acts) == len(ys) - 1
    # t = 0 is flagged invalid (phi[0] has no observed velocity); everywhere else it must be exact.
    assert not inf.valid[0] and inf.valid[1:].all()
    assert agreement(inf, acts, inf.valid) == 1.0
    assert balanced_agreement(inf.actions[1:], acts[1:]) == 1.0
    # One-step shift between frames and actions (the prototype's bug): flaps are no longer found. Plain
    # agreement stays near the no-flap rate (~90%), so the balanced figure (0.5 = chance) is the one to watch.
    assert balanced_agreement(inf.actions[1:], acts[:-1]) < 0.6
    assert balanced_agreement(inf.actions[:-1], acts[1:]) < 0.6
    assert agreement(inf.actions[1:], acts[:-1]) < agreement(inf, acts) - 0.05
    # Pairing phi[t+1] -> phi[t+2] with action t (frames shifted by one) is just as wrong.
    shifted = Phi(values=phi_of(ys).values[1:], filled=np.zeros(len(ys) - 1, bool), names=("x", "y", "vx", "vy"))
    assert balanced_agreement(infer_actions(shifted, TrueDynamics()).actions[1:], acts[1:-1]) < 0.6


def test_inference_survives_detector_noise_and_reports_margin():
    ys, acts, rng = _expert(seed=1)
    phi = phi_of(ys, rng, noise_px=0.15)
    inf = infer_actions(phi, TrueDynamics())
    assert agreement(inf, acts, inf.valid) >= 0.995
    assert (inf.confidence >= 0).all()
    # Double flaps (vy = -9 -> -9 vs -8) are the low-margin cases; ordinary flaps are far apart.
    double = np.zeros(len(acts), bool)
    double[1:] = (acts[1:] == 1) & (acts[:-1] == 1)
    single = (acts == 1) & ~double
    single[0] = False
    assert np.median(inf.confidence[single]) > 5.0
    if double.any():
        assert np.median(inf.confidence[double]) < 2.0


def test_gap_filled_steps_are_invalid():
    ys, _acts, _ = _expert(seed=2, T=100)
    phi = phi_of(ys)
    filled = np.zeros(len(ys), bool)
    filled[40:43] = True
    inf = infer_actions(Phi(values=phi.values, filled=filled, names=phi.names), TrueDynamics())
    assert not inf.valid[39:43].any() and inf.valid[43]
    assert infer_actions(phi, TrueDynamics(), skip_first=False).valid[0]


def test_changed_fraction():
    a = [np.array([0, 1, 0, 0]), np.array([1, 1])]
    assert changed_fraction(a, a) == 0.0
    assert changed_fraction(a, [np.array([0, 1, 0, 1]), np.array([1, 1])]) == 1 / 6
    assert changed_fraction([], a) == 1.0


# (cycle, fraction of the expert's steps inferred with a margin under 1) of real learn runs, session 4's benches
CATCHER_SEED2 = [(1, 0.0017), (2, 0.0037), (3, 0.0145), (4, 0.1234), (5, 0.127), (6, 0.0735)]  # agreement 96.5%
CATCHER_SEED0 = [(1, 0.0056), (2, 0.0064), (3, 0.0067)]  # 99.97%
FLAPPER_SEED0 = [(1, 0.0577), (2, 0.0704), (3, 0.0766), (4, 0.072), (5, 0.0492), (6, 0.0007)]  # 100%
FLAPPER_SEED1 = [(1, 0.0205), (2, 0.0246), (3, 0.0183), (4, 0.0251), (5, 0.0227), (6, 0.0245)]  # 100%


def test_confidence_drift_is_said_when_the_last_cycle_is_much_less_sure_on_both_games():
    w = confidence_drift_warning(CATCHER_SEED2)
    assert w is not None and "\n" not in w
    assert "cycle (6)" in w and "7.3%" in w and "0.2% at cycle 1" in w
    for quiet in (CATCHER_SEED0, FLAPPER_SEED0, FLAPPER_SEED1, [(1, 0.3)], []):
        assert confidence_drift_warning(quiet) is None, quiet
    # a resumed cycle's later row replaces the interrupted one's
    assert confidence_drift_warning([(1, 0.001), (2, 0.2), (2, 0.001)]) is None
    assert confidence_drift_warning([(1, 0.001), (2, 0.001), (2, 0.2)]) is not None
