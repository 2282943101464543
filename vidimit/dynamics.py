"""The dynamics model f(phi_t, a_t) -> phi_{t+1} (paper 2.2.1 and 3.3): an MLP with one hidden layer of 16 units.

Fit by MSE on the explorer's transitions (minibatches drawn with the replay buffer's reward priorities, see
vidimit.replay). Inputs are standardised and the model predicts the standardised DELTA phi_{t+1} - phi_t: the
delta is small and nearly action-determined (a flap sets vy), where the absolute next phi is dominated by
phi_t, so an MLP of 16 units fits it to a fraction of a pixel.

Actions: discrete ([N] int, one-hot inside) or continuous ([N, A] float, standardised inside). `torch_forward`
is differentiable in both phi and the actions, for gradient-based action inference (engineer E).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vidimit.errors import InputError
from vidimit.runs import atomic_torch_save
from vidimit.types import Transitions

DYNAMICS_FORMAT = 1


@dataclass(frozen=True)
class DynamicsConfig:
    """hidden: units of the one hidden layer (paper: 16). steps/batch/lr: Adam with a cosine decay; 4000 steps of
    512 take ~3 s on one core. val_fraction: held-out transitions for the reported error (not used to fit)."""

    hidden: int = 16
    activation: str = "relu"  # relu fits the piecewise-linear flap physics exactly; tanh is smoother
    steps: int = 4000
    batch: int = 512
    lr: float = 1e-2
    lr_final: float = 1e-4
    weight_decay: float = 0.0
    val_fraction: float = 0.1


def _std_floor(std: np.ndarray) -> np.ndarray:
    # A constant component (the flapper's x) has std 0; floor it relative to the others so its tiny
    # detector jitter neither divides by zero nor dominates the loss.
    return np.maximum(std, max(1e-2 * float(std.max(initial=0.0)), 1e-6)).astype(np.float32)


class Dynamics:
    """A trained f. `predict(phi [N, D], actions [N] or [N, A]) -> next_phi [N, D]` (numpy);
    `predict_all(phi) -> [N, n_actions, D]` for discrete actions; `torch_forward` for gradients."""

    def __init__(self, net, names: Sequence[str], n_actions: int | None, action_dim: int | None,
                 stats: dict[str, np.ndarray], cfg: DynamicsConfig):
        self.net = net
        self.names = tuple(names)
        self.n_actions = n_actions  # discrete: number of actions; continuous: None
        self.action_dim = action_dim  # continuous: A; discrete: None
        self.stats = {k: np.asarray(v, np.float32) for k, v in stats.items()}
        self.cfg = cfg

    @property
    def discrete(self) -> bool:
        return self.n_actions is not None

    def _action_input(self, actions):
        import torch

        if self.discrete:
            a = torch.as_tensor(np.asarray(actions) if not torch.is_tensor(actions) else actions).long()
            if a.ndim != 1:
                raise ValueError(f"discrete dynamics expects actions [N], got {tuple(a.shape)}")
            if len(a) and (int(a.min()) < 0 or int(a.max()) >= self.n_actions):
                raise ValueError(f"action out of range 0..{self.n_actions - 1}")
            return torch.nn.functional.one_hot(a, self.n_actions).float()
        a = torch.as_tensor(actions, dtype=torch.float32)
        if a.ndim != 2 or a.shape[1] != self.action_dim:
            raise ValueError(f"continuous dynamics expects actions [N, {self.action_dim}], got {tuple(a.shape)}")
        return (a - torch.as_tensor(self.stats["act_mean"])) / torch.as_tensor(self.stats["act_std"])

    def torch_forward(self, phi, actions):
        """Differentiable f: phi [N, D] tensor, actions [N] long or [N, A] float tensor -> next phi [N, D]."""
        import torch

        phi = torch.as_tensor(phi, dtype=torch.float32)
        s = self.stats
        x = torch.cat([(phi - torch.as_tensor(s["phi_mean"])) / torch.as_tensor(s["phi_std"]),
                       self._action_input(actions)], dim=1)
        delta = self.net(x) * torch.as_tensor(s["delta_std"]) + torch.as_tensor(s["delta_mean"])
        return phi + delta

    def predict(self, phi: np.ndarray, actions: np.ndarray) -> np.ndarray:
        import torch

        phi = np.asarray(phi, np.float32)
        if phi.ndim != 2 or phi.shape[1] != len(self.names):
            raise ValueError(f"Dynamics.predict: phi must be [N, {len(self.names)}], got {phi.shape}")
        with torch.no_grad():
            return self.torch_forward(torch.from_numpy(phi), actions).numpy()

    def predict_all(self, phi: np.ndarray) -> np.ndarray:
        """[N, D] -> [N, n_actions, D]: f(phi, a) for every discrete action a."""
        if not self.discrete:
            raise ValueError("predict_all needs a discrete-action dynamics model")
        N = len(phi)
        out = [self.predict(phi, np.full(N, a, np.int64)) for a in range(self.n_actions)]
        return np.stack(out, axis=1)


def _make_net(in_dim: int, out_dim: int, cfg: DynamicsConfig):
    import torch.nn as nn

    act = {"relu": nn.ReLU, "tanh": nn.Tanh}.get(cfg.activation)
    if act is None:
        raise ValueError(f"DynamicsConfig.activation must be relu or tanh, got {cfg.activation!r}")
    return nn.Sequential(nn.Linear(in_dim, cfg.hidden), act(), nn.Linear(cfg.hidden, out_dim))


def train_dynamics(transitions: Transitions, cfg: DynamicsConfig, seed: int, model: Dynamics | None = None, *,
                   names: Sequence[str] | None = None, n_actions: int | None = None,
                   sample_p: np.ndarray | None = None,
                   log: Callable[[str, int, float], None] | None = None, step0: int = 0) -> Dynamics:
    """Fit f on `transitions` by MSE on the standardised delta.

    model: warm start (its normalisation is kept, so the weights stay meaningful across the learn cycles).
    names: the phi names (default: model's, else x0..); n_actions: discrete action count (default: max+1).
    sample_p: [N] sampling probabilities of the transitions (ReplayBuffer.probabilities()); None = uniform.
    log(metric, step, value): "dynamics/loss" (standardised MSE), "dynamics/val_rmse" (phi units).
    """
    import torch

    tr = transitions
    if len(tr) < 2:
        raise ValueError(f"train_dynamics needs at least 2 transitions, got {len(tr)}")
    D = tr.phi.shape[1]
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    discrete = tr.discrete
    if model is None:
        names = tuple(names) if names is not None else tuple(f"x{i}" for i in range(D))
        delta = tr.next_phi - tr.phi
        stats = {"phi_mean": tr.phi.mean(0), "phi_std": _std_floor(tr.phi.std(0)),
                 "delta_mean": delta.mean(0), "delta_std": _std_floor(delta.std(0))}
        if discrete:
            n_act = int(n_actions if n_actions is not None else int(tr.actions.max()) + 1)
            a_dim, in_dim = None, D + n_act
        else:
            n_act, a_dim = None, int(tr.actions.shape[1])
            stats["act_mean"] = tr.actions.mean(0)
            stats["act_std"] = _std_floor(tr.actions.std(0))
            in_dim = D + a_dim
        model = Dynamics(_make_net(in_dim, D, cfg), names, n_act, a_dim, stats, cfg)
    else:
        if model.discrete != discrete or len(model.names) != D:
            raise ValueError("train_dynamics: warm-start model does not match the transitions' phi/action kind")
        model.cfg = cfg

    # Hold out a fixed random subset for the reported error; fit on the rest by priority.
    N = len(tr)
    perm = rng.permutation(N)
    n_val = round(cfg.val_fraction * N) if N >= 20 else 0
    val_idx, fit_idx = perm[:n_val], perm[n_val:]
    p = None
    if sample_p is not None:
        sample_p = np.asarray(sample_p, np.float64)
        if sample_p.shape != (N,):
            raise ValueError(f"sample_p must be [N]={N}, got {sample_p.shape}")
        p = sample_p[fit_idx] / sample_p[fit_idx].sum()

    s = model.stats
    phi_t = torch.from_numpy(tr.phi.astype(np.float32))
    target = torch.from_numpy(((tr.next_phi - tr.phi - s["delta_mean"]) / s["delta_std"]).astype(np.float32))
    acts = tr.actions
    net = model.net
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.steps, 1), eta_min=cfg.lr_final)
    x_phi = (phi_t - torch.as_tensor(s["phi_mean"])) / torch.as_tensor(s["phi_std"])
    a_in = model._action_input(torch.as_tensor(acts))
    x_all = torch.cat([x_phi, a_in], dim=1)
    net.train()
    log_every = max(cfg.steps // 50, 1)
    for step in range(cfg.steps):
        idx = torch.from_numpy(rng.choice(fit_idx, size=min(cfg.batch, len(fit_idx)), replace=True, p=p))
        loss = torch.mean((net(x_all[idx]) - target[idx]) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if log is not None and (step % log_every == 0 or step == cfg.steps - 1):
            log("dynamics/loss", step0 + step, loss.item())
    net.eval()
    if log is not None and n_val:
        pred = model.predict(tr.phi[val_idx], acts[val_idx])
        log("dynamics/val_rmse", step0 + cfg.steps, float(np.sqrt(np.mean((pred - tr.next_phi[val_idx]) ** 2))))
    return model


def save_dynamics(path: str | Path, dyn: Dynamics) -> None:
    atomic_torch_save(path, {
        "format": DYNAMICS_FORMAT, "state_dict": dyn.net.state_dict(), "names": list(dyn.names),
        "n_actions": dyn.n_actions, "action_dim": dyn.action_dim,
        "stats": {k: v.tolist() for k, v in dyn.stats.items()}, "cfg": asdict(dyn.cfg),
    })


def load_dynamics(path: str | Path, names: Sequence[str] | None = None) -> Dynamics:
    """Load a checkpoint; InputError if it is missing, corrupt, or made for other phi names than `names`."""
    from vidimit.runs import load_torch_checkpoint

    p = Path(path)
    ck = load_torch_checkpoint(p, DYNAMICS_FORMAT, "dynamics", names=names)
    try:
        cfg = DynamicsConfig(**ck["cfg"])
        stats = {k: np.asarray(v, np.float32) for k, v in ck["stats"].items()}
        D = len(ck["names"])
        in_dim = D + (ck["n_actions"] if ck["n_actions"] is not None else ck["action_dim"])
        net = _make_net(in_dim, D, cfg)
        net.load_state_dict(ck["state_dict"])
        net.eval()
    except Exception as e:
        raise InputError(f"{p}: not a readable dynamics checkpoint ({type(e).__name__})") from None
    return Dynamics(net, ck["names"], ck["n_actions"], ck["action_dim"], stats, cfg)
