"""The scripted expert's frames and true actions played in-process, and a tiny clone trained on them: the small
policy refine's tests start from, on any built-in game."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.baselines import ExpertActor
from vidimit.explorer import make_env, render_rgb
from vidimit.frames import FrameStacker
from vidimit.policy import PolicyConfig, TrainedPolicy, train_policy

TINY_POLICY = PolicyConfig(channels=(4, 8, 8), hidden=32, epochs=2, evals_per_epoch=1, ensemble=1)


def expert_play(env_id: str, seed: int, steps: int = 150) -> tuple[np.ndarray, np.ndarray]:
    """The scripted expert's 80x80 frames [T+1] and true actions [T] of one episode (at most `steps`)."""
    env = make_env(env_id)
    actor = ExpertActor(env_id, env)
    obs, info = env.reset(seed=seed)
    actor.reset()
    st = FrameStacker()
    frames, actions = [st.reset(render_rgb(env, env_id))[-1]], []
    for _ in range(steps):
        a = int(actor.act(None, obs, info))
        obs, _, term, trunc, info = env.step(a)
        actions.append(a)
        frames.append(st.push(render_rgb(env, env_id))[-1])
        if term or trunc:
            break
    env.close()
    return np.stack(frames), np.asarray(actions, np.int64)


def tiny_clone(env_id: str, n: int) -> tuple[TrainedPolicy, list[np.ndarray], list[np.ndarray]]:
    """(a tiny clone of 2 short expert episodes, seeds 50 and 51, their frames, their actions): it fails often
    (Catcher: it loses lives, a band refine finds)."""
    torch.set_num_threads(1)
    data = [expert_play(env_id, s) for s in (50, 51)]
    frames, actions = [f for f, _ in data], [a for _, a in data]
    return train_policy(frames, actions, None, n, TINY_POLICY, seed=0), frames, actions


def weights(policy: TrainedPolicy) -> dict[str, np.ndarray]:
    """A policy's network weights as arrays (two policies are the same net when these are equal)."""
    return {k: v.detach().numpy().copy() for k, v in policy.model.state_dict().items()}


@contextmanager
def registered_only_here(env_id: str, name: str) -> Iterator[str]:
    """`env_id`'s env under a second id, `name`, registered in this process only (as a script does under its
    `__main__` guard): a spawned worker does not know it. Unregistered after."""
    import gymnasium

    spec = gymnasium.spec(env_id)
    gymnasium.register(name, entry_point=spec.entry_point, max_episode_steps=spec.max_episode_steps)
    try:
        yield name
    finally:
        gymnasium.registry.pop(name)
