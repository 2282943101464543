"""The next-phi predictor p(phi_{t+1} | s_1..t) (paper 2.1, 3.3): an LSTM over the expert's history.

Per-step input: the standardised phi_t together with a CONTEXT: either the 80x80 grey frame through a small CNN
(`context="frame"`, videos: where the expert goes next depends on the pipes, which only the frame shows; a
predictor of phi alone is a ballistic extrapolation), or a state vector (`context="state"`, engineer E's state
demos), or nothing (`context="none"`). It predicts the standardised DELTA phi_{t+1} - phi_t.

Training: whole trajectories are split 80/20 into train/validation (by trajectory, never by step, so the
validation error is on episodes the model never saw); minibatches are random chunks of the train trajectories
with a short burn-in (no loss) that warms the LSTM state. The reported validation error runs the LSTM over each
validation trajectory from its start, exactly as the explorer does online, and is the mean Euclidean error of
the position components in px (`predictor/val_error_px`), beside that of a constant-velocity extrapolation
(`predictor/val_error_const_vel_px`) for scale. The best-validation weights are kept.

Online (explorer): `reset()` at each episode start, then `step(phi_t, context_t) -> predicted phi_{t+1}`; the
LSTM state is carried inside the object.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vidimit.errors import InputError
from vidimit.runs import atomic_torch_save

PREDICTOR_FORMAT = 1
CONTEXTS = ("frame", "state", "none")


@dataclass(frozen=True)
class PredictorConfig:
    """Defaults train on 10 x 1000 frames in about a minute on one core (validation error plateaus by then).

    steps: gradient steps (minibatches of `batch` chunks of `chunk` steps); validated every `eval_every`.

    frame_pool: the 80x80 frame is average-pooled by this factor first (40x40 still shows the pipes and is 4x
    cheaper). error_dims: the phi names the reported error is taken over (None: all).
    """

    context: str = "frame"
    frame_pool: int = 2
    channels: tuple[int, int, int] = (8, 16, 16)
    feat_dim: int = 32
    hidden: int = 64
    steps: int = 400
    eval_every: int = 100
    chunk: int = 64
    burn_in: int = 8
    batch: int = 8
    lr: float = 2e-3
    val_fraction: float = 0.2
    error_dims: tuple[str, ...] | None = ("x", "y")

    def __post_init__(self) -> None:
        if self.context not in CONTEXTS:
            raise ValueError(f"PredictorConfig.context must be one of {CONTEXTS}, got {self.context!r}")
        if self.chunk <= self.burn_in:
            raise ValueError("PredictorConfig.chunk must be longer than burn_in")


def _make_net(D: int, ctx_dim: int, cfg: PredictorConfig):
    import torch
    import torch.nn as nn

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            feat = 0
            if cfg.context == "frame":
                c1, c2, c3 = cfg.channels
                side = 80 // cfg.frame_pool
                self.enc = nn.Sequential(
                    nn.AvgPool2d(cfg.frame_pool) if cfg.frame_pool > 1 else nn.Identity(),
                    nn.Conv2d(1, c1, 5, stride=2), nn.ReLU(),
                    nn.Conv2d(c1, c2, 3, stride=2), nn.ReLU(),
                    nn.Conv2d(c2, c3, 3, stride=2), nn.ReLU(), nn.Flatten())
                with torch.no_grad():
                    n = self.enc(torch.zeros(1, 1, side * cfg.frame_pool, side * cfg.frame_pool)).shape[1]
                self.enc.append(nn.Linear(n, cfg.feat_dim))
                self.enc.append(nn.ReLU())
                feat = cfg.feat_dim
            elif cfg.context == "state":
                self.enc = nn.Sequential(nn.Linear(ctx_dim, cfg.feat_dim), nn.ReLU())
                feat = cfg.feat_dim
            self.lstm = nn.LSTM(D + feat, cfg.hidden, batch_first=True)
            self.head = nn.Linear(cfg.hidden, D)

        def forward(self, phi_n, ctx, hc=None):
            """phi_n [B, T, D] standardised; ctx [B, T, 80, 80] uint8 / [B, T, S] float / None -> delta_n [B, T, D]."""
            B, T = phi_n.shape[:2]
            parts = [phi_n]
            if cfg.context == "frame":
                x = ctx.reshape(B * T, 1, 80, 80).float() / 255.0
                parts.append(self.enc(x).reshape(B, T, -1))
            elif cfg.context == "state":
                parts.append(self.enc(ctx.float()))
            out, hc = self.lstm(torch.cat(parts, dim=2), hc)
            return self.head(out), hc

    return Net()


class Predictor:
    """A trained next-phi predictor: offline `predict_sequence`, online `reset` / `step`."""

    def __init__(self, net, names: Sequence[str], stats: dict[str, np.ndarray], cfg: PredictorConfig,
                 ctx_dim: int, val_error_px: float = float("nan"), val_error_const_vel_px: float = float("nan")):
        self.net = net
        self.names = tuple(names)
        self.stats = {k: np.asarray(v, np.float32) for k, v in stats.items()}
        self.cfg = cfg
        self.ctx_dim = ctx_dim
        self.val_error_px = float(val_error_px)
        self.val_error_const_vel_px = float(val_error_const_vel_px)
        self._hc = None

    def __getstate__(self) -> dict:
        """Pickled as its weights: the net's class is local to `_make_net` (it closes over the config), and a
        predictor travels to refine's worker processes inside its signals."""
        state = dict(self.__dict__)
        net = state.pop("net")
        state["_net_state"] = ({k: v.detach().cpu() for k, v in net.state_dict().items()}, net.training)
        return state

    def __setstate__(self, state: dict) -> None:
        weights, training = state.pop("_net_state")
        self.__dict__.update(state)
        self.net = _make_net(len(self.names), self.ctx_dim, self.cfg)
        self.net.load_state_dict(weights)
        self.net.train(training)

    def _ctx_tensor(self, ctx):
        import torch

        if self.cfg.context == "none":
            return None
        arr = np.asarray(ctx)
        if self.cfg.context == "frame":
            if arr.shape[-2:] != (80, 80) or arr.dtype != np.uint8:
                raise ValueError(f"predictor context must be 80x80 uint8 frames (vidimit.frames), got {arr.shape}")
            return torch.from_numpy(np.ascontiguousarray(arr))
        if arr.shape[-1] != self.ctx_dim:
            raise ValueError(f"predictor context must be state vectors [.., {self.ctx_dim}], got {arr.shape}")
        return torch.from_numpy(((arr - self.stats["ctx_mean"]) / self.stats["ctx_std"]).astype(np.float32))

    def _norm(self, phi: np.ndarray) -> np.ndarray:
        return ((np.asarray(phi, np.float32) - self.stats["phi_mean"]) / self.stats["phi_std"]).astype(np.float32)

    def predict_sequence(self, phi_values: np.ndarray, context=None, chunk: int = 4096) -> np.ndarray:
        """[T, D] phis (+ [T, ...] context) of one trajectory -> [T, D] predictions of phi[t+1], run from t = 0.

        The trajectory goes through the net `chunk` steps at a time with the LSTM state carried over, so a 1 h
        video (108,000 frames) needs the float frames and activations of one chunk, not ~4 GB of them; a
        trajectory of at most `chunk` steps takes the one-pass path it always took (the same numbers)."""
        import torch

        v = np.asarray(phi_values, np.float32)
        vn = self._norm(v)
        dev = next(self.net.parameters()).device  # the training device while it trains, else the CPU
        out, hc = [], None
        with torch.no_grad():
            for a in range(0, len(v), max(1, int(chunk))):
                b = a + max(1, int(chunk))
                ctx = None if self.cfg.context == "none" else self._ctx_tensor(context[a:b])
                d, hc = self.net(torch.from_numpy(vn[a:b])[None].to(dev), None if ctx is None else ctx[None].to(dev),
                                 hc)
                out.append(d[0].cpu().numpy())
        d_all = np.concatenate(out) if out else np.zeros_like(v)
        return v + d_all * self.stats["delta_std"] + self.stats["delta_mean"]

    def reset(self) -> None:
        """Start a new episode: forget the LSTM state."""
        self._hc = None

    def step(self, phi: np.ndarray, context=None) -> np.ndarray:
        """Feed phi_t [D] (+ context_t) of the current episode; returns the predicted phi_{t+1} [D]."""
        import torch

        v = np.asarray(phi, np.float32)
        ctx = self._ctx_tensor(context)
        with torch.no_grad():
            d, self._hc = self.net(torch.from_numpy(self._norm(v))[None, None],
                                   None if ctx is None else ctx[None, None], self._hc)
        return v + d[0, 0].numpy() * self.stats["delta_std"] + self.stats["delta_mean"]


