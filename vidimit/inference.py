"""Infer the expert's actions through the dynamics model: a*_t = argmin_a |phi_{t+1} - f(phi_t, a)| (paper 3.3).

Timing (vidimit/types.py): frame t is what the agent saw before action t, and action t first shows in frame t+1.
So the expert pair for action index t is (phi[t], phi[t+1]); a trajectory of T+1 phis gives T actions.
tests/test_inference.py pins this: aligned inference matches the true actions, a one-step shift does not.

confidence_t = (error of the second-best action) - (error of the best), in phi units: 0 is a tie.
valid_t is False where phi[t] or phi[t+1] was gap-filled, and at t = 0, where phi[0]'s velocity is not observed
(there is no frame before it); those steps still get an action, but the policy should not learn from them.

Lag and momentum (issue 11, item 4). When f also sees the H previous actions (vidimit.dynamics, `history`),
the step's error depends on a window of actions, so one action is no longer pinned by its own pair: the actions
are decoded as a SEQUENCE. `decode` is min-sum Viterbi over the states (a_{t-H+1}, ..., a_t): the path that
minimises the summed errors |phi_{t+1} - f(phi_t, a_{t-H..t})| (the history before the video's first frame is
free), and confidence_t is the min-marginal margin: the best total of a path with another action at t minus the
best total. Steps without evidence (a gap-filled phi, and t = 0 whose velocity is unobserved) add nothing.
With H = 0 the costs do not interact and this is exactly the per-step argmin and its margin.

Actions f cannot tell apart (`indistinguishable`): two actions whose predicted next phi differ by less than
`merge_tol` of the largest typical action effect at (nearly) every expert step, in any position of the window,
cannot be inferred, only guessed; they are merged (the lower index stands for the group) and decoding uses only
the groups' first members, so cloning learns one class for them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from vidimit.types import InferredActions, Phi


class DiscreteDynamics(Protocol):
    n_actions: int | None

    def predict_all(self, phi: np.ndarray) -> np.ndarray: ...  # [N, D] -> [N, n_actions, D]


@dataclass(frozen=True)
class InferenceConfig:
    """merge_tol: two actions whose predicted next phi differ by less than this fraction of the largest typical
    action effect (the largest median gap between two actions' predictions) are the same for f at a step;
    merge_quantile: ... at this fraction of the expert's steps or more, they are merged. Relative, so no game's
    pixel scale is built in: on Flapper and Catcher a copied action's gap stays under 0.05 of the effect at
    99.5% of the steps, the closest real pair's over 0.1 at 99.5% (tests/test_lag.py).

    prior_weight: with an action history, the decoder adds prior_weight x that effect x -log p(a_t), p the action
    rates of a first decoding: a tie-breaker where phi cannot tell (the agent pinned at a wall, where NOOP, a
    press into the wall and a press cancelled by the next one all leave it still), too small to outvote a real
    difference (Catcher: 0.42 px per nat against 3 px for one step of a press)."""

    merge_tol: float = 0.1
    merge_quantile: float = 0.995
    prior_weight: float = 0.05  # sequence decoding: x the largest typical action effect, per nat of -log p(action)


def _history(dynamics: object) -> int:
    return int(getattr(dynamics, "history", 0) or 0)


def window_errors(phi_values: np.ndarray, dynamics: object) -> np.ndarray:
    """[T+1, D] phis -> [T, n^(H+1)] errors |phi[t+1] - f(phi[t], window)| for every action window (base-n index,
    a_{t-H} the most significant digit; H = 0: [T, n], as `action_errors`)."""
    v = np.asarray(phi_values, np.float32)
    if v.ndim != 2 or len(v) < 2:
        raise ValueError(f"need phi values [T+1, D] with T >= 1, got {v.shape}")
    if _history(dynamics) == 0:
        return action_errors(v, dynamics)  # type: ignore[arg-type]
    pred = dynamics.predict_windows(v[:-1])  # type: ignore[attr-defined]
    return np.linalg.norm(pred - v[1:, None, :], axis=2)


def _digits(n: int, history: int) -> np.ndarray:
    """[n^(H+1), H+1]: the actions (a_{t-H}, ..., a_t) of every window index."""
    W = n ** (history + 1)
    return np.array([[(w // n ** (history - j)) % n for j in range(history + 1)] for w in range(W)], np.int64)


def decode(costs: np.ndarray, n_actions: int, history: int,
           allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Min-sum Viterbi: costs [T, n^(H+1)] -> (actions [T] int64, min-marginal margins [T] float32).

    A window w holds (a_{t-H}, ..., a_t) in base n; the state before step t is w // n, the state after is
    w % n^H. allowed: [n] bool, the actions a path may use (the others are merged into an allowed one).
    """
    n, H = int(n_actions), int(history)
    T, W = costs.shape
    if n ** (H + 1) != W:
        raise ValueError(f"decode: costs have {W} windows, expected {n}^{H + 1}")
    c = np.asarray(costs, np.float64).copy()
    if allowed is not None:
        c[:, ~np.asarray(allowed, bool)[_digits(n, H)].all(axis=1)] = np.inf
    S = n ** H
    alpha = np.zeros((T + 1, S))  # alpha[t][s]: the best cost of steps < t that ends in state s (free start)
    back = np.zeros((T, S), np.int64)  # the window that reached each state
    for t in range(T):
        grid = (alpha[t].repeat(n) + c[t]).reshape(n, S)  # [oldest action of the window, state after]
        back[t] = np.argmin(grid, axis=0) * S + np.arange(S)
        alpha[t + 1] = grid.min(axis=0)
    beta = np.zeros((T + 1, S))  # beta[t][s]: the best cost of steps >= t from state s
    for t in range(T - 1, -1, -1):
        beta[t] = (c[t] + np.tile(beta[t + 1], n)).reshape(S, n).min(axis=1)
    w = np.arange(W)
    marg = alpha[:-1][:, w // n] + c + beta[1:][:, w % S]  # [T, W]: the best path through window w at step t
    per_action = np.stack([marg[:, w % n == a].min(axis=1) for a in range(n)], axis=1)  # min-marginals of a_t
    actions = np.zeros(T, np.int64)
    s = int(np.argmin(alpha[T]))
    for t in range(T - 1, -1, -1):
        win = int(back[t, s])
        actions[t] = win % n
        s = win // n
    srt = np.sort(per_action, axis=1)
    margin = srt[:, 1] - srt[:, 0] if n > 1 else np.full(T, np.inf)
    return actions, np.nan_to_num(margin, nan=np.inf).astype(np.float32)


def _pair_gaps(preds: list[np.ndarray], n: int, H: int) -> dict[tuple[int, int], np.ndarray]:
    """Per pair of actions, per step: how far swapping them in some position of the window moves f's prediction
    (averaged over the window's other actions)."""
    P = np.concatenate([np.asarray(p, np.float64) for p in preds if len(p)], axis=0)
    T, D = len(P), P.shape[-1]
    grid = P.reshape((T,) + (n,) * (H + 1) + (D,))
    gaps: dict[tuple[int, int], np.ndarray] = {}
    for a in range(n):
        for b in range(a + 1, n):
            gap = np.zeros(T)
            for j in range(H + 1):
                d = np.linalg.norm(np.take(grid, a, axis=1 + j) - np.take(grid, b, axis=1 + j), axis=-1)
                gap = np.maximum(gap, d.reshape(T, -1).mean(axis=1))
            gaps[a, b] = gap
    return gaps


def effect_scale(preds: list[np.ndarray], n_actions: int, history: int) -> float:
    """The largest typical action effect: the largest median (over steps) gap between two actions' predictions."""
    if not any(len(p) for p in preds) or n_actions < 2:
        return 0.0
    return max(float(np.median(g)) for g in _pair_gaps(preds, n_actions, history).values())


def indistinguishable(errors_or_preds: list[np.ndarray], n_actions: int, history: int,
                      cfg: InferenceConfig = InferenceConfig()) -> list[tuple[int, ...]]:
    """Groups (of 2 or more) of actions that f cannot tell apart at the expert's steps.

    errors_or_preds: per video, f's predictions [T, n^(H+1), D] for every window (`Dynamics.predict_windows`)
    on the steps with evidence. Two actions are told apart at a step if swapping one for the other in some
    position of the window moves the prediction (averaged over the window's other actions) by merge_tol x the
    largest median gap of any two actions or more; they are merged if they are told apart at fewer than
    1 - merge_quantile of the steps.
    """
    n, H = int(n_actions), int(history)
    if not any(len(p) for p in errors_or_preds) or n < 2:
        return []
    gaps = _pair_gaps(errors_or_preds, n, H)
    scale = max(float(np.median(g)) for g in gaps.values())
    same = np.eye(n, dtype=bool)
    for (a, b), gap in gaps.items():
        told = float(np.mean(gap >= cfg.merge_tol * scale)) if scale > 0 else 0.0
        same[a, b] = same[b, a] = told < 1 - cfg.merge_quantile
    groups, seen = [], set()
    for a in range(n):
        if a in seen:
            continue
        g = tuple(b for b in range(n) if b == a or (same[a, b] and b not in seen))
        seen.update(g)
        if len(g) > 1:
            groups.append(g)
    return groups


def action_errors(phi_values: np.ndarray, dynamics: DiscreteDynamics) -> np.ndarray:
    """[T+1, D] phis -> [T, n_actions] errors |phi[t+1] - f(phi[t], a)| (Euclidean, phi units)."""
    v = np.asarray(phi_values, np.float32)
    if v.ndim != 2 or len(v) < 2:
        raise ValueError(f"need phi values [T+1, D] with T >= 1, got {v.shape}")
    pred = dynamics.predict_all(v[:-1])  # [T, n, D]: what each action would have led to from phi[t]
    return np.linalg.norm(pred - v[1:, None, :], axis=2)


def _valid(phi: Phi, skip_first: bool) -> np.ndarray:
    valid = ~phi.filled[:-1] & ~phi.filled[1:]
    if skip_first and len(valid):
        valid[0] = False
    return valid


def infer_actions(phi: Phi, dynamics: DiscreteDynamics, skip_first: bool = True,
                  allowed: np.ndarray | None = None, prior: np.ndarray | None = None) -> InferredActions:
    """Discrete actions for one trajectory of T+1 phis -> InferredActions with T entries.

    skip_first: mark t = 0 invalid (phi[0]'s backward-difference velocity is unobserved); pass False for
    state trajectories whose first velocity is measured. allowed: [n] bool, the actions that may be inferred
    (the others were merged, see `indistinguishable`); default all. A dynamics model with an action history
    (`history` > 0) is decoded as a sequence (`decode`); without one, this is the per-step argmin.
    prior: [n] a cost added for each action taken (phi units), for the sequence decoder's ties (see infer_all).
    """
    valid = _valid(phi, skip_first)
    H = _history(dynamics)
    if H == 0 and allowed is None and prior is None:
        err = action_errors(phi.values, dynamics)
        order = np.argsort(err, axis=1, kind="stable")
        rows = np.arange(len(err))
        best = order[:, 0]
        conf = err[rows, order[:, 1]] - err[rows, best] if err.shape[1] > 1 else np.full(len(err), np.inf)
        return InferredActions(actions=best.astype(np.int64), confidence=conf.astype(np.float32),
                               valid=valid, source=phi.source)
    costs = window_errors(phi.values, dynamics)
    if H > 0:  # a step without evidence must not steer its neighbours' actions through the shared window
        costs = np.where(valid[:, None], costs, 0.0)
    if prior is not None:
        n = int(dynamics.n_actions)
        costs = costs + np.asarray(prior, np.float64)[np.arange(costs.shape[1]) % n][None, :]
    actions, conf = decode(costs, int(dynamics.n_actions), H, allowed)
    return InferredActions(actions=actions, confidence=conf, valid=valid, source=phi.source)


def infer_all(phis: list[Phi], dynamics: DiscreteDynamics, cfg: InferenceConfig = InferenceConfig(),
              skip_first: bool = True) -> tuple[list[InferredActions], list[tuple[int, ...]]]:
    """Every expert trajectory, after merging the actions f cannot tell apart anywhere in them.

    Returns (one InferredActions per phi, the merged groups: each group's first action stands for it).
    """
    n, H = int(dynamics.n_actions), _history(dynamics)
    preds = []
    for phi in phis:
        v = np.asarray(phi.values, np.float32)
        if len(v) < 2:
            continue
        p = dynamics.predict_windows(v[:-1]) if H else dynamics.predict_all(v[:-1])
        preds.append(p[_valid(phi, skip_first)])
    groups = indistinguishable(preds, n, H, cfg)
    allowed = None
    if groups:
        allowed = np.ones(n, bool)
        for g in groups:
            allowed[list(g[1:])] = False
    inferred = [infer_actions(phi, dynamics, skip_first, allowed) for phi in phis]
    if H == 0 or cfg.prior_weight <= 0 or not preds:
        return inferred, groups
    # sequence decoding: a second pass with the first pass's action rates as a small prior (ties at walls)
    acts = np.concatenate([inf.actions[inf.valid] for inf in inferred])
    rates = (np.bincount(acts, minlength=n) + 1.0) / (len(acts) + n)
    prior = cfg.prior_weight * effect_scale(preds, n, H) * -np.log(rates)
    return [infer_actions(phi, dynamics, skip_first, allowed, prior) for phi in phis], groups


def merged_line(groups: list[tuple[int, ...]], names: list[str] | None = None) -> str:
    """The one line that reports merged actions ("" if none)."""
    if not groups:
        return ""

    def nm(a: int) -> str:
        return names[a] if names is not None and a < len(names) else str(a)

    parts = ["{" + ", ".join(nm(a) for a in g) + "} as " + nm(g[0]) for g in groups]
    return ("inference: f cannot tell these actions apart anywhere in the expert's videos, so they are merged for "
            "cloning (not guessed): " + "; ".join(parts))


def agreement(inferred: InferredActions | np.ndarray, true_actions: np.ndarray,
              mask: np.ndarray | None = None) -> float:
    """Fraction of steps where the inferred action equals the true one (over `mask` if given)."""
    a = inferred.actions if isinstance(inferred, InferredActions) else np.asarray(inferred)
    t = np.asarray(true_actions)
    if a.shape != t.shape:
        raise ValueError(f"agreement: inferred {a.shape} and true {t.shape} actions differ in length")
    eq = a == t
    if mask is not None:
        eq = eq[np.asarray(mask, bool)]
    return float(eq.mean()) if eq.size else float("nan")


def changed_fraction(prev: list[np.ndarray], new: list[np.ndarray]) -> float:
    """Fraction of steps whose inferred action changed between two cycles (the learn loop's stopping test)."""
    a = np.concatenate([np.asarray(x) for x in prev]) if prev else np.zeros(0)
    b = np.concatenate([np.asarray(x) for x in new]) if new else np.zeros(0)
    if a.shape != b.shape or a.size == 0:
        return 1.0
    return float(np.mean(a != b))


def confidence_drift_warning(low_confidence: Sequence[tuple[int, float]], floor: float = 0.02,
                             ratio: float = 4.0) -> str | None:
    """One line when the last cycle's inference is much less sure than an earlier cycle's, else None (learn then
    goes back to the surest cycle's f and actions).

    low_confidence: (cycle, fraction of the expert's steps with a margin under 1), as learn logs it (a resumed
    cycle's later row wins). Why: f's held-out error is measured on the explorer's replay, so it can keep falling
    while f fits the expert's states worse (Catcher, seed 2: 0.27 -> 0.09 while the unsure steps grew from 0.2% to
    7.35% and the agreement fell to 96.5%); the margins on the expert's own frames are the signal learn has for it.
    """
    by_cycle = {int(c): float(v) for c, v in low_confidence}
    if len(by_cycle) < 2:
        return None
    cycles = sorted(by_cycle)
    last = by_cycle[cycles[-1]]
    best = min(cycles[:-1], key=lambda c: (by_cycle[c], c))
    if last < max(floor, ratio * by_cycle[best]):
        return None
    return (f"f of the last cycle ({cycles[-1]}) is unsure of {100 * last:.1f}% of the expert's steps, against "
            f"{100 * by_cycle[best]:.1f}% at cycle {best} (the explorer's later data fit f worse on the expert's "
            "states)")


def balanced_agreement(inferred: InferredActions | np.ndarray, true_actions: np.ndarray) -> float:
    """Mean over the true classes of the fraction inferred right: flaps are rare, so plain agreement of
    'never flap' is already ~90%; this is 0.5 for any constant or misaligned guess."""
    a = inferred.actions if isinstance(inferred, InferredActions) else np.asarray(inferred)
    t = np.asarray(true_actions)
    if a.shape != t.shape:
        raise ValueError(f"balanced_agreement: inferred {a.shape} and true {t.shape} actions differ in length")
    recalls = [float(np.mean(a[t == c] == c)) for c in np.unique(t)]
    return float(np.mean(recalls)) if recalls else float("nan")
