"""The continuous-action policy (paper 3.1, 3.2): an MLP on the standardised state with tanh-bounded actions,
its checkpoint, and the ways to train it: eq. 4 through a FROZEN dynamics f (`model_based_update`), gradient
inference of the expert's actions through f, and behaviour cloning from true actions (the baseline).

The MLP has the layout of stable-baselines3's DDPG actor `mu`, so weights copy 1:1 between the two
(vidimit.ddpg_explorer): one network for the model-based and the model-free learner, as in the paper.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

POLICY_FORMAT = "vidimit-mlp-1"


def _mlp(in_dim: int, hidden: Sequence[int], out_dim: int):
    """Linear-ReLU-...-Linear-Tanh: the same layout as stable-baselines3's DDPG actor `mu`, so weights copy 1:1."""
    import torch.nn as nn

    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers += [nn.Linear(d, out_dim), nn.Tanh()]
    return nn.Sequential(*layers)


def _make_policy_cls():
    import torch
    import torch.nn as nn

    class MlpPolicy(nn.Module):
        """pi(s) = low + (high - low) * (mu((s - mean) / std) + 1) / 2: states [B, S] (raw) -> actions [B, A]."""

        def __init__(self, state_dim: int, action_dim: int, hidden: Sequence[int], state_mean: np.ndarray,
                     state_std: np.ndarray, action_low: np.ndarray, action_high: np.ndarray):
            super().__init__()
            self.hidden = tuple(int(h) for h in hidden)
            self.mu = _mlp(state_dim, self.hidden, action_dim)
            self.register_buffer("state_mean", torch.as_tensor(np.asarray(state_mean, np.float32)))
            self.register_buffer("state_std", torch.as_tensor(np.asarray(state_std, np.float32)))
            self.register_buffer("action_low", torch.as_tensor(np.asarray(action_low, np.float32)))
            self.register_buffer("action_high", torch.as_tensor(np.asarray(action_high, np.float32)))

        def normalise(self, states):
            return (states - self.state_mean) / self.state_std

        def forward(self, states):
            u = self.mu(self.normalise(states))
            return self.action_low + (self.action_high - self.action_low) * (u + 1.0) / 2.0

        def act(self, state: np.ndarray) -> np.ndarray:
            """One raw state [S] -> action [A] (numpy), deterministic."""
            with torch.no_grad():
                return self(torch.as_tensor(np.asarray(state, np.float32))[None])[0].numpy()

    return MlpPolicy


def make_policy(state_dim: int, action_dim: int, hidden: Sequence[int], state_mean: np.ndarray,
                state_std: np.ndarray, action_low: np.ndarray, action_high: np.ndarray, seed: int):
    import torch

    torch.manual_seed(seed)
    return _make_policy_cls()(state_dim, action_dim, hidden, state_mean, state_std, action_low, action_high)