def _std_floor(std: np.ndarray) -> np.ndarray:
    return np.maximum(std, max(1e-2 * float(np.max(std, initial=0.0)), 1e-6)).astype(np.float32)


def split_trajectories(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Indices (train, val) of n trajectories, split by trajectory; [] val when n == 1 (split in time instead)."""
    if n < 2:
        return list(range(n)), []
    perm = np.random.default_rng(seed).permutation(n)
    n_val = min(max(1, round(val_fraction * n)), n - 1)
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


def train_predictor(phis: Sequence[np.ndarray], contexts: Sequence[np.ndarray] | None, cfg: PredictorConfig,
                    seed: int, *, names: Sequence[str], valid: Sequence[np.ndarray] | None = None,
                    log: Callable[[str, int, float], None] | None = None, progress: bool = False,
                    device: str = "cpu") -> Predictor:
    """Fit the LSTM on expert trajectories (on `device`; the predictor comes back on the CPU, where the explorer's
    reward calls it step by step).

    phis: per trajectory [T_i, D] float phi values (Phi.values); contexts: per trajectory [T_i, 80, 80] uint8
    frames (context "frame") or [T_i, S] states ("state"), None for "none"; valid: per trajectory [T_i] bool,
    False where phi was gap-filled (no loss on a step whose phi_t or phi_{t+1} is filled).
    log(metric, step, value): predictor/loss, predictor/val_error_px, predictor/val_error_const_vel_px.
    """
    import torch
    from tqdm import tqdm

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    phis = [np.asarray(p, np.float32) for p in phis]
    if not phis or any(len(p) < 3 for p in phis):
        raise ValueError("train_predictor needs trajectories of at least 3 steps")
    D = phis[0].shape[1]
    if cfg.context != "none" and (contexts is None or len(contexts) != len(phis)):
        raise ValueError(f"context {cfg.context!r} needs one context array per trajectory")
    ctxs = list(contexts) if contexts is not None and cfg.context != "none" else [None] * len(phis)
    for p, c in zip(phis, ctxs, strict=True):
        if c is not None and len(c) != len(p):
            raise ValueError(f"context has {len(c)} steps for a trajectory of {len(p)}")
    masks = []
    for i, p in enumerate(phis):
        ok = np.ones(len(p), bool) if valid is None else np.asarray(valid[i], bool)
        m = np.zeros(len(p), bool)  # loss at t needs phi[t] and phi[t+1] measured
        m[:-1] = ok[:-1] & ok[1:]
        masks.append(m)

    tr_idx, val_idx = split_trajectories(len(phis), cfg.val_fraction, seed)
    if not val_idx:  # one trajectory: validate on its last 20% in time
        T = len(phis[0])
        cut = int(T * (1 - cfg.val_fraction))
        train_set = [(phis[0][:cut], None if ctxs[0] is None else ctxs[0][:cut], masks[0][:cut])]
        val_set = [(phis[0][cut:], None if ctxs[0] is None else ctxs[0][cut:], masks[0][cut:])]
    else:
        train_set = [(phis[i], ctxs[i], masks[i]) for i in tr_idx]
        val_set = [(phis[i], ctxs[i], masks[i]) for i in val_idx]

    all_phi = np.concatenate([p for p, _, _ in train_set])
    deltas = np.concatenate([(p[1:] - p[:-1])[m[:-1]] for p, _, m in train_set])
    stats = {"phi_mean": all_phi.mean(0), "phi_std": _std_floor(all_phi.std(0)),
             "delta_mean": deltas.mean(0), "delta_std": _std_floor(deltas.std(0))}
    ctx_dim = 0
    if cfg.context == "state":
        all_ctx = np.concatenate([np.asarray(c, np.float32) for _, c, _ in train_set])
        ctx_dim = all_ctx.shape[1]
        stats["ctx_mean"], stats["ctx_std"] = all_ctx.mean(0), _std_floor(all_ctx.std(0))
    model = Predictor(_make_net(D, ctx_dim, cfg), names, stats, cfg, ctx_dim)
    net = model.net
    dev = torch.device(device)
    net.to(dev)
    err_idx = [i for i, n in enumerate(model.names) if cfg.error_dims is None or n in cfg.error_dims] or list(range(D))

    def val_errors() -> tuple[float, float]:
        net.eval()
        errs, cv = [], []
        for p, c, m in val_set:
            pred = model.predict_sequence(p, c)
            e = np.linalg.norm((pred[:-1] - p[1:])[:, err_idx], axis=1)
            # constant velocity: phi[t+1] ~ phi[t] + (phi[t] - phi[t-1])
            prev = np.concatenate([p[:1], p[:-1]])
            e_cv = np.linalg.norm(((2 * p - prev)[:-1] - p[1:])[:, err_idx], axis=1)
            mm = m[:-1].copy()
            mm[0] = False
            errs.append(e[mm])
            cv.append(e_cv[mm])
        net.train()
        return float(np.concatenate(errs).mean()), float(np.concatenate(cv).mean())

    # Pre-normalise each training trajectory once.
    prepared = []
    for p, c, m in train_set:
        pn = model._norm(p)
        tgt = np.zeros_like(pn)
        tgt[:-1] = ((p[1:] - p[:-1]) - stats["delta_mean"]) / stats["delta_std"]
        prepared.append((torch.from_numpy(pn).to(dev), model._ctx_tensor(c).to(dev) if c is not None else None,
                         torch.from_numpy(tgt.astype(np.float32)).to(dev), torch.from_numpy(m).to(dev)))
    lengths = np.array([len(p) for p, _, _ in train_set])
    chunk = int(min(cfg.chunk, lengths.min()))
    burn = min(cfg.burn_in, chunk - 1)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.steps, 1), eta_min=cfg.lr / 20)
    best, best_state = float("inf"), None
    val_err, val_cv = float("nan"), float("nan")
    net.train()
    for step in tqdm(range(cfg.steps), desc="predictor", unit="step", disable=not progress, leave=False):
        traj = rng.integers(0, len(prepared), cfg.batch)
        starts = [int(rng.integers(0, len(prepared[j][0]) - chunk + 1)) for j in traj]
        pn = torch.stack([prepared[j][0][s:s + chunk] for j, s in zip(traj, starts, strict=True)])
        tg = torch.stack([prepared[j][2][s:s + chunk] for j, s in zip(traj, starts, strict=True)])
        mk = torch.stack([prepared[j][3][s:s + chunk] for j, s in zip(traj, starts, strict=True)]).clone()
        mk[:, :burn] = False
        cx = None
        if cfg.context != "none":
            cx = torch.stack([prepared[j][1][s:s + chunk] for j, s in zip(traj, starts, strict=True)])
        out, _ = net(pn, cx)
        if bool(mk.any()):  # a chunk inside a detector gap has nothing to learn from
            loss = ((out - tg) ** 2).mean(dim=2)[mk].mean()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            if log is not None and step % 10 == 0:
                log("predictor/loss", step, loss.item())
        sched.step()
        if (step + 1) % cfg.eval_every == 0 or step == cfg.steps - 1:
            val_err, val_cv = val_errors()
            if log is not None:
                log("predictor/val_error_px", step + 1, val_err)
            if val_err < best:
                best, best_state = val_err, copy.deepcopy(net.state_dict())
    if best_state is not None:
        net.load_state_dict(best_state)
    net.to("cpu").eval()
    model.val_error_px, model.val_error_const_vel_px = best, val_cv
    if log is not None:
        log("predictor/val_error_const_vel_px", cfg.steps, val_cv)
        log("predictor/best_val_error_px", cfg.steps, best)
    return model


def save_predictor(path: str | Path, model: Predictor) -> None:
    atomic_torch_save(path, {
        "format": PREDICTOR_FORMAT, "state_dict": model.net.state_dict(), "names": list(model.names),
        "stats": {k: v.tolist() for k, v in model.stats.items()}, "cfg": asdict(model.cfg),
        "ctx_dim": model.ctx_dim, "val_error_px": model.val_error_px,
        "val_error_const_vel_px": model.val_error_const_vel_px,
    })


def load_predictor(path: str | Path, names: Sequence[str] | None = None) -> Predictor:
    """Load a checkpoint; InputError if missing, corrupt, or made for other phi names than `names`."""
    from vidimit.runs import load_torch_checkpoint

    p = Path(path)
    ck = load_torch_checkpoint(p, PREDICTOR_FORMAT, "predictor", names=names)
    try:
        c = dict(ck["cfg"])
        c["channels"] = tuple(c["channels"])
        if c.get("error_dims") is not None:
            c["error_dims"] = tuple(c["error_dims"])
        cfg = PredictorConfig(**c)
        net = _make_net(len(ck["names"]), int(ck["ctx_dim"]), cfg)
        net.load_state_dict(ck["state_dict"])
        net.eval()
    except Exception as e:
        raise InputError(f"{p}: not a readable predictor checkpoint ({type(e).__name__})") from None
    return Predictor(net, ck["names"], ck["stats"], cfg, int(ck["ctx_dim"]), ck["val_error_px"],
                     ck["val_error_const_vel_px"])
