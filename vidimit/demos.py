"""Expert STATE trajectories (no actions): the input of `vidimit learn DEMOS.npz` (paper 2.2, 3.1, 3.2).

File format (`.npz`, no pickles; `DEMOS_FORMAT` = 1):

| array             | shape / dtype           | meaning                                                              |
|-------------------|-------------------------|----------------------------------------------------------------------|
| `states`          | [sum(T_i + 1), S] f32   | every episode's states s_0..s_T, episodes one after another          |
| `episode_lengths` | [E] int64               | states per episode (T_i + 1); alternatively `episode_starts` [E]     |
| `phi_slice`       | [D] int64             | the state columns that are phi (the part of the state the action moves) |
| `phi_names`       | [D] str                 | their names, e.g. ("x", "y"); a dynamics checkpoint stores them too  |
| `state_names`     | [S] str (optional)      | for plots and messages                                               |
| `env_id`          | [] str                  | the gymnasium id of the demos (the explorer and evaluation use it)   |
| `env_kwargs`      | [] str (JSON)           | its arguments, e.g. {"n_obstacles": 2}                               |
| `actions`         | [sum(T_i), A] f32 (opt.) | TRUE actions; read ONLY by the behaviour-cloning baseline and tests  |
| `rewards`         | [sum(T_i)] f32 (opt.)   | true rewards, for the table; never used to learn                     |
| `format`          | [] int64                | `DEMOS_FORMAT`                                                       |

Timing as in vidimit.types: action t moves state t to state t+1, so an episode of T actions has T+1 states.
A phi that is not a column slice (an angle from cos/sin, say) is stored as extra state columns: the state is
whatever the policy sees, and phi is always a slice of it, so the same definition holds online in the env.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.errors import InputError
from vidimit.runs import atomic_save_npz, load_npz

DEMOS_FORMAT = 1


@dataclass(frozen=True)
class StateDemos:
    """Expert state trajectories of one env.

    states:    per episode [T_i + 1, S] float32
    phi_slice: [D] int64 columns of the state that are phi; phi_names: their D names
    actions:   per episode [T_i, A] float32 true actions, or None (learning never reads them)
    rewards:   per episode [T_i] float32 true rewards, or None
    """

    states: list[np.ndarray]
    phi_slice: np.ndarray
    phi_names: tuple[str, ...]
    env_id: str = ""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    state_names: tuple[str, ...] = ()
    actions: list[np.ndarray] | None = None
    rewards: list[np.ndarray] | None = None
    source: str = ""

    def __post_init__(self) -> None:
        where = self.source or "StateDemos"
        if not self.states:
            raise InputError(f"{where}: no episodes")
        S = self.states[0].shape[1] if self.states[0].ndim == 2 else -1
        for i, s in enumerate(self.states):
            if s.ndim != 2 or s.shape[1] != S:
                raise InputError(f"{where}: episode {i} has states of shape {s.shape}, expected [T+1, {S}]")
            if len(s) < 2:
                raise InputError(f"{where}: episode {i} has {len(s)} state(s); an episode needs at least 2")
            if not np.all(np.isfinite(s)):
                raise InputError(f"{where}: episode {i} has non-finite states")
        sl = np.asarray(self.phi_slice)
        if sl.ndim != 1 or len(sl) == 0 or not np.issubdtype(sl.dtype, np.integer):
            raise InputError(f"{where}: phi_slice must be a non-empty [D] integer array, got {sl.shape} {sl.dtype}")
        if sl.min() < 0 or sl.max() >= S:
            raise InputError(f"{where}: phi_slice {sl.tolist()} is outside the {S} state columns")
        if len(self.phi_names) != len(sl):
            raise InputError(f"{where}: {len(self.phi_names)} phi_names for a phi_slice of {len(sl)} columns")
        if self.state_names and len(self.state_names) != S:
            raise InputError(f"{where}: {len(self.state_names)} state_names for {S} state columns")
        if self.actions is not None:
            if len(self.actions) != len(self.states):
                raise InputError(f"{where}: actions for {len(self.actions)} episodes, states for {len(self.states)}")
            for i, (a, s) in enumerate(zip(self.actions, self.states, strict=True)):
                if a.ndim != 2 or len(a) != len(s) - 1:
                    raise InputError(f"{where}: episode {i}: actions {a.shape} for {len(s)} states (need [T, A])")

    @property
    def state_dim(self) -> int:
        return int(self.states[0].shape[1])

    @property
    def n_steps(self) -> int:
        return sum(len(s) - 1 for s in self.states)

    def phis(self) -> list[np.ndarray]:
        """Per episode [T_i + 1, D] phi = states[:, phi_slice]."""
        return [s[:, self.phi_slice] for s in self.states]

    def subset(self, idx: Sequence[int]) -> StateDemos:
        pick = [int(i) for i in idx]
        return StateDemos(
            states=[self.states[i] for i in pick], phi_slice=self.phi_slice, phi_names=self.phi_names,
            env_id=self.env_id, env_kwargs=dict(self.env_kwargs), state_names=self.state_names,
            actions=None if self.actions is None else [self.actions[i] for i in pick],
            rewards=None if self.rewards is None else [self.rewards[i] for i in pick], source=self.source)

    def without_actions(self) -> StateDemos:
        """What learning gets: the true actions and rewards dropped, so no code path can peek at them."""
        return StateDemos(states=self.states, phi_slice=self.phi_slice, phi_names=self.phi_names,
                          env_id=self.env_id, env_kwargs=dict(self.env_kwargs), state_names=self.state_names,
                          source=self.source)


def save_demos(path: str | Path, demos: StateDemos) -> None:
    """Write `demos` in the format above (atomically)."""
    arrays: dict[str, np.ndarray] = {
        "states": np.concatenate(demos.states).astype(np.float32),
        "episode_lengths": np.array([len(s) for s in demos.states], np.int64),
        "phi_slice": np.asarray(demos.phi_slice, np.int64),
        "phi_names": np.array(demos.phi_names, dtype=str),
        "env_id": np.array(demos.env_id),
        "env_kwargs": np.array(json.dumps(demos.env_kwargs, sort_keys=True)),
        "format": np.array(DEMOS_FORMAT, np.int64),
    }
    if demos.state_names:
        arrays["state_names"] = np.array(demos.state_names, dtype=str)
    if demos.actions is not None:
        arrays["actions"] = np.concatenate(demos.actions).astype(np.float32)
    if demos.rewards is not None:
        arrays["rewards"] = np.concatenate(demos.rewards).astype(np.float32)
    atomic_save_npz(path, **arrays)


def load_demos(path: str | Path, with_actions: bool = False) -> StateDemos:
    """Read a demos file; InputError (one line) for a missing phi declaration, inconsistent lengths or sizes.

    with_actions: keep the true actions (the behaviour-cloning baseline and tests only).
    """
    p = Path(path)
    d = load_npz(p, required=("states",))
    where = str(p)
    if "phi_slice" not in d or "phi_names" not in d:
        raise InputError(f"{where}: no phi declared; add 'phi_slice' (state columns) and 'phi_names' arrays "
                         "(see vidimit/demos.py for the format)")
    if int(d.get("format", np.array(DEMOS_FORMAT))) != DEMOS_FORMAT:
        raise InputError(f"{where}: demos format {int(d['format'])}, this vidimit reads format {DEMOS_FORMAT}")
    states = np.asarray(d["states"], np.float32)
    if states.ndim != 2:
        raise InputError(f"{where}: 'states' must be [sum(T_i+1), S], got shape {states.shape}")
    if "episode_lengths" in d:
        lengths = np.asarray(d["episode_lengths"], np.int64)
    elif "episode_starts" in d:
        starts = np.asarray(d["episode_starts"], np.int64)
        if len(starts) == 0 or starts[0] != 0 or np.any(np.diff(starts) <= 0) or starts[-1] >= len(states):
            raise InputError(f"{where}: 'episode_starts' must start at 0, increase, and stay below {len(states)}")
        lengths = np.diff(np.append(starts, len(states)))
    else:
        raise InputError(f"{where}: needs 'episode_lengths' or 'episode_starts' to split 'states' into episodes")
    if lengths.ndim != 1 or np.any(lengths < 2) or int(lengths.sum()) != len(states):
        raise InputError(f"{where}: episode lengths sum to {int(lengths.sum())} (each must be >= 2), "
                         f"but 'states' has {len(states)} rows")
    cuts = np.cumsum(lengths)[:-1]
    ep_states = np.split(states, cuts)
    actions = rewards = None
    if with_actions and "actions" in d:
        acts = np.asarray(d["actions"], np.float32)
        acts = acts[:, None] if acts.ndim == 1 else acts
        if len(acts) != int((lengths - 1).sum()):
            raise InputError(f"{where}: {len(acts)} actions for {int((lengths - 1).sum())} steps")
        actions = np.split(acts, np.cumsum(lengths - 1)[:-1])
        if "rewards" in d:
            rewards = np.split(np.asarray(d["rewards"], np.float32), np.cumsum(lengths - 1)[:-1])
    try:
        env_kwargs = json.loads(str(d["env_kwargs"])) if "env_kwargs" in d else {}
    except json.JSONDecodeError as e:
        raise InputError(f"{where}: 'env_kwargs' is not JSON ({e})") from None
    return StateDemos(
        states=ep_states, phi_slice=np.asarray(d["phi_slice"]),
        phi_names=tuple(str(n) for n in np.atleast_1d(d["phi_names"])),
        env_id=str(d["env_id"]) if "env_id" in d else "", env_kwargs=env_kwargs,
        state_names=tuple(str(n) for n in d["state_names"]) if "state_names" in d else (),
        actions=actions, rewards=rewards, source=where)


def load_demo_files(paths: Sequence[str | Path], with_actions: bool = False) -> StateDemos:
    """Several demos files as one; InputError when their state sizes, phi or env differ."""
    if not paths:
        raise InputError("no demos files given")
    parts = [load_demos(p, with_actions=with_actions) for p in paths]
    first = parts[0]
    for d in parts[1:]:
        if d.state_dim != first.state_dim:
            raise InputError(f"{d.source}: states have {d.state_dim} columns, {first.source} has {first.state_dim}")
        if tuple(d.phi_names) != tuple(first.phi_names) or not np.array_equal(d.phi_slice, first.phi_slice):
            raise InputError(f"{d.source}: phi {d.phi_names} at {d.phi_slice.tolist()} differs from {first.source}'s "
                             f"{first.phi_names} at {first.phi_slice.tolist()}")
        if (d.env_id, d.env_kwargs) != (first.env_id, first.env_kwargs):
            raise InputError(f"{d.source}: env {d.env_id} {d.env_kwargs} differs from {first.source}'s "
                             f"{first.env_id} {first.env_kwargs}")
    keep_a = all(d.actions is not None for d in parts)
    keep_r = all(d.rewards is not None for d in parts)
    return StateDemos(
        states=[s for d in parts for s in d.states], phi_slice=first.phi_slice, phi_names=first.phi_names,
        env_id=first.env_id, env_kwargs=first.env_kwargs, state_names=first.state_names,
        actions=[a for d in parts for a in d.actions] if keep_a else None,  # type: ignore[union-attr]
        rewards=[r for d in parts for r in d.rewards] if keep_r else None,  # type: ignore[union-attr]
        source=",".join(d.source for d in parts))


def record_state_demos(env_id: str, env_kwargs: dict[str, Any], expert_fn, episodes: int, seed: int,
                       phi_slice: Sequence[int], phi_names: Sequence[str], max_steps: int | None = None,
                       state_names: Sequence[str] = (), progress: bool = False) -> StateDemos:
    """Run `expert_fn(env, obs) -> action` for `episodes` episodes (reset seeds seed, seed+1, ...) and keep
    the observations as states, with the true actions and rewards alongside (for the BC baseline / tests)."""
    from tqdm import tqdm

    from vidimit.envs import make_env

    make_kwargs = dict(env_kwargs)
    if max_steps is not None:
        make_kwargs["max_episode_steps"] = int(max_steps)
    env = make_env(env_id, render_mode=None, **make_kwargs)  # the one way vidimit makes envs (errors, actions)
    states, actions, rewards = [], [], []
    for ep in tqdm(range(episodes), desc=f"demos {env_id}", disable=not progress, file=None):
        obs, _ = env.reset(seed=seed + ep)
        s, a, r = [obs], [], []
        while True:
            act = np.asarray(expert_fn(env, obs), np.float32)
            obs, rew, term, trunc, _ = env.step(act)
            s.append(obs)
            a.append(act)
            r.append(rew)
            if term or trunc:
                break
        states.append(np.asarray(s, np.float32))
        actions.append(np.asarray(a, np.float32).reshape(len(a), -1))
        rewards.append(np.asarray(r, np.float32))
    env.close()
    return StateDemos(states=states, phi_slice=np.asarray(phi_slice, np.int64), phi_names=tuple(phi_names),
                      env_id=env_id, env_kwargs=dict(env_kwargs), state_names=tuple(state_names),
                      actions=actions, rewards=rewards, source=f"{env_id} expert")


def record_demos_file(out: str | Path, env_id: str, env_kwargs: dict[str, Any] | None = None, episodes: int = 100,
                      seed: int = 0, max_steps: int | None = None, force: bool = False,
                      progress: bool = True) -> StateDemos:
    """`vidimit record --demos`: the env's state-demo expert for `episodes` episodes -> one demos file at `out`.

    The env's declared phi (vidimit.envs.experts.STATE_EXPERTS) goes into the file; the true actions and rewards
    are kept too (for the BC baseline; `vidimit learn` never reads them). An existing file is replaced only with
    `force`, and atomically, so a failed or interrupted recording leaves the old file as it was.
    """
    from vidimit.envs import make_env, resolve_env_id
    from vidimit.envs.experts import get_state_expert

    out = Path(out)
    if out.suffix != ".npz":
        raise InputError(f"{out}: a demos file is written as .npz (give --out NAME.npz)")
    if out.exists() and not force:
        raise InputError(f"{out} exists; pass --force to replace it")
    if not out.parent.exists():
        raise InputError(f"{out.parent}: no such folder for the demos file")
    if episodes < 1:
        raise InputError(f"--episodes must be >= 1, got {episodes}")
    if max_steps is not None and max_steps < 1:
        raise InputError(f"--max-steps must be >= 1, got {max_steps}")
    env_id = resolve_env_id(env_id)
    expert = get_state_expert(env_id)
    make_env(env_id, render_mode=None, **dict(env_kwargs or {})).close()  # a bad id / kwargs: one line, now
    demos = record_state_demos(env_id, dict(env_kwargs or {}), expert.act, episodes, seed, expert.phi_slice,
                               expert.phi_names, max_steps=max_steps or expert.max_steps, progress=progress)
    save_demos(out, demos)
    return demos
