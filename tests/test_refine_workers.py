"""vidimit.refine over worker processes (learn --workers): refine's play and selection episodes, spread over two
workers that each make their own env, give the refined policy of one process bit for bit, on both built-in games;
and a budget applied after branching (`BranchTrace.cut`, how the parent charges the workers' branches in episode
order) is what branching under that budget gives."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_refine_branch import HORIZON, LIMIT, STRIDE, _failing_late_expert

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.baselines import ExpertActor
from vidimit.explorer import make_env, render_rgb
from vidimit.frames import FrameStacker
from vidimit.parallel import Engine
from vidimit.policy import PolicyConfig, train_policy
from vidimit.refine import EnvMaker, RefineConfig, branch_labels, branch_trace, refine_policy


def _expert_play(env_id: str, seed: int, steps: int = 150) -> tuple[np.ndarray, np.ndarray]:
    """The scripted expert's 80x80 frames and true actions, played in-process."""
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


def tiny_clone(env_id: str, n: int) -> tuple[object, list[np.ndarray], list[np.ndarray]]:
    """(a tiny clone of 2 short expert episodes, their frames, their actions): it fails often (Catcher: it loses
    lives, a band refine finds)."""
    torch.set_num_threads(1)
    data = [_expert_play(env_id, s) for s in (50, 51)]
    frames, actions = [f for f, _ in data], [a for _, a in data]
    pol = train_policy(frames, actions, None, n, PolicyConfig(channels=(4, 8, 8), hidden=32, epochs=2,
                                                              evals_per_epoch=1, ensemble=1), seed=0)
    return pol, frames, actions


def _state(policy) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in policy.model.state_dict().items()}


@pytest.mark.parametrize("env_id,n", [("vidimit/Flapper-v0", 2), ("vidimit/Catcher-v0", 3)])
def test_refine_on_two_workers_is_refine_in_one_process(env_id, n):
    pol, frames, actions = tiny_clone(env_id, n)
    cfg = RefineConfig(env_steps=4_000, rounds=2, play_episodes=3, select_episodes=3, max_episode_steps=150,
                       epochs=1.0, extend_to=1.0)
    here = refine_policy(pol, make_env(env_id), frames, actions, None, cfg, seed=1, progress=False)
    spread = refine_policy(pol, make_env(env_id), frames, actions, None, cfg, seed=1, progress=False,
                           engine=Engine(workers=2), env_maker=EnvMaker(env_id))
    assert here.played_in == "in process" and spread.played_in == "2 worker processes"
    assert spread.rounds == here.rounds and spread.env_steps == here.env_steps
    assert spread.best_round == here.best_round and spread.band == here.band
    for a, b in zip(here.candidates, spread.candidates, strict=True):
        sa, sb = _state(a), _state(b)
        assert all(np.array_equal(sa[k], sb[k]) for k in sa)
    # what it compared: rounds that played, failed and were branched (in the workers' env copies)
    assert len(here.rounds) >= 2
    assert sum(r["branch_failures"] for r in here.rounds[1:]) > 0
    assert sum(r["branch_tries"] for r in here.rounds[1:]) > 0
    # with no env recipe refine cannot spread its episodes, and plays them here
    assert refine_policy(pol, make_env(env_id), frames, actions, None, dataclasses.replace(cfg, rounds=0), seed=1,
                         progress=False, engine=Engine(workers=2)).played_in == "in process"


@pytest.mark.parametrize("env_id", ["vidimit/Flapper-v0", "vidimit/Catcher-v0"])
@pytest.mark.parametrize("copies", [True, False])
def test_a_branch_trace_cut_at_any_budget_is_branching_under_that_budget(env_id, copies):
    env, pol, ep = _failing_late_expert(env_id)
    if not copies:  # every try replays the episode from its seed (an env that cannot be copied)
        ep = dataclasses.replace(ep, snapshots=())
    full = branch_trace(pol, env, ep, LIMIT, HORIZON, STRIDE, None, span="all")
    assert full.labels and full.counts["tries"] > 2  # a failure with several tries and labels to cut between
    for budget in sorted({0, 1, *range(0, full.spent + 2, max(1, full.spent // 40)), full.spent - 1, full.spent}):
        direct = branch_labels(pol, env, ep, LIMIT, HORIZON, STRIDE, budget, span="all")
        assert full.cut(budget) == direct, budget
        assert direct[1] <= budget
        # a trace made with a larger budget cuts to the same thing (what a worker makes: an upper bound)
        assert branch_trace(pol, env, ep, LIMIT, HORIZON, STRIDE, budget + 57, span="all").cut(budget) == direct
    assert full.cut(full.spent) == (full.labels, full.spent, full.counts)
