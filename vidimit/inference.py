"""Infer the expert's actions through the dynamics model: a*_t = argmin_a |phi_{t+1} - f(phi_t, a)| (paper 3.3).

Timing (vidimit/types.py): frame t is what the agent saw before action t, and action t first shows in frame t+1.
So the expert pair for action index t is (phi[t], phi[t+1]); a trajectory of T+1 phis gives T actions.
tests/test_inference.py pins this: aligned inference matches the true actions, a one-step shift does not.

confidence_t = (error of the second-best action) - (error of the best), in phi units: 0 is a tie.
valid_t is False where phi[t] or phi[t+1] was gap-filled, and at t = 0, where phi[0]'s velocity is not observed
(there is no frame before it); those steps still get an action, but the policy should not learn from them.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from vidimit.types import InferredActions, Phi


class DiscreteDynamics(Protocol):
    n_actions: int | None

    def predict_all(self, phi: np.ndarray) -> np.ndarray: ...  # [N, D] -> [N, n_actions, D]


def action_errors(phi_values: np.ndarray, dynamics: DiscreteDynamics) -> np.ndarray:
    """[T+1, D] phis -> [T, n_actions] errors |phi[t+1] - f(phi[t], a)| (Euclidean, phi units)."""
    v = np.asarray(phi_values, np.float32)
    if v.ndim != 2 or len(v) < 2:
        raise ValueError(f"need phi values [T+1, D] with T >= 1, got {v.shape}")
    pred = dynamics.predict_all(v[:-1])  # [T, n, D]: what each action would have led to from phi[t]
    return np.linalg.norm(pred - v[1:, None, :], axis=2)


def infer_actions(phi: Phi, dynamics: DiscreteDynamics, skip_first: bool = True) -> InferredActions:
    """Discrete actions for one trajectory of T+1 phis -> InferredActions with T entries.

    skip_first: mark t = 0 invalid (phi[0]'s backward-difference velocity is unobserved); pass False for
    state trajectories whose first velocity is measured.
    """
    err = action_errors(phi.values, dynamics)
    order = np.argsort(err, axis=1, kind="stable")
    rows = np.arange(len(err))
    best = order[:, 0]
    conf = err[rows, order[:, 1]] - err[rows, best] if err.shape[1] > 1 else np.full(len(err), np.inf)
    valid = ~phi.filled[:-1] & ~phi.filled[1:]
    if skip_first and len(valid):
        valid[0] = False
    return InferredActions(actions=best.astype(np.int64), confidence=conf.astype(np.float32),
                           valid=valid, source=phi.source)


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


def balanced_agreement(inferred: InferredActions | np.ndarray, true_actions: np.ndarray) -> float:
    """Mean over the true classes of the fraction inferred right: flaps are rare, so plain agreement of
    'never flap' is already ~90%; this is 0.5 for any constant or misaligned guess."""
    a = inferred.actions if isinstance(inferred, InferredActions) else np.asarray(inferred)
    t = np.asarray(true_actions)
    if a.shape != t.shape:
        raise ValueError(f"balanced_agreement: inferred {a.shape} and true {t.shape} actions differ in length")
    recalls = [float(np.mean(a[t == c] == c)) for c in np.unique(t)]
    return float(np.mean(recalls)) if recalls else float("nan")
