"""The explorer's (phi, a, phi', r) transitions, sampled in proportion to their estimated reward.

The paper (3.3) found prioritised sampling "essential to learn a good dynamics model": the explorer also
visits states the expert never does (stuck against the ceiling, falling into the ground), where the
dynamics differ (clamps, collisions). Transitions there get a low estimated reward, so sampling with
P(i) ~ (r_i + eps)^alpha fits f mostly where the expert's transitions are, without dropping the rest
(eps > 0 keeps every transition reachable; alpha = 0 is uniform sampling).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vidimit.runs import atomic_save_npz, load_npz
from vidimit.types import Transitions


@dataclass(frozen=True)
class ReplayConfig:
    """alpha: priority exponent (0 = uniform). eps: added to r so zero-reward transitions stay sampleable.
    capacity: the oldest transitions are dropped beyond it (50,000 = the whole default budget)."""

    alpha: float = 0.6
    eps: float = 0.05
    capacity: int = 200_000


class ReplayBuffer:
    """Growable arrays of transitions; `add` one at a time (the explorer), `sample` a prioritised batch."""

    def __init__(self, cfg: ReplayConfig | None = None):
        self.cfg = cfg or ReplayConfig()
        self._phi: list[np.ndarray] = []
        self._act: list[np.ndarray] = []
        self._next: list[np.ndarray] = []
        self._rew: list[float] = []
        self._prev: list[np.ndarray] = []  # the actions before each one (a_{t-1} first, -1 = unknown), if recorded
        self._cache: Transitions | None = None

    def __len__(self) -> int:
        return len(self._rew)

    def add(self, phi: np.ndarray, action: int | np.ndarray, next_phi: np.ndarray, reward: float,
            prev_actions: np.ndarray | None = None) -> None:
        """prev_actions: [K] int, the discrete actions taken before this one (a_{t-1} first, -1 = before the
        episode's start). Transitions added without them (e.g. a buffer saved before they were recorded) count as
        unknown (-1) once others have them."""
        if prev_actions is not None and len(self._prev) < len(self._rew):  # older ones without: unknown (-1)
            width = np.asarray(prev_actions).size
            self._prev[:0] = [np.full(width, -1, np.int64) for _ in range(len(self._rew) - len(self._prev))]
        elif prev_actions is None and self._prev:
            prev_actions = np.full(self._prev[0].size, -1, np.int64)
        self._phi.append(np.asarray(phi, np.float32).copy())
        self._act.append(np.asarray(action).copy())
        self._next.append(np.asarray(next_phi, np.float32).copy())
        self._rew.append(float(reward))
        if prev_actions is not None:
            self._prev.append(np.asarray(prev_actions, np.int64).reshape(-1).copy())
        if len(self._rew) > self.cfg.capacity:
            for lst in (self._phi, self._act, self._next, self._rew, self._prev):
                if lst:
                    del lst[0]
        self._cache = None

    def extend(self, tr: Transitions) -> None:
        for i in range(len(tr)):
            self.add(tr.phi[i], tr.actions[i], tr.next_phi[i], float(tr.reward[i]),
                     None if tr.prev_actions is None else tr.prev_actions[i])

    def as_transitions(self) -> Transitions:
        """Everything in the buffer, oldest first."""
        if self._cache is None:
            if not self._rew:
                raise ValueError("ReplayBuffer is empty")
            acts = np.stack(self._act)
            acts = acts.astype(np.int64) if acts.ndim == 1 and np.issubdtype(acts.dtype, np.integer) else acts
            if acts.ndim == 2:
                acts = acts.astype(np.float32)
            self._cache = Transitions(phi=np.stack(self._phi), actions=acts, next_phi=np.stack(self._next),
                                      reward=np.asarray(self._rew, np.float32),
                                      prev_actions=np.stack(self._prev) if self._prev else None)
        return self._cache

    def probabilities(self) -> np.ndarray:
        """[N] sampling probabilities, P(i) = (r_i + eps)^alpha / sum_j (r_j + eps)^alpha."""
        r = np.maximum(np.asarray(self._rew, np.float64), 0.0)
        p = (r + self.cfg.eps) ** self.cfg.alpha
        return p / p.sum()

    def sample(self, n: int, rng: np.random.Generator) -> Transitions:
        """n transitions drawn with replacement by priority."""
        tr = self.as_transitions()
        idx = rng.choice(len(tr), size=int(n), replace=True, p=self.probabilities())
        return Transitions(phi=tr.phi[idx], actions=tr.actions[idx], next_phi=tr.next_phi[idx], reward=tr.reward[idx],
                           prev_actions=None if tr.prev_actions is None else tr.prev_actions[idx])

    def save(self, path: str | Path) -> None:
        tr = self.as_transitions() if len(self) else None
        if tr is None:
            atomic_save_npz(path, phi=np.zeros((0, 0), np.float32), actions=np.zeros(0, np.int64),
                            next_phi=np.zeros((0, 0), np.float32), reward=np.zeros(0, np.float32))
        else:
            extra = {} if tr.prev_actions is None else {"prev_actions": tr.prev_actions}
            atomic_save_npz(path, phi=tr.phi, actions=tr.actions, next_phi=tr.next_phi, reward=tr.reward, **extra)

    @classmethod
    def load(cls, path: str | Path, cfg: ReplayConfig | None = None) -> ReplayBuffer:
        d = load_npz(path, required=("phi", "actions", "next_phi", "reward"))
        buf = cls(cfg)
        if len(d["reward"]):
            buf.extend(Transitions(phi=d["phi"], actions=d["actions"], next_phi=d["next_phi"], reward=d["reward"],
                                   prev_actions=d.get("prev_actions")))
        return buf
