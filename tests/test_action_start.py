"""A `Discrete` action space that does not start at 0 (gymnasium's `Discrete(n, start=s)`), on two games.

vidimit's actions are indices 0..n-1 everywhere (inferred/, truth/, the policy, evaluate's counts); the env
gets `start + index` through `vidimit.envs.ActionIndex`. Each game is compared with the built-in game it
shifts, on the same seeds: the same episodes must come out, action for action.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import shifted_actions as S  # noqa: N812
from test_evaluate import constant_policy

from vidimit.baselines import evaluate_expert
from vidimit.envs import CATCHER_ID, FLAPPER_ID, ActionIndex, action_start, make_env
from vidimit.evaluate import evaluate
from vidimit.record import RecordConfig, record

TESTS = Path(__file__).resolve().parent
# (shifted id, built-in id, the env's action for index 0, index -> built-in action)
GAMES = {"flapper": (S.FLAPPER_ID, FLAPPER_ID, 1, {0: 0, 1: 1}),
         "catcher": (S.CATCHER_ID, CATCHER_ID, -1, {0: 2, 1: 0, 2: 1})}


@pytest.fixture(autouse=True)
def _workers_import_the_games(monkeypatch):
    """Rollout workers are fresh processes: they find `shifted_actions` as a user's module, on PYTHONPATH."""
    monkeypatch.setenv("PYTHONPATH", f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")


@pytest.mark.parametrize("game", GAMES)
def test_make_env_gives_indices_from_zero(game):
    shifted, _, start, to_builtin = GAMES[game]
    raw = gym.make(shifted)
    unshifted = next(i for i in range(len(to_builtin)) if not raw.action_space.contains(np.int64(i)))
    with pytest.raises(ValueError, match="must be one of"):  # an index given as it is fails in the env
        raw.reset(seed=0)
        raw.step(unshifted)
    raw.close()
    env = make_env(shifted)
    try:
        assert isinstance(env, ActionIndex) and action_start(env) == start
        assert env.action_space == gym.spaces.Discrete(len(to_builtin))
        env.reset(seed=0)
        for i in range(len(to_builtin)):  # every index reaches the env as one of its own actions
            env.step(i)
    finally:
        env.close()
    plain = make_env(FLAPPER_ID)
    assert not isinstance(plain, ActionIndex) and action_start(plain) == 0
    plain.close()


@pytest.mark.parametrize("game", GAMES)
def test_record_writes_indices_and_the_rendered_frames(tmp_path, game):
    shifted, builtin, start, to_builtin = GAMES[game]
    cfg = {"episodes": 1, "seed": 3, "max_steps": 80}
    m = record(tmp_path / "shifted", RecordConfig(env_id=shifted, **cfg), progress=False)
    ref = record(tmp_path / "builtin", RecordConfig(env_id=builtin, **cfg), progress=False)
    assert m["action_start"] == start and ref["action_start"] == 0
    # the video is the frame render() shows, whatever the env observes (the shifted Flapper observes 2 numbers)
    assert m["size"] == ref["size"] and m["episodes"][0]["n_frames"] == ref["episodes"][0]["n_frames"] == 81
    a = np.load(tmp_path / "shifted" / m["episodes"][0]["truth"])
    b = np.load(tmp_path / "builtin" / ref["episodes"][0]["truth"])
    assert set(np.unique(a["actions"])) <= set(to_builtin)
    assert [to_builtin[int(i)] for i in a["actions"]] == b["actions"].tolist()
    np.testing.assert_array_equal(a["pos_px"], b["pos_px"])
    assert len(set(b["actions"].tolist())) > 1  # the expert used more than one action: the mapping was tested
    assert json.loads((tmp_path / "shifted" / "manifest.json").read_text())["action_start"] == start


@pytest.mark.parametrize("game", GAMES)
def test_evaluate_plays_indices_like_the_builtin_game(game):
    shifted, builtin, _, to_builtin = GAMES[game]
    # the scripted expert answers in the env's own actions; evaluate counts them as indices
    e_s = evaluate_expert(shifted, episodes=2, seed=0, max_steps=150, progress=False)
    e_b = evaluate_expert(builtin, episodes=2, seed=0, max_steps=150, progress=False)
    assert e_s.returns.tolist() == e_b.returns.tolist() and e_s.lengths.tolist() == e_b.lengths.tolist()
    assert [e_s.action_counts[i] for i in sorted(to_builtin, key=to_builtin.get)] == e_b.action_counts.tolist()
    # a policy's index 0 is the env's first action, here the same as the built-in game's action to_builtin[0]
    n = len(to_builtin)
    p_s = evaluate(constant_policy(0, n), shifted, {}, episodes=2, seed=0, max_steps=150, progress=False)
    p_b = evaluate(constant_policy(to_builtin[0], n), builtin, {}, episodes=2, seed=0, max_steps=150,
                   progress=False)
    assert p_s.returns.tolist() == p_b.returns.tolist() and p_s.lengths.tolist() == p_b.lengths.tolist()
    assert p_s.action_counts[0] == p_s.lengths.sum()


def test_evaluate_table_names_the_env_actions():
    from vidimit.evaluate import format_result

    res = evaluate(constant_policy(0, 3), S.CATCHER_ID, {}, episodes=1, seed=0, max_steps=20, progress=False)
    assert res.extra["action_start"] == -1 and res.action_rates == [1.0, 0.0, 0.0]
    row = next(ln for ln in format_result(res).splitlines() if ln.startswith("action rates"))
    assert row.split(None, 2)[2] == "-1: 1.000, 0: 0.000, 1: 0.000", row
