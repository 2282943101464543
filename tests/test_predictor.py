"""The next-phi LSTM: learns the expert's motion better than extrapolation; online stepping equals the offline run."""

import numpy as np
import pytest
import torch
from _flappy_physics import expert_policy, phi_of, rollout

from vidimit.errors import InputError
from vidimit.predictor import PredictorConfig, load_predictor, save_predictor, split_trajectories, train_predictor

torch.set_num_threads(1)
NAMES = ("x", "y", "vx", "vy")


def _demos(n=6, T=300, seed=0):
    """Expert trajectories whose target height changes every 100 steps; the target is the 'state' context."""
    rng = np.random.default_rng(seed)
    phis, states, frames = [], [], []
    for _ in range(n):
        ys, targets, y_all = [], [], []
        y0 = 250.0
        for k in range(T // 100):
            tgt = float(rng.uniform(150, 350))
            seg, _ = rollout(expert_policy(tgt), 100, rng, y0=y0)
            y_all.append(seg[:-1] if k < T // 100 - 1 else seg)
            targets.append(np.full(len(y_all[-1]), tgt))
            y0 = float(seg[-1])
        ys = np.concatenate(y_all)
        tg = np.concatenate(targets)
        phis.append(phi_of(ys).values)
        states.append(tg[:, None].astype(np.float32))
        f = np.zeros((len(ys), 80, 80), np.uint8)  # the target drawn as a bright row
        for t, v in enumerate(tg):
            f[t, int(v / 512 * 80)] = 255
        frames.append(f)
    return phis, states, frames


def test_split_by_trajectory():
    tr, val = split_trajectories(10, 0.2, seed=0)
    assert len(tr) == 8 and len(val) == 2 and not set(tr) & set(val)
    assert split_trajectories(1, 0.2, 0) == ([0], [])
    assert len(split_trajectories(2, 0.2, 0)[1]) == 1


def test_state_predictor_beats_extrapolation_and_steps_online(tmp_path):
    phis, states, _ = _demos()
    logs = []
    cfg = PredictorConfig(context="state", steps=300, hidden=32)
    pred = train_predictor(phis, states, cfg, seed=0, names=NAMES, log=lambda m, s, v: logs.append((m, v)))
    assert np.isfinite(pred.val_error_px)
    assert pred.val_error_px < 0.7 * pred.val_error_const_vel_px
    # The context is what makes the expert's next move predictable: without it the LSTM does worse.
    blind = train_predictor(phis, None, PredictorConfig(context="none", steps=300, hidden=32), seed=0, names=NAMES)
    assert pred.val_error_px < 0.8 * blind.val_error_px
    assert any(m == "predictor/val_error_px" for m, _ in logs)
    # Online stepping from an episode start gives exactly the offline sequence.
    seq = pred.predict_sequence(phis[0][:50], states[0][:50])
    pred.reset()
    online = np.stack([pred.step(phis[0][t], states[0][t]) for t in range(50)])
    assert np.allclose(seq, online, atol=1e-4)
    pred.reset()
    assert np.allclose(pred.step(phis[0][0], states[0][0]), seq[0], atol=1e-4)
    # Round trip, and a checkpoint for other phi names is refused.
    save_predictor(tmp_path / "p.pt", pred)
    back = load_predictor(tmp_path / "p.pt", names=NAMES)
    assert np.allclose(back.predict_sequence(phis[1], states[1]), pred.predict_sequence(phis[1], states[1]))
    assert back.val_error_px == pred.val_error_px
    with pytest.raises(InputError):
        load_predictor(tmp_path / "p.pt", names=("x", "y"))
    (tmp_path / "bad.pt").write_text("junk")
    with pytest.raises(InputError):
        load_predictor(tmp_path / "bad.pt")


def test_frame_predictor_runs_and_is_deterministic():
    phis, _, frames = _demos(n=3, T=200, seed=1)
    cfg = PredictorConfig(context="frame", steps=20, eval_every=10, hidden=16)
    a = train_predictor(phis, frames, cfg, seed=3, names=NAMES)
    b = train_predictor(phis, frames, cfg, seed=3, names=NAMES)
    pa, pb = a.predict_sequence(phis[0], frames[0]), b.predict_sequence(phis[0], frames[0])
    assert pa.shape == phis[0].shape and np.array_equal(pa, pb)
    a.reset()
    assert np.allclose(a.step(phis[0][0], frames[0][0]), pa[0], atol=1e-4)
    # a long video goes through in chunks with the LSTM state carried: the same predictions as one pass
    chunked = a.predict_sequence(phis[0], frames[0], chunk=37)
    assert chunked.shape == pa.shape and np.allclose(chunked, pa, atol=1e-5)
    assert np.array_equal(a.predict_sequence(phis[0], frames[0], chunk=len(phis[0])), pa)
    with pytest.raises(ValueError):
        a.step(phis[0][0], np.zeros((40, 40), np.uint8))
