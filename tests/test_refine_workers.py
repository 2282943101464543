"""vidimit.refine over worker processes (learn --workers): refine's play and selection episodes, spread over two
workers that each make their own env, give the refined policy of one process bit for bit, on both built-in games;
and a budget applied after branching (`BranchTrace.cut`, how the parent charges the workers' branches in episode
order) is what branching under that budget gives."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _expert_play import registered_only_here, tiny_clone, weights
from test_refine_branch import HORIZON, LIMIT, STRIDE, _failing_late_expert

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.explorer import make_env
from vidimit.parallel import Engine
from vidimit.refine import EnvMaker, RefineConfig, branch_labels, branch_trace, refine_policy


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
        sa, sb = weights(a), weights(b)
        assert all(np.array_equal(sa[k], sb[k]) for k in sa)
    # what it compared: rounds that played, failed and were branched (in the workers' env copies)
    assert len(here.rounds) >= 2
    assert sum(r["branch_failures"] for r in here.rounds[1:]) > 0
    assert sum(r["branch_tries"] for r in here.rounds[1:]) > 0
    # with no env recipe refine cannot spread its episodes, and plays them here
    assert refine_policy(pol, make_env(env_id), frames, actions, None, dataclasses.replace(cfg, rounds=0), seed=1,
                         progress=False, engine=Engine(workers=2)).played_in == "in process"


@pytest.mark.parametrize("env_id,n", [("vidimit/Flapper-v0", 2), ("vidimit/Catcher-v0", 3)])
def test_refine_plays_here_with_one_line_when_workers_cannot_make_the_env(env_id, n):
    """An env registered only in this process is unknown to a worker: refine probes a worker before its first
    episode, says so in one line and plays every episode here, as with no workers (not a failure after the
    clone's training)."""
    pol, frames, actions = tiny_clone(env_id, n)
    cfg = RefineConfig(env_steps=1_500, rounds=1, play_episodes=2, select_episodes=2, max_episode_steps=150,
                       epochs=1.0, extend_to=1.0)
    said: list[str] = []
    with registered_only_here(env_id, f"RefineParentOnly{n}-v0") as local:
        here = refine_policy(pol, make_env(env_id), frames, actions, None, cfg, seed=1, progress=False)
        got = refine_policy(pol, make_env(local), frames, actions, None, cfg, seed=1, progress=False,
                            engine=Engine(workers=2), env_maker=EnvMaker(local), say=said.append)
    assert got.played_in == "in process" and got.env_steps == here.env_steps > 0
    assert [r["lengths"] for r in got.rounds] == [r["lengths"] for r in here.rounds]
    sa, sb = weights(here.policy), weights(got.policy)
    assert all(np.array_equal(sa[k], sb[k]) for k in sa)
    lines = [s for s in said if "play in this process" in s]
    assert len(lines) == 1 and local in lines[0], said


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
