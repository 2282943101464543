"""Dynamics with an action history and sequence decoding (issue 11, item 4), on two games: Catcher's controls lag
one step, Flapper's do not. Known answers: state trajectories from the real envs (phi from the true positions)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _lag import NAMES, expert_policy, explorer_transitions, play

from vidimit.dynamics import DynamicsConfig, choose_history, load_dynamics, save_dynamics, select_history
from vidimit.inference import (
    InferenceConfig,
    agreement,
    decode,
    indistinguishable,
    infer_actions,
    infer_all,
    merged_line,
)
from vidimit.replay import ReplayBuffer
from vidimit.types import Phi

torch.set_num_threads(1)
N_ACTIONS = {"catcher": 3, "flapper": 2}


def test_decode_without_history_is_the_per_step_argmin():
    rng = np.random.default_rng(0)
    costs = rng.random((200, 3))
    actions, margin = decode(costs, 3, 0)
    np.testing.assert_array_equal(actions, costs.argmin(axis=1))
    srt = np.sort(costs, axis=1)
    np.testing.assert_allclose(margin, srt[:, 1] - srt[:, 0], atol=1e-6)


class _DelayedKicks:
    """A known answer with pure input lag: phi' = phi + kick(a_{t-1}); the current action does nothing yet."""

    n_actions, history = 3, 1
    kick = np.array([0.0, 2.0, -2.0], np.float32)

    def predict_windows(self, phi: np.ndarray) -> np.ndarray:
        W = self.n_actions ** 2
        prev = np.arange(W) // self.n_actions  # the window's older action, a_{t-1}
        out = np.repeat(phi[:, None, :], W, axis=1).copy()
        out[:, :, 0] += self.kick[prev]
        return out


def test_viterbi_decodes_a_pure_one_step_delay():
    rng = np.random.default_rng(1)
    acts = rng.integers(0, 3, 300)
    x = np.concatenate([[0.0, 0.0], np.cumsum(_DelayedKicks.kick[acts[:-1]])]).astype(np.float32)  # x[t+1]
    phi = Phi(values=x[:, None], filled=np.zeros(len(x), bool), names=("x",))
    inf = infer_actions(phi, _DelayedKicks(), skip_first=False)
    # every action but the last shows in the step after it: all of those are recovered, with a clear margin
    np.testing.assert_array_equal(inf.actions[:-1], acts[:-1])
    assert inf.confidence[:-1].min() >= 1.9
    assert inf.confidence[-1] == 0.0  # the last action never showed: a tie, not a guess dressed up as sure


def test_choose_history_keeps_the_shortest_that_no_longer_one_beats_clearly():
    assert choose_history({0: 0.345, 1: 0.056, 2: 0.035}, 1.0) == 1  # Catcher-like: the lag is one step
    assert choose_history({0: 0.040, 1: 0.049, 2: 0.028}, 1.0) == 0  # Flapper-like: fit noise, no lag
    assert choose_history({0: 0.9, 1: 0.5, 2: 0.05}, 1.0) == 2


@pytest.fixture(scope="module", params=["catcher", "flapper"])
def fitted(request):
    """f fitted by select_history on random play with an extra action that copies NOOP (an unused button)."""
    game = request.param
    tr = explorer_transitions(game, 16, 250, seed=0, duplicate=True)
    dyn, choice = select_history(tr, DynamicsConfig(steps=2500), seed=0, names=NAMES,
                                 n_actions=N_ACTIONS[game] + 1)
    return game, dyn, choice


def test_history_is_chosen_from_the_explorers_data(fitted):
    game, dyn, choice = fitted
    assert choice.history == {"catcher": 1, "flapper": 0}[game]
    assert dyn.history == choice.history and set(choice.val_std_rmse) == {0, 1, 2}
    if game == "catcher":  # without the previous action f cannot know the press's lagging half
        assert choice.val_std_rmse[0] > 3 * choice.val_std_rmse[1]
    assert "previous action" in choice.line()


def test_expert_actions_decoded_through_lag_and_the_duplicate_merged(fitted):
    game, dyn, choice = fitted
    n = N_ACTIONS[game]
    phis, truths = [], []
    for seed in (100, 101):
        phi, acts = play(game, expert_policy(game), seed, 1000)
        phis.append(phi)
        truths.append(acts)
    inferred, groups = infer_all(phis, dyn)
    assert groups == [(0, n)]  # NOOP and its copy: f cannot tell them apart anywhere
    assert "merged" in merged_line(groups) and merged_line([]) == ""
    for inf, acts in zip(inferred, truths, strict=True):
        assert not (inf.actions == n).any()  # the copy is never inferred, so never guessed
        assert agreement(inf, acts, inf.valid) >= 0.99
    if game == "catcher":  # the paper's per-step argmin through f(phi, a) (the H = 0 candidate) is measurably worse
        flat = infer_actions(phis[0], choice.models[0]).actions
        flat[flat == n] = 0  # (its duplicate is NOOP)
        assert agreement(flat, truths[0]) < agreement(inferred[0], truths[0]) - 0.01


def test_dynamics_with_history_round_trips(fitted, tmp_path):
    _, dyn, _ = fitted
    save_dynamics(tmp_path / "f.pt", dyn)
    back = load_dynamics(tmp_path / "f.pt", names=NAMES)
    assert back.history == dyn.history
    phi = np.random.default_rng(0).normal(50, 10, (20, 4)).astype(np.float32)
    np.testing.assert_allclose(back.predict_windows(phi), dyn.predict_windows(phi), atol=1e-5)