def state_stats(states: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the demo states; constant columns (an obstacle that never moves...) get std 1."""
    allst = np.concatenate(states).astype(np.float64)
    std = allst.std(0)
    return allst.mean(0).astype(np.float32), np.where(std > 1e-6, std, 1.0).astype(np.float32)


def save_mlp_policy(path: str | Path, policy, meta: dict[str, Any]) -> None:
    from vidimit.runs import atomic_torch_save

    atomic_torch_save(path, {"format": POLICY_FORMAT, "hidden": list(policy.hidden),
                             "state_dim": int(policy.state_mean.shape[0]),
                             "action_dim": int(policy.action_low.shape[0]),
                             "state_dict": policy.state_dict(), "meta": meta})


def load_mlp_policy(path: str | Path):
    """(policy, meta) from `save_mlp_policy`; InputError for a missing file or another kind of checkpoint."""
    from vidimit.runs import load_torch_checkpoint

    ck = load_torch_checkpoint(path, POLICY_FORMAT, "continuous (MLP) policy")
    S, A = ck["state_dim"], ck["action_dim"]
    pol = _make_policy_cls()(S, A, ck["hidden"], np.zeros(S), np.ones(S), -np.ones(A), np.ones(A))
    pol.load_state_dict(ck["state_dict"])
    pol.eval()
    return pol, dict(ck["meta"])



def infer_actions_gradient(dynamics, phi: np.ndarray, next_phi: np.ndarray, action_low: np.ndarray,
                           action_high: np.ndarray, steps: int = 300, lr: float = 0.1,
                           seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """argmin_a |f(phi, a) - next_phi|^2 for each expert pair, by gradient descent through f.

    The action is parametrised as low + (high - low) * sigmoid(z), so it stays inside the bounds f was fit on.
    dynamics: anything with a differentiable `torch_forward(phi [N, D], actions [N, A]) -> [N, D]`.
    Returns (actions [N, A], residual [N] = |f(phi, a) - next_phi|).
    """
    import torch

    torch.manual_seed(seed)
    phi_t = torch.as_tensor(np.asarray(phi, np.float32))
    nxt = torch.as_tensor(np.asarray(next_phi, np.float32))
    lo = torch.as_tensor(np.asarray(action_low, np.float32))
    hi = torch.as_tensor(np.asarray(action_high, np.float32))
    z = torch.zeros(len(phi_t), len(lo), requires_grad=True)  # starts at the middle of the box
    opt = torch.optim.Adam([z], lr=lr)
    for _ in range(steps):
        a = lo + (hi - lo) * torch.sigmoid(z)
        loss = ((dynamics.torch_forward(phi_t, a) - nxt) ** 2).sum(1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        a = lo + (hi - lo) * torch.sigmoid(z)
        res = torch.linalg.norm(dynamics.torch_forward(phi_t, a) - nxt, dim=1)
    return a.numpy(), res.numpy()


def expert_pairs(states: Sequence[np.ndarray], phi_slice: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s_t [N, S], phi_t [N, D], phi_{t+1} [N, D]) over all steps of all episodes."""
    s = np.concatenate([ep[:-1] for ep in states]).astype(np.float32)
    p = np.concatenate([ep[:-1, phi_slice] for ep in states]).astype(np.float32)
    n = np.concatenate([ep[1:, phi_slice] for ep in states]).astype(np.float32)
    return s, p, n


def _phi_scale(dynamics) -> np.ndarray:
    # residuals in units of the typical per-step change of each phi component, so cos/sin and velocities
    # (reacher) weigh alike
    return np.asarray(dynamics.stats["delta_std"], np.float32)


def model_based_update(policy, dynamics, states: np.ndarray, phi: np.ndarray, next_phi: np.ndarray, steps: int,
                       batch: int, lr: float, rng: np.random.Generator, optimizer=None,
                       log: Callable[[str, int, float], None] | None = None, step0: int = 0,
                       progress: bool = False, desc: str = "eq. 4") -> float:
    """Eq. 4, first term: `steps` Adam steps on mean |(f(phi_t, pi(s_t)) - phi_{t+1}) / scale|^2 with f frozen.

    Only the policy's parameters move (f's are excluded from the optimiser and get no gradient).
    Returns the mean loss of the last 10% of steps.
    """
    import torch
    from tqdm import tqdm

    for p in dynamics.net.parameters():
        p.requires_grad_(False)
    opt = optimizer or torch.optim.Adam(policy.parameters(), lr=lr)
    # a one-off fit (no optimiser handed in: one-shot transfer) anneals the step size for a precise end point;
    # Algorithm 1's repeated updates keep theirs constant
    sched = None if optimizer is not None else torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(steps, 1), lr * 0.05)
    s_t, p_t, n_t = (torch.as_tensor(x) for x in (states, phi, next_phi))
    scale = torch.as_tensor(_phi_scale(dynamics))
    losses = []
    for k in tqdm(range(steps), desc=desc, unit="step", disable=not progress, leave=False, mininterval=0.5):
        idx = torch.as_tensor(rng.integers(0, len(s_t), size=min(batch, len(s_t))))
        pred = dynamics.torch_forward(p_t[idx], policy(s_t[idx]))
        loss = (((pred - n_t[idx]) / scale) ** 2).sum(1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if sched is not None:
            sched.step()
        losses.append(loss.item())
        if log is not None and (k % max(steps // 10, 1) == 0 or k == steps - 1):
            log("policy/mb_loss", step0 + k, loss.item())
    for p in dynamics.net.parameters():
        p.requires_grad_(True)
    tail = losses[-max(len(losses) // 10, 1):] if losses else [float("nan")]
    return float(np.mean(tail))


def phi_error(policy, dynamics, states: np.ndarray, phi: np.ndarray, next_phi: np.ndarray) -> float:
    """RMS of |f(phi_t, pi(s_t)) - phi_{t+1}| in phi units (the eq. 4 residual, unscaled)."""
    import torch

    with torch.no_grad():
        pred = dynamics.torch_forward(torch.as_tensor(phi), policy(torch.as_tensor(states))).numpy()
    return float(np.sqrt(np.mean(np.sum((pred - next_phi) ** 2, axis=1))))


def train_bc(policy, states: np.ndarray, actions: np.ndarray, steps: int, batch: int, lr: float, seed: int) -> float:
    """Behaviour cloning from TRUE actions (the baseline): MSE between pi(s_t) and a_t, same network, budget and
    step-size schedule as the one-shot eq. 4 fit."""
    import torch

    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(steps, 1), lr * 0.05)
    s_t, a_t = torch.as_tensor(states), torch.as_tensor(actions)
    loss = torch.tensor(float("nan"))
    for _ in range(steps):
        idx = torch.as_tensor(rng.integers(0, len(s_t), size=min(batch, len(s_t))))
        loss = ((policy(s_t[idx]) - a_t[idx]) ** 2).sum(1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return float(loss.item())
