"""The dynamics MLP fits the flappy physics from explorer-like data; inference through it finds the expert's actions."""

import numpy as np
import pytest
import torch
from _flappy_physics import expert_policy, explorer_transitions, phi_of, rollout

from vidimit.dynamics import DynamicsConfig, load_dynamics, save_dynamics, train_dynamics
from vidimit.errors import InputError
from vidimit.inference import agreement, infer_actions
from vidimit.types import Transitions

torch.set_num_threads(1)
NAMES = ("x", "y", "vx", "vy")


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(0)
    tr = explorer_transitions(60, rng, noise_px=0.1)
    logs = []
    dyn = train_dynamics(tr, DynamicsConfig(), seed=0, names=NAMES, log=lambda m, s, v: logs.append((m, s, v)))
    return dyn, tr, logs


def test_fits_flappy_physics_to_subpixel(fitted):
    dyn, _tr, logs = fitted
    assert dyn.net[0].out_features == 64  # one hidden layer of 64 units (the paper: 16; DynamicsConfig says why)
    rng = np.random.default_rng(5)
    test = explorer_transitions(10, rng)
    err = np.abs(dyn.predict(test.phi, test.actions) - test.next_phi)
    assert err[:, 1].mean() < 0.3 and err[:, 3].mean() < 0.3  # y and vy, px
    # The flap case in particular: vy' = -9 whatever vy was.
    pred_flap = dyn.predict(test.phi, np.ones(len(test), np.int64))
    assert np.abs(pred_flap[:, 3] + 9).mean() < 0.3
    val = [v for m, _, v in logs if m == "dynamics/val_rmse"]
    assert val and val[-1] < 0.5
    losses = [v for m, _, v in logs if m == "dynamics/loss"]
    assert losses[-1] < losses[0] / 3  # x and vx are pure detector noise, a floor on the standardised loss


def test_inference_through_fitted_dynamics_matches_expert(fitted):
    dyn = fitted[0]
    for seed in (10, 11):
        rng = np.random.default_rng(seed)
        ys, acts = rollout(expert_policy(rng.uniform(200, 300)), 1000, rng)
        inf = infer_actions(phi_of(ys, rng, noise_px=0.1), dyn)
        assert agreement(inf, acts, inf.valid) >= 0.995


def test_prioritised_sampling_weights_change_the_fit():
    # Two regimes of the same state: the high-priority transitions should dominate what f learns.
    rng = np.random.default_rng(0)
    phi = rng.normal(0, 1, (2000, 2)).astype(np.float32)
    acts = np.zeros(2000, np.int64)
    bias = np.where(np.arange(2000) < 1000, 1.0, -1.0).astype(np.float32)[:, None]
    tr = Transitions(phi=phi, actions=acts, next_phi=phi + bias, reward=np.ones(2000, np.float32))
    p = np.where(np.arange(2000) < 1000, 0.99, 0.01)
    cfg = DynamicsConfig(steps=800, val_fraction=0.0)
    dyn = train_dynamics(tr, cfg, seed=0, n_actions=2, sample_p=p / p.sum())
    mean_delta = float((dyn.predict(phi, acts) - phi).mean())
    assert mean_delta > 0.8


def test_continuous_actions_and_gradients():
    rng = np.random.default_rng(0)
    phi = rng.uniform(-5, 5, (3000, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, (3000, 2)).astype(np.float32)
    nxt = phi + 2.0 * act  # position control: the action is the step
    tr = Transitions(phi=phi, actions=act, next_phi=nxt, reward=np.ones(3000, np.float32))
    dyn = train_dynamics(tr, DynamicsConfig(steps=1500), seed=0, names=("px", "py"))
    assert not dyn.discrete
    assert np.abs(dyn.predict(phi[:100], act[:100]) - nxt[:100]).mean() < 0.1
    # Gradient descent on the action through f recovers the action that explains a transition.
    a = torch.zeros(1, 2, requires_grad=True)
    target = torch.tensor([[1.0, -0.5]]) * 2.0 + torch.from_numpy(phi[:1])
    opt = torch.optim.Adam([a], lr=0.05)
    for _ in range(300):
        loss = ((dyn.torch_forward(torch.from_numpy(phi[:1]), a) - target) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert np.allclose(a.detach().numpy(), [[1.0, -0.5]], atol=0.1)


def test_save_load_roundtrip_and_bad_checkpoints(fitted, tmp_path):
    dyn, tr, _ = fitted
    p = tmp_path / "dynamics.pt"
    save_dynamics(p, dyn)
    back = load_dynamics(p, names=NAMES)
    assert np.allclose(back.predict(tr.phi[:50], tr.actions[:50]), dyn.predict(tr.phi[:50], tr.actions[:50]))
    with pytest.raises(InputError, match="phi"):
        load_dynamics(p, names=("x", "y"))
    with pytest.raises(InputError, match="no such"):
        load_dynamics(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a readable"):
        load_dynamics(tmp_path / "bad.pt")


def test_same_seed_same_model():
    tr = explorer_transitions(10, np.random.default_rng(3))
    cfg = DynamicsConfig(steps=200)
    a = train_dynamics(tr, cfg, seed=7, names=NAMES)
    b = train_dynamics(tr, cfg, seed=7, names=NAMES)
    assert np.array_equal(a.predict(tr.phi, tr.actions), b.predict(tr.phi, tr.actions))
