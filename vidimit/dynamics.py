"""The dynamics model f(phi_t, a_t) -> phi_{t+1} (paper 2.2.1 and 3.3): an MLP with one hidden layer (64 units; the
paper's 16 fit Flapper only for some initialisations: `DynamicsConfig.hidden`).

Fit by MSE on the explorer's transitions (minibatches drawn with the replay buffer's reward priorities, see
vidimit.replay). Inputs are standardised and the model predicts the standardised DELTA phi_{t+1} - phi_t: the
delta is small and nearly action-determined (a flap sets vy), where the absolute next phi is dominated by
phi_t, so a small MLP fits it to a fraction of a pixel.

Actions: discrete ([N] int, one-hot inside) or continuous ([N, A] float, standardised inside). `torch_forward`
is differentiable in both phi and the actions, for gradient-based action inference (engineer E).

Action history (issue 11, item 4). Games with input lag or momentum move phi by what was pressed before as well:
then f(phi_t, a_t) cannot be exact, and f(phi_t, a_t, a_{t-1}, ..., a_{t-H}) can. `history` = H previous
discrete actions are extra one-hot inputs (a zero vector where one is unknown: before an episode's start).
`select_history` fits H = 0..max_history on the same transitions and keeps the smallest H that no longer H beats
by more than a factor 1 + `history_tol` on held-out transitions, so a game without lag (Flapper) keeps H = 0 and
the per-step argmin. A longer H also beats a shorter one when it explains more than 1 + `history_tol` times as
much of phi's motion through the actions: the gain over f without the action (`no_action_error`: H = 0's
predictions averaged over the actions, no extra fit). That is how a pure one-step
delay shows when the motion the actions cause is small beside the detector's noise (CartPole: the force moves the
cart's velocity by under half a pixel a step, and only from the next step on; the held-out error drops 0.448 ->
0.375, far from a factor 2, while the actions' gain goes from nothing to 0.07: bench/bench_delay.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from vidimit.errors import InputError
from vidimit.runs import atomic_torch_save
from vidimit.types import Transitions

DYNAMICS_FORMAT = 1


@dataclass(frozen=True)
class DynamicsConfig:
    """hidden: units of the one hidden layer. 64, not the paper's 16 (BENCHMARKS.md, "Session 12"): with 16 the fit
    depends on the initialisation; on one Flapper learn's replay (seed 0) refits from three seeds inferred 99.13-
    100.00% of the expert's actions and the learn's own warm-started f 98.55%, with 4-9% of the expert's steps
    unsure, and the clone played 90.88 of 125; with 64 the three refits inferred 100.00% and that learn converged
    in 3 cycles (15,000 env steps, not 30,000) at 100.00%, its clone 115.31. Catcher: 99.95% either way.
    steps/batch/lr: Adam with a cosine decay; 4000 steps of 512 take a few seconds on one core. val_fraction:
    held-out transitions for the reported error (not used to fit)."""

    hidden: int = 64
    activation: str = "relu"  # relu fits the piecewise-linear flap physics exactly; tanh is smoother
    steps: int = 4000
    batch: int = 512
    lr: float = 1e-2
    lr_final: float = 1e-4
    weight_decay: float = 0.0
    val_fraction: float = 0.1
    history: int = 0  # previous discrete actions f sees (chosen by select_history; 0 = f(phi, a) as in the paper)
    max_history: int = 2  # select_history tries H = 0..max_history
    history_tol: float = 1.0  # the smallest H whose held-out error is <= (1 + tol) x any longer H's (+ 0.01)
    history_gain: bool = True  # ... and whose gain over an f that sees no action is >= any longer H's / (1 + tol)

    def __post_init__(self) -> None:
        if not 0 <= self.history <= self.max_history:
            raise ValueError(f"DynamicsConfig: need 0 <= history ({self.history}) <= max_history ({self.max_history})")


def _std_floor(std: np.ndarray) -> np.ndarray:
    # A constant component (the flapper's x) has std 0; floor it relative to the others so its tiny
    # detector jitter neither divides by zero nor dominates the loss.
    return np.maximum(std, max(1e-2 * float(std.max(initial=0.0)), 1e-6)).astype(np.float32)


class Dynamics:
    """A trained f. `predict(phi [N, D], actions [N] or [N, A]) -> next_phi [N, D]` (numpy);
    `predict_all(phi) -> [N, n_actions, D]` for discrete actions; `torch_forward` for gradients."""

    def __init__(self, net, names: Sequence[str], n_actions: int | None, action_dim: int | None,
                 stats: dict[str, np.ndarray], cfg: DynamicsConfig, history: int = 0):
        self.net = net
        self.names = tuple(names)
        self.n_actions = n_actions  # discrete: number of actions; continuous: None
        self.action_dim = action_dim  # continuous: A; discrete: None
        self.stats = {k: np.asarray(v, np.float32) for k, v in stats.items()}
        self.cfg = cfg
        self.history = int(history)  # previous actions among the inputs (discrete only)
        self.val_rmse = float("nan")  # held-out error of the last fit, phi units
        self.val_std_rmse = float("nan")  # the same in standardised delta units (comparable across components)
        self.val_index = np.zeros(0, np.int64)  # the transitions the last fit held out for them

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

    def _history_input(self, prev_actions, n: int):
        """[N, >= H] previous actions (a_{t-1} first; -1 = unknown) -> [N, H * n_actions] one-hot (zeros if unknown)."""
        import torch

        H = self.history
        if H == 0:
            return torch.zeros((n, 0))
        if prev_actions is None:
            raise ValueError(f"this dynamics model sees the {H} previous action(s): pass prev_actions [N, {H}]")
        p = torch.as_tensor(np.asarray(prev_actions) if not torch.is_tensor(prev_actions) else prev_actions).long()
        if p.ndim != 2 or p.shape[0] != n or p.shape[1] < H:
            raise ValueError(f"prev_actions must be [N={n}, >= {H}], got {tuple(p.shape)}")
        p = p[:, :H]
        if p.numel() and int(p.max()) >= self.n_actions:
            raise ValueError(f"previous action out of range -1..{self.n_actions - 1}")
        known = (p >= 0).float().unsqueeze(2)
        onehot = torch.nn.functional.one_hot(p.clamp(min=0), self.n_actions).float() * known
        return onehot.reshape(n, H * self.n_actions)

    def torch_forward(self, phi, actions, prev_actions=None):
        """Differentiable f: phi [N, D] tensor, actions [N] long or [N, A] float tensor, prev_actions [N, H] long
        (the previous actions, a_{t-1} first; only for a model with `history` > 0) -> next phi [N, D]."""
        import torch

        phi = torch.as_tensor(phi, dtype=torch.float32)
        s = self.stats
        parts = [(phi - torch.as_tensor(s["phi_mean"])) / torch.as_tensor(s["phi_std"]), self._action_input(actions)]
        if self.history:
            parts.append(self._history_input(prev_actions, len(phi)))
        delta = self.net(torch.cat(parts, dim=1)) * torch.as_tensor(s["delta_std"]) + torch.as_tensor(s["delta_mean"])
        return phi + delta

    def predict(self, phi: np.ndarray, actions: np.ndarray, prev_actions: np.ndarray | None = None) -> np.ndarray:
        import torch

        phi = np.asarray(phi, np.float32)
        if phi.ndim != 2 or phi.shape[1] != len(self.names):
            raise ValueError(f"Dynamics.predict: phi must be [N, {len(self.names)}], got {phi.shape}")
        with torch.no_grad():
            return self.torch_forward(torch.from_numpy(phi), actions, prev_actions).numpy()

    def predict_all(self, phi: np.ndarray, prev_actions: np.ndarray | None = None) -> np.ndarray:
        """[N, D] -> [N, n_actions, D]: f(phi, a) for every discrete action a (given the previous actions, if any)."""
        if not self.discrete:
            raise ValueError("predict_all needs a discrete-action dynamics model")
        N = len(phi)
        out = [self.predict(phi, np.full(N, a, np.int64), prev_actions) for a in range(self.n_actions)]
        return np.stack(out, axis=1)

    def predict_windows(self, phi: np.ndarray) -> np.ndarray:
        """[N, D] -> [N, n^(H+1), D]: f for every action window (a_{t-H}, ..., a_{t-1}, a_t), index in base n with
        a_{t-H} the most significant digit (H = `history`; H = 0 is `predict_all`)."""
        n, H = int(self.n_actions or 0), self.history
        if H == 0:
            return self.predict_all(phi)
        N = len(phi)
        W = n ** (H + 1)
        digits = np.array([[(w // n ** (H - j)) % n for j in range(H + 1)] for w in range(W)], np.int64)  # [W, H+1]
        cur = np.tile(digits[:, H], N)
        prev = np.tile(digits[:, :H][:, ::-1], (N, 1))  # a_{t-1} first
        phi_rep = np.repeat(np.asarray(phi, np.float32), W, axis=0)
        return self.predict(phi_rep, cur, prev).reshape(N, W, -1)


def _make_net(in_dim: int, out_dim: int, cfg: DynamicsConfig):
    import torch.nn as nn

    act = {"relu": nn.ReLU, "tanh": nn.Tanh}.get(cfg.activation)
    if act is None:
        raise ValueError(f"DynamicsConfig.activation must be relu or tanh, got {cfg.activation!r}")
    return nn.Sequential(nn.Linear(in_dim, cfg.hidden), act(), nn.Linear(cfg.hidden, out_dim))


def train_dynamics(transitions: Transitions, cfg: DynamicsConfig, seed: int, model: Dynamics | None = None, *,
                   names: Sequence[str] | None = None, n_actions: int | None = None,
                   sample_p: np.ndarray | None = None,
                   log: Callable[[str, int, float], None] | None = None, step0: int = 0,
                   device: str = "cpu") -> Dynamics:
    """Fit f on `transitions` by MSE on the standardised delta, on `device` (f comes back on the CPU, where
    inference and the explorer's wrapper call it).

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
    H = model.history if model is not None else int(cfg.history)
    if H and not discrete:
        raise ValueError("an action history is for discrete actions only")
    if H and (tr.prev_actions is None or tr.prev_actions.shape[1] < H):
        have = 0 if tr.prev_actions is None else tr.prev_actions.shape[1]
        raise ValueError(f"train_dynamics with history {H} needs the transitions' {H} previous actions (have {have})")
    if model is None:
        names = tuple(names) if names is not None else tuple(f"x{i}" for i in range(D))
        delta = tr.next_phi - tr.phi
        stats = {"phi_mean": tr.phi.mean(0), "phi_std": _std_floor(tr.phi.std(0)),
                 "delta_mean": delta.mean(0), "delta_std": _std_floor(delta.std(0))}
        if discrete:
            n_act = int(n_actions if n_actions is not None else int(tr.actions.max()) + 1)
            a_dim, in_dim = None, D + n_act * (1 + H)
        else:
            n_act, a_dim = None, int(tr.actions.shape[1])
            stats["act_mean"] = tr.actions.mean(0)
            stats["act_std"] = _std_floor(tr.actions.std(0))
            in_dim = D + a_dim
        model = Dynamics(_make_net(in_dim, D, cfg), names, n_act, a_dim, stats, cfg, history=H)
    else:
        if model.discrete != discrete or len(model.names) != D:
            raise ValueError("train_dynamics: warm-start model does not match the transitions' phi/action kind")
        model.cfg = cfg

    # Hold out a fixed random subset for the reported error; fit on the rest by priority.
    N = len(tr)
    perm = rng.permutation(N)
    n_val = round(cfg.val_fraction * N) if N >= 20 else 0
    val_idx, fit_idx = perm[:n_val], perm[n_val:]
    model.val_index = val_idx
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
    prev = tr.prev_actions[:, :H] if H else None
    net = model.net
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.steps, 1), eta_min=cfg.lr_final)
    x_phi = (phi_t - torch.as_tensor(s["phi_mean"])) / torch.as_tensor(s["phi_std"])
    a_in = model._action_input(torch.as_tensor(acts))
    x_all = torch.cat([x_phi, a_in, model._history_input(prev, N)] if H else [x_phi, a_in], dim=1)
    dev = torch.device(device)
    net.to(dev)
    x_all, target = x_all.to(dev), target.to(dev)
    net.train()
    log_every = max(cfg.steps // 50, 1)
    for step in range(cfg.steps):
        idx = torch.from_numpy(rng.choice(fit_idx, size=min(cfg.batch, len(fit_idx)), replace=True, p=p)).to(dev)
        loss = torch.mean((net(x_all[idx]) - target[idx]) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if log is not None and (step % log_every == 0 or step == cfg.steps - 1):
            log("dynamics/loss", step0 + step, loss.item())
    net.to("cpu").eval()
    if n_val:
        pred = model.predict(tr.phi[val_idx], acts[val_idx], None if prev is None else prev[val_idx])
        err = pred - tr.next_phi[val_idx]
        model.val_rmse = float(np.sqrt(np.mean(err ** 2)))
        model.val_std_rmse = float(np.sqrt(np.mean((err / s["delta_std"]) ** 2)))
        if log is not None:
            log("dynamics/val_rmse", step0 + cfg.steps, model.val_rmse)
    return model


def with_known_history(transitions: Transitions, history: int, sample_p: np.ndarray | None = None
                       ) -> tuple[Transitions, np.ndarray | None]:
    """The transitions whose first `history` previous actions are all known (and their renormalised priorities)."""
    tr = transitions
    if history == 0:
        return tr, sample_p
    if tr.prev_actions is None or tr.prev_actions.shape[1] < history:
        raise ValueError(f"the transitions do not carry {history} previous actions")
    keep = (tr.prev_actions[:, :history] >= 0).all(axis=1)
    out = Transitions(phi=tr.phi[keep], actions=tr.actions[keep], next_phi=tr.next_phi[keep], reward=tr.reward[keep],
                      prev_actions=tr.prev_actions[keep])
    p = None
    if sample_p is not None:
        p = np.asarray(sample_p, np.float64)[keep]
        p = p / p.sum()
    return out, p


@dataclass(frozen=True)
class HistoryChoice:
    """What `select_history` found: the chosen H and each candidate's held-out error (standardised, phi units)."""

    history: int
    val_std_rmse: dict[int, float]
    val_rmse: dict[int, float]
    models: dict[int, Dynamics] = field(default_factory=dict, repr=False, compare=False)  # every candidate
    no_action_std_rmse: float | None = None  # an f that sees no action: what the actions explain is measured from it

    def line(self) -> str:
        errs = ", ".join(f"H={h}: {e:.3f}" for h, e in sorted(self.val_std_rmse.items()))
        if self.no_action_std_rmse is not None:
            errs = f"no action: {self.no_action_std_rmse:.3f}, {errs}"
        why = "no lag seen" if self.history == 0 else f"the last {self.history} action(s) move phi too"
        return (f"dynamics: f sees {self.history} previous action(s) ({why}; held-out error, standardised: "
                f"{errs})")


def choose_history(val_std_rmse: dict[int, float], tol: float, no_action: float | None = None) -> int:
    """The smallest H that no longer H beats by more than a factor (1 + tol) (+ 0.01): an extra input must earn its
    place. A lag shows as a drop of several times (Catcher: 0.35 -> 0.06); fit noise between equally good models
    is well under 2x (Flapper: 0.040 vs 0.028). With `no_action` (the held-out error of an f that sees no action),
    a longer H also beats a shorter one when its gain over that, what the actions explain, is more than (1 + tol)
    times the shorter one's (+ 0.01): a delay whose effect is small beside the noise (CartPole: no action 0.443,
    H=0 0.440, H=1 0.362) shows there and not in the error's ratio; Flapper's H=1 explains no more than H=0 does
    (0.646: 0.436 vs 0.448)."""
    hs = sorted(val_std_rmse)

    def gain(h: int) -> float:
        return 0.0 if no_action is None else max(0.0, no_action - val_std_rmse[h])

    for h in hs:
        if all(val_std_rmse[h] <= (1 + tol) * val_std_rmse[k] + 0.01 and gain(k) <= (1 + tol) * gain(h) + 0.01
               for k in hs if k > h):
            return h
    return hs[-1]


def no_action_error(model: Dynamics, transitions: Transitions) -> float:
    """The held-out error (standardised) of f without the action: the H = 0 model's predictions for every action,
    averaged with the weights of how often each was taken, on the transitions its last fit (on `transitions`) held
    out. What the actions explain of phi's motion is measured from it, without a fit of its own: where the action
    changes nothing, this is f's own error; where it decides the motion (a flap), far above it."""
    val = model.val_index
    if not len(val) or not model.discrete:
        return float("nan")
    w = np.bincount(transitions.actions, minlength=model.n_actions)[: model.n_actions].astype(np.float64)
    pred = np.einsum("nad,a->nd", model.predict_all(transitions.phi[val]), w / w.sum())
    err = (pred - transitions.next_phi[val]) / model.stats["delta_std"]
    return float(np.sqrt(np.mean(err ** 2)))


def select_history(transitions: Transitions, cfg: DynamicsConfig, seed: int, *, names: Sequence[str] | None = None,
                   n_actions: int | None = None, sample_p: np.ndarray | None = None,
                   log: Callable[[str, int, float], None] | None = None, step0: int = 0, device: str = "cpu"
                   ) -> tuple[Dynamics, HistoryChoice]:
    """Fit f with H = 0..cfg.max_history previous actions and keep the smallest H that no longer H beats by more than
    a factor 1 + `cfg.history_tol` on its held-out transitions (`choose_history`). H = 0 is fitted on all the
    transitions exactly as `train_dynamics` alone would (so a game without lag gets the same f as before); H > 0 on
    those whose H previous actions are known (all but each episode's first steps). Returns (the chosen model, the
    choice with every candidate's error)."""
    H0 = replace(cfg, history=0)
    Hmax = 0
    if transitions.discrete and transitions.prev_actions is not None:
        Hmax = min(cfg.max_history, transitions.prev_actions.shape[1])
    train_log = None if log is None else (lambda m, st, v: log(m, st, v) if m == "dynamics/loss" else None)
    models = {0: train_dynamics(transitions, H0, seed, names=names, n_actions=n_actions, sample_p=sample_p,
                                log=train_log, step0=step0, device=device)}  # its loss curve: the cycle's
    import torch

    rng_state = torch.random.get_rng_state()  # the candidates leave torch's global RNG as the H = 0 fit alone would
    for h in range(1, Hmax + 1):
        tr, p = with_known_history(transitions, h, sample_p)
        if len(tr) < 20:
            break
        models[h] = train_dynamics(tr, replace(cfg, history=h), seed, names=names, n_actions=n_actions, sample_p=p,
                                   step0=step0, device=device)
    torch.random.set_rng_state(rng_state)
    no_action = no_action_error(models[0], transitions) if len(models) > 1 and cfg.history_gain else None
    errs = {h: m.val_std_rmse for h, m in models.items()}
    if no_action is not None and not np.isfinite(no_action):
        no_action = None
    chosen_h = choose_history(errs, cfg.history_tol, no_action) if all(np.isfinite(list(errs.values()))) else 0
    choice = HistoryChoice(chosen_h, errs, {h: m.val_rmse for h, m in models.items()}, models, no_action)
    chosen = models[choice.history]
    if log is not None:
        log("dynamics/history", step0 + cfg.steps, float(choice.history))
        for h, e in choice.val_std_rmse.items():
            log(f"dynamics/val_std_rmse_h{h}", step0 + cfg.steps, e)
        if no_action is not None:
            log("dynamics/val_std_rmse_no_action", step0 + cfg.steps, no_action)
        if np.isfinite(chosen.val_rmse):
            log("dynamics/val_rmse", step0 + cfg.steps, chosen.val_rmse)
    return chosen, choice


def save_dynamics(path: str | Path, dyn: Dynamics) -> None:
    atomic_torch_save(path, {
        "format": DYNAMICS_FORMAT, "state_dict": dyn.net.state_dict(), "names": list(dyn.names),
        "n_actions": dyn.n_actions, "action_dim": dyn.action_dim, "history": dyn.history,
        "stats": {k: v.tolist() for k, v in dyn.stats.items()}, "cfg": asdict(dyn.cfg),
    })


def load_dynamics(path: str | Path, names: Sequence[str] | None = None) -> Dynamics:
    """Load a checkpoint; InputError if it is missing, corrupt, or made for other phi names than `names`."""
    from vidimit.runs import load_torch_checkpoint

    p = Path(path)
    ck = load_torch_checkpoint(p, DYNAMICS_FORMAT, "dynamics", names=names)
    try:
        history = int(ck.get("history", 0))
        cfg = DynamicsConfig(**{**ck["cfg"], "history": history,
                                "max_history": max(history, int(ck["cfg"].get("max_history", history)))})
        stats = {k: np.asarray(v, np.float32) for k, v in ck["stats"].items()}
        D = len(ck["names"])
        n_in = ck["n_actions"] * (1 + history) if ck["n_actions"] is not None else ck["action_dim"]
        net = _make_net(D + n_in, D, cfg)
        net.load_state_dict(ck["state_dict"])
        net.eval()
    except Exception as e:
        raise InputError(f"{p}: not a readable dynamics checkpoint ({type(e).__name__})") from None
    return Dynamics(net, ck["names"], ck["n_actions"], ck["action_dim"], stats, cfg, history=history)