def test_indistinguishable_needs_the_gap_at_nearly_every_step():
    rng = np.random.default_rng(0)
    P = rng.normal(0, 5, (1000, 3, 2))
    P[:, 2] = P[:, 0] + rng.normal(0, 0.05, (1000, 2))  # 2 copies 0 (typical gaps between real actions: ~10)
    assert indistinguishable([P], 3, 0) == [(0, 2)]
    assert indistinguishable([P * 100], 3, 0) == [(0, 2)]  # relative: the same at another pixel scale
    P[:100, 2] += 3.0  # ... except at 10% of the steps (e.g. near a wall): then they can be told apart
    assert indistinguishable([P], 3, 0) == []
    assert indistinguishable([P], 3, 0, InferenceConfig(merge_quantile=0.8)) == [(0, 2)]


def test_replay_keeps_previous_actions(tmp_path):
    buf = ReplayBuffer()
    for t in range(5):
        buf.add(np.full(4, t, np.float32), t % 3, np.full(4, t + 1, np.float32), 1.0,
                prev_actions=np.array([(t - 1) % 3 if t else -1, -1]))
    buf.add(np.zeros(4, np.float32), 0, np.zeros(4, np.float32), 1.0)  # one without: unknown history
    assert buf.as_transitions().prev_actions[-1].tolist() == [-1, -1]
    old = ReplayBuffer()  # a buffer from before histories were recorded, then one with
    old.add(np.zeros(4, np.float32), 0, np.zeros(4, np.float32), 1.0)
    old.add(np.zeros(4, np.float32), 1, np.zeros(4, np.float32), 1.0, prev_actions=np.array([0, -1]))
    assert old.as_transitions().prev_actions.tolist() == [[-1, -1], [0, -1]]
    buf.save(tmp_path / "r.npz")
    back = ReplayBuffer.load(tmp_path / "r.npz").as_transitions()
    assert back.prev_actions is not None and back.prev_actions.shape == (6, 2)
    assert back.prev_actions[3].tolist() == [2, -1] and back.prev_actions[0, 0] == -1


def test_pinned_at_a_wall_the_decoder_prefers_the_common_action(fitted):
    """At a wall, NOOP, a press into it and a press the next one cancels all leave the paddle still: phi cannot
    tell them apart there, and the action prior of the first pass (the expert mostly waits) settles the tie."""
    game, dyn, _ = fitted
    if game != "catcher":
        pytest.skip("the wall is Catcher's")
    from vidimit.envs import catcher as C  # noqa: N812

    def hug_left_wall(info, rng):  # run to the left wall and wait there (as the expert would), come back now and then
        t, settled = info["step"], info["paddle_x"] + info["pending_dx"]
        if t % 100 < 70:
            return 2 if settled > 0 else 0
        return 1 if settled < 60 else 0

    phi, acts = play(game, hug_left_wall, 5, 600)
    at_wall = phi.values[:-1, 0] == (C.PADDLE_W - 1) / 2
    assert at_wall.mean() > 0.3
    inferred, _ = infer_all([phi], dyn)
    assert agreement(inferred[0], acts, inferred[0].valid) >= 0.97
    no_prior, _ = infer_all([phi], dyn, InferenceConfig(prior_weight=0.0))
    assert agreement(inferred[0], acts) >= agreement(no_prior[0], acts)


def test_choose_history_sees_a_delay_in_what_the_actions_explain():
    # (each: select_history on a tiny learn's replay) CartPole, template detector: the error drops far less than 2x ...
    errs = {0: 0.440, 1: 0.362, 2: 0.419}
    assert choose_history(errs, 1.0) == 0
    # ... while the actions explain nothing of the motion without the previous one and 0.08 with it
    assert choose_history(errs, 1.0, no_action=0.443) == 1
    # Flapper: the actions explain as much with the previous one as without it
    assert choose_history({0: 0.436, 1: 0.448, 2: 0.437}, 1.0, no_action=0.646) == 0
    # Catcher: both measures say 1
    assert choose_history({0: 0.329, 1: 0.028, 2: 0.050}, 1.0, no_action=0.598) == 1


def test_a_delay_small_beside_pixel_rounding_is_found_on_cartpole():
    import cartpole_user as C  # noqa: N812

    tr = explorer_transitions(C.ENV_ID, 60, 250, seed=0, pixels=True)
    dyn, choice = select_history(tr, DynamicsConfig(steps=2500), seed=0, names=NAMES, n_actions=2)
    assert choice.history == 1 and choice.no_action_std_rmse is not None, choice.line()
    assert choose_history(choice.val_std_rmse, 1.0) == 0  # what the error's ratio alone would have kept
    assert "no action:" in choice.line()
    # the expert's pushes decoded as a sequence through the chosen f, against the per-step argmin through H = 0
    phi, acts = play(C.ENV_ID, lambda info, rng: C.balance(info["state"]), 100, 300, pixels=True)
    seq = agreement(infer_actions(phi, dyn).actions, acts)
    flat = agreement(infer_actions(phi, choice.models[0]).actions, acts)
    assert seq >= flat + 0.1, (seq, flat)
