"""vidimit.refine: what a played episode keeps, that refine never reads the env's reward, its budget, selection and
bad settings. In-process on a tiny clone of the Flapper expert (the CLI path is in tests/test_e2e_refine.py)."""

from __future__ import annotations

import numpy as np
import pytest
from _expert_play import tiny_clone, weights
from _refine_rule import kept_round, score_of
from nan_reward_env import NaNReward

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.errors import InputError
from vidimit.explorer import make_env
from vidimit.frames import STACK
from vidimit.refine import (
    Episode,
    RefineConfig,
    Signals,
    cap_play,
    cap_rng,
    confirm_seeds,
    episode_rng,
    play_episode,
    play_seeds,
    refine_policy,
    selection_seeds,
)

FLAPPER = "vidimit/Flapper-v0"
# extend_to 1: the tests of the budget mean env_steps (the budget's growth has a test of its own); confirm_episodes 0:
# the rules of the selection, each alone (the confirmation has tests of its own)
TINY = RefineConfig(env_steps=3_000, rounds=2, play_episodes=2, select_episodes=2, max_episode_steps=120,
                    epochs=1.0, explore=0.05, horizon=10, extend_to=1.0, confirm_episodes=0)



@pytest.fixture(scope="module")
def clone():
    return tiny_clone(FLAPPER, 2)


def test_kept_drops_the_steps_before_a_termination_only():
    e = Episode(seed=0, frames80=None, actions=np.zeros(50, np.int64), terminated=True)
    keep = e.kept(10)
    assert keep[:40].all() and not keep[40:].any()
    assert Episode(seed=0, frames80=None, actions=np.zeros(50, np.int64), terminated=False).kept(10).all()
    assert not Episode(seed=0, frames80=None, actions=np.zeros(5, np.int64), terminated=True).kept(10).any()


def test_play_episode_explores_at_the_asked_rate_and_ignores_reward_and_info(clone):
    policy = clone[0]
    greedy = play_episode(policy, make_env(FLAPPER), 7, 200)
    again = play_episode(policy, NaNReward(make_env(FLAPPER)), 7, 200)
    np.testing.assert_array_equal(greedy.actions, again.actions)
    np.testing.assert_array_equal(greedy.frames80, again.frames80)
    assert greedy.frames80.shape == (greedy.length + 1, 80, 80) and greedy.terminated == again.terminated
    # With explore = 0.5, about half the steps take the other action than the greedy policy's on that frame.
    e = play_episode(policy, make_env(FLAPPER), 7, 200, explore=0.5, rng=np.random.default_rng(0))
    st = np.stack([e.frames80[np.clip(np.arange(t - 3, t + 1), 0, None)] for t in range(e.length)])
    flipped = np.mean(policy.act_batch(st) != e.actions)
    assert 0.3 < flipped < 0.7, flipped


def test_refine_never_reads_the_env_reward_bit_identical(clone):
    """The issue's test: the env's reward replaced by NaN (and info emptied) -> the same refined policy, bit for bit."""
    policy, frames, actions = clone
    a = refine_policy(policy, make_env(FLAPPER), frames, actions, None, TINY, seed=1, progress=False)
    b = refine_policy(policy, NaNReward(make_env(FLAPPER)), frames, actions, None, TINY, seed=1, progress=False)
    assert a.rounds == b.rounds and a.best_round == b.best_round and a.env_steps == b.env_steps
    sa, sb = weights(a.policy), weights(b.policy)
    assert sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k]) for k in sa)
    np.testing.assert_array_equal(a.policy.bias, b.policy.bias)
    # and it did something: two rounds were trained and scored, within the budget
    assert [r["round"] for r in a.rounds] == [0, 1, 2] and 0 < a.env_steps <= TINY.env_steps


def test_refine_keeps_the_best_by_episode_length_and_reports_each_new_best(clone):
    policy, frames, actions = clone
    seen: list[tuple[int, float]] = []
    logged: dict[str, list[tuple[int, float]]] = {}
    res = refine_policy(policy, make_env(FLAPPER), frames, actions, None, TINY, seed=2, progress=False,
                        on_best=lambda p, row: seen.append((row["round"], row["mean_length"])),
                        log=lambda m, s, v: logged.setdefault(m, []).append((s, v)))
    assert seen[0][0] == 0  # the clone is the first best
    assert res.best_round == kept_round(res.rounds, TINY)  # the promotion rule, replayed on the rows it logged
    assert [k for k, _ in seen] == [r["round"] for r in res.rounds if r.get("best")]
    assert res.improved == (res.best_round > 0)
    # every candidate's per-episode lengths on the same selection seeds (for paired comparisons), their mean the score
    for r in res.rounds:
        assert len(r["lengths"]) == TINY.select_episodes and np.mean(r["lengths"]) == pytest.approx(r["mean_length"])
    # the refine curve: one point per candidate, against refine's env steps
    assert [s for s, _ in logged["refine/mean_length"]] == [r["env_steps"] for r in res.rounds]
    assert "refine_policy/loss" in logged


@pytest.mark.parametrize("z, kept", [(0.0, 1), (2.0, 2)])
def test_refine_promotes_a_candidate_only_when_it_clearly_beats_the_best(clone, monkeypatch, z, kept):
    """The loop applies promote_z: scripted selection lengths (the play and fine-tuning are real) where round 1 is
    longer on average only by luck (paired z 0.52 over the clone) and round 2, shorter on average than round 1, is
    longer than the clone on every seed (z 5.2; exact sign-flip p 1/64, under the 0.023 that z 2 stands for)."""
    import vidimit.refine as refine_mod

    policy, frames, actions = clone
    scripted = iter([[50, 90, 30, 100, 70, 40], [100, 40, 80, 100, 30, 90], [60, 95, 40, 110, 80, 50]])

    monkeypatch.setattr(refine_mod, "score_policy", lambda *args, **kwargs: score_of(next(scripted)))
    cfg = RefineConfig(**{**TINY.__dict__, "select_episodes": 6, "promote_z": z})
    res = refine_policy(policy, make_env(FLAPPER), frames, actions, None, cfg, seed=0, progress=False)
    assert [r["round"] for r in res.rounds] == [0, 1, 2]
    assert res.best_round == kept == kept_round(res.rounds, cfg)
    assert [r["round"] for r in res.rounds if r.get("best")] == ([0, 1] if z == 0 else [0, 2])


@pytest.mark.parametrize("final_z, kept", [(0.0, 0), (1.0, 2), (2.5, 0)])
def test_the_last_candidate_replaces_the_kept_one_if_it_beats_it_by_final_z(clone, monkeypatch, final_z, kept):
    """Neither round clears promote_z 2 against the clone; the last one (round 2) beats it by a paired z between 1
    and 2, so the one planned comparison at the end keeps it with final_z 1, not with 0 (off) or 2.5."""
    import vidimit.refine as refine_mod
    from vidimit.refine import paired_z

    policy, frames, actions = clone
    lengths = [[50, 90, 30, 100, 70, 40], [40, 80, 20, 90, 60, 30], [60, 85, 45, 100, 75, 45]]
    assert 1.0 < paired_z(lengths[2], lengths[0]) < 2.0
    scripted = iter(lengths)
    monkeypatch.setattr(refine_mod, "score_policy", lambda *args, **kwargs: score_of(next(scripted)))
    seen: list[int] = []
    cfg = RefineConfig(**{**TINY.__dict__, "select_episodes": 6, "final_z": final_z})
    res = refine_policy(policy, make_env(FLAPPER), frames, actions, None, cfg, seed=0, progress=False,
                        on_best=lambda p, row: seen.append(row["round"]))
    assert [r["round"] for r in res.rounds] == [0, 1, 2]
    assert res.best_round == kept == kept_round(res.rounds, cfg)
    assert seen == ([0, 2] if kept else [0]) and (res.policy is res.candidates[kept])
    assert (res.final is None) == (final_z == 0)
    if res.final is not None:
        assert res.final["promoted"] == (kept == 2) and res.final["kept_before"] == 0


@pytest.mark.parametrize("play_from", ["best", "latest"])
def test_rounds_play_and_fine_tune_the_best_or_the_newest_candidate(clone, monkeypatch, play_from):
    """Round 1 scores worse than the clone (never promoted): with play_from "best" round 2 plays and fine-tunes the
    clone again, with "latest" it plays and fine-tunes round 1's candidate (DAgger's on-policy data)."""
    import vidimit.refine as refine_mod

    policy, frames, actions = clone
    scripted = iter([[90, 100, 80, 100], [50, 40, 60, 30], [60, 50, 70, 40]])
    monkeypatch.setattr(refine_mod, "score_policy", lambda *args, **kwargs: score_of(next(scripted)))
    played, inits = [], []
    real_play, real_train = refine_mod.play_episode, refine_mod.train_policy

    def play(p, *args, **kwargs):
        played.append(p)
        return real_play(p, *args, **kwargs)

    def train(*args, **kwargs):
        inits.append(kwargs["init"])
        return real_train(*args, **kwargs)

    monkeypatch.setattr(refine_mod, "play_episode", play)
    monkeypatch.setattr(refine_mod, "train_policy", train)
    cfg = RefineConfig(**{**TINY.__dict__, "select_episodes": 4, "play_from": play_from})
    res = refine_policy(policy, make_env(FLAPPER), frames, actions, None, cfg, seed=0, progress=False)
    assert [r["round"] for r in res.rounds] == [0, 1, 2] and res.best_round == 0
    round1 = res.candidates[1]
    assert round1 is not policy
    want = policy if play_from == "best" else round1
    assert inits == [policy, want]
    half = len(played) // 2
    assert all(p is policy for p in played[:half]) and all(p is want for p in played[half:])


def test_cap_play_thins_only_the_played_samples_to_the_cap():
    rng = np.random.default_rng(0)
    valid = [rng.random(300) < 0.8, np.ones(4, bool), rng.random(200) < 0.5, np.array([False, False, False, True])]
    labels = [False, True, False, True]
    n_play = int(valid[0].sum() + valid[2].sum())
    out = cap_play(valid, labels, 100, np.random.default_rng(1))
    assert int(out[0].sum() + out[2].sum()) == 100 < n_play
    assert all((o <= v).all() for o, v in zip(out, valid, strict=True))  # never a left-out sample back in
    assert (out[1] == valid[1]).all() and (out[3] == valid[3]).all()  # the branch labels are all kept
    assert out[0].sum() > 0 and out[2].sum() > 0  # thinned across the episodes, not the first ones cut
    again = cap_play(valid, labels, 100, np.random.default_rng(1))
    assert all((a == b).all() for a, b in zip(out, again, strict=True))
    under = cap_play(valid, labels, n_play, np.random.default_rng(1))
    assert all((a == b).all() for a, b in zip(under, valid, strict=True))


def test_the_caps_stream_is_none_of_the_play_episodes_streams():
    """With branch_noise and play_share both on, the thinning and a play episode's random actions would draw the
    same numbers if they shared a stream (the cap's key was play episode 7's)."""
    for seed in (0, 3, 2**32 + 5):
        for r in (1, 4):
            cap = cap_rng(seed, r).integers(2**62, size=4)
            assert (cap_rng(seed, r).integers(2**62, size=4) == cap).all()  # a stream of its own, not a fresh draw
            for i in range(256):
                assert not (episode_rng(seed, r, i).integers(2**62, size=4) == cap).any()


@pytest.mark.parametrize("share", [0.0, 0.25])
def test_play_share_caps_the_kept_play_in_each_fine_tuning(clone, monkeypatch, share):
    """The fine-tuning sees all of the expert's samples and, with play_share > 0, at most share x as many of the
    aggregated play's (0: all of it, which grows with every round)."""
    import vidimit.refine as refine_mod

    policy, frames, actions = clone
    seen = []
    real_train = refine_mod.train_policy

    def train(fr, ac, va, *args, **kwargs):
        seen.append((int(sum(v.sum() for v in va[:len(frames)])), int(sum(v.sum() for v in va[len(frames):])),
                     len(fr) - len(frames)))
        return real_train(fr, ac, va, *args, **kwargs)

    monkeypatch.setattr(refine_mod, "train_policy", train)
    cfg = RefineConfig(**{**TINY.__dict__, "method": "self_imitation", "play_share": share})
    refine_policy(policy, make_env(FLAPPER), frames, actions, None, cfg, seed=0, progress=False)
    n_expert = sum(len(a) for a in actions)
    assert len(seen) == 2 and all(e == n_expert for e, _, _ in seen)
    assert seen[1][2] > seen[0][2]  # round 2 trains on both rounds' episodes
    if share:
        assert all(p == int(share * n_expert) for _, p, _ in seen)
    else:
        assert seen[1][1] > seen[0][1] > int(0.25 * n_expert)  # the cap above would bind in both rounds


def test_anchor_reaches_every_fine_tuning(clone, monkeypatch):
    """refine's `anchor` is each round's fine-tuning `distill` (what it does: tests/test_policy.py), and off by
    default; the policy a round starts from is the one the KL term matches."""
    import vidimit.refine as refine_mod

    policy, frames, actions = clone
    real_train = refine_mod.train_policy
    for w, cfg in ((1.0, RefineConfig(**{**TINY.__dict__, "method": "self_imitation", "anchor": 1.0})),
                   (0.0, RefineConfig(**{**TINY.__dict__, "method": "self_imitation"}))):
        seen = []

        def train(fr, ac, va, n, ft_cfg, *args, seen=seen, **kwargs):
            seen.append((ft_cfg.distill, kwargs["init"]))
            return real_train(fr, ac, va, n, ft_cfg, *args, **kwargs)

        monkeypatch.setattr(refine_mod, "train_policy", train)
        refine_policy(policy, make_env(FLAPPER), frames, actions, None, cfg, seed=0, progress=False)
        assert len(seen) == 2 and all(d == w for d, _ in seen)
        assert seen[0][1] is policy


@pytest.mark.parametrize("env_id,n", [(FLAPPER, 2), ("vidimit/Catcher-v0", 3)])
def test_anchor_at_play_spares_the_branch_labels(clone, monkeypatch, env_id, n):
    """anchor_at="play": each fine-tuning is told to spare exactly the branch labels from the KL term (what that
    does: tests/test_policy.py), on both built-in games (Catcher's labels include its lost lives); "all" (the
    default) spares nothing, as does an anchor of 0."""
    import vidimit.refine as refine_mod

    policy, frames, actions = clone if env_id == FLAPPER else tiny_clone(env_id, n)
    real_train = refine_mod.train_policy
    for at, w in (("play", 1.0), ("all", 1.0), ("play", 0.0)):
        seen = []

        def train(fr, ac, va, k, ft_cfg, *args, seen=seen, **kwargs):
            seen.append((fr, va, kwargs.get("unanchored")))
            return real_train(fr, ac, va, k, ft_cfg, *args, **kwargs)

        monkeypatch.setattr(refine_mod, "train_policy", train)
        cfg = RefineConfig(**{**TINY.__dict__, "anchor": w, "anchor_at": at})
        res = refine_policy(policy, make_env(env_id), frames, actions, None, cfg, seed=0, progress=False)
        assert len(seen) == 2
        if at == "all" or w == 0:
            assert all(free is None for _, _, free in seen)
            continue
        n_labels = 0
        for fr, va, free in seen:
            assert len(free) == len(fr) and not any(free[:len(frames)])
            label_shaped = [i >= len(frames) and len(f) == STACK and va[i].tolist() == [False] * (STACK - 1) + [True]
                            for i, f in enumerate(fr)]
            assert list(free) == label_shaped
            n_labels = sum(free)
        rounds = [row for row in res.rounds if row.get("round", 0) >= 1]
        assert n_labels == TINY.branch_weight * sum(row["branch_labels"] for row in rounds) > 0


def _scripted_refine(clone, monkeypatch, scripted, cfg: RefineConfig):
    """refine_policy at seed 3 with every score_policy call answered from `scripted` (lists of episode lengths, in
    call order). Returns the result, the calls (policy, seeds), the logged curve and the rounds on_best saw."""
    import vidimit.refine as refine_mod

    policy, frames, actions = clone
    calls: list[tuple[object, list[int]]] = []

    def fake(pol, env, seeds, *args, **kwargs):
        calls.append((pol, list(seeds)))
        return score_of(next(scripted))

    monkeypatch.setattr(refine_mod, "score_policy", fake)
    logged: dict[str, list[tuple[int, float]]] = {}
    seen: list[int] = []
    res = refine_policy(policy, make_env(FLAPPER), frames, actions, None, cfg, seed=3, progress=False,
                        on_best=lambda p, row: seen.append(row["round"]),
                        log=lambda m, s, v: logged.setdefault(m, []).append((s, v)))
    return res, calls, logged, seen


@pytest.mark.parametrize("fresh, promoted", [([90, 100, 80, 100, 95, 85], True), ([60, 95, 40, 100, 80, 50], False)])
def test_confirmation_judges_the_runner_up_on_fresh_seeds_only(clone, monkeypatch, fresh, promoted):
    """The clone drew lucky selection seeds, so promote_z 2 keeps it; the runner-up (round 2, the best-looking
    round) then plays fresh seeds beside the clone and replaces it only if it is better THERE by confirm_z."""
    import vidimit.refine as refine_mod

    scripted = iter([[100, 100, 90, 100, 100, 95], [50, 90, 30, 100, 70, 40], [95, 100, 60, 100, 90, 70],
                     fresh, [70, 90, 50, 100, 70, 60]])  # clone, round 1, round 2; then runner-up, kept, fresh
    cfg = RefineConfig(**{**TINY.__dict__, "env_steps": 6_000, "select_episodes": 6, "confirm_episodes": 6})
    res, calls, logged, seen = _scripted_refine(clone, monkeypatch, scripted, cfg)
    c = res.confirmation
    assert c is not None and c["runner_up"] == 2 and c["kept_before"] == 0 and c["episodes"] == 6
    # the two confirmation calls: the runner-up and the kept clone, on the same fresh seeds
    (pa, sa), (pb, sb) = calls[-2:]
    assert pa is res.candidates[2] and pb is res.candidates[0] and sa == sb == confirm_seeds(cfg, 3)
    used = set(selection_seeds(cfg, 3)) | {s for r in (1, 2) for s in play_seeds(cfg, 3, r)}
    assert not used & set(sa)
    assert c["promoted"] is promoted and c["z"] == pytest.approx(refine_mod.paired_z(fresh, c["kept_lengths"]))
    assert res.best_round == (2 if promoted else 0) and seen == ([0, 2] if promoted else [0])
    assert res.policy is res.candidates[res.best_round]
    assert res.env_steps <= cfg.env_steps and [s for s, _ in logged["refine/confirm_z"]] == [c["env_steps"]]


@pytest.mark.parametrize("fresh, chosen", [
    (([90, 100, 80, 100, 95, 85], [70, 90, 50, 100, 70, 60], [60, 80, 40, 90, 60, 50]), 2),  # round 2 wins
    (([50, 60, 40, 70, 50, 45], [70, 90, 50, 100, 70, 60], [95, 100, 85, 100, 90, 80]), 0),  # the clone beats round 1
    (([90, 100, 80, 100, 95, 85], [70, 90, 50, 100, 70, 60], [80, 95, 60, 100, 85, 70]), 2),  # ... not round 2
    (([50, 60, 40, 70, 50, 45], [70, 90, 50, 100, 70, 60], None), 1),  # confirm_clone off: two-way, as before
])
def test_confirmation_plays_the_clone_too_when_a_round_is_kept(clone, monkeypatch, fresh, chosen):
    """Round 1 beat the clone by promote_z on the selection seeds and round 2 is the runner-up: neither is the
    clone, so the clone plays the fresh seeds too, and replaces the one the runner-up's comparison chose if it
    beats THAT one there by confirm_z. The selection seeds' luck cannot keep a round the clone plays better than."""
    import vidimit.refine as refine_mod

    ru, kept, clone_fresh = fresh
    scripted = iter([[50, 60, 40, 70, 50, 45], [100, 100, 95, 100, 100, 98], [95, 100, 90, 100, 100, 96],
                     ru, kept] + ([clone_fresh] if clone_fresh is not None else []))
    cfg = RefineConfig(**{**TINY.__dict__, "env_steps": 6_000, "select_episodes": 6, "confirm_episodes": 6,
                          "confirm_clone": clone_fresh is not None})
    res, calls, logged, seen = _scripted_refine(clone, monkeypatch, scripted, cfg)
    c = res.confirmation
    assert c is not None and c["kept_before"] == 1 and c["runner_up"] == 2 and c["episodes"] == 6
    assert c["chosen"] == res.best_round == chosen == kept_round(res.rounds, cfg, c)
    assert res.policy is res.candidates[chosen] and seen[-1] == chosen and seen[:2] == [0, 1]
    assert ("clone" in c) == (clone_fresh is not None) and res.env_steps <= cfg.env_steps
    if clone_fresh is None:
        assert len(calls) == 5 and "refine/confirm_clone_z" not in logged
        return
    (pc, sc) = calls[-1]  # the clone, on the same fresh seeds as the other two
    assert pc is res.candidates[0] and sc == calls[-2][1] == calls[-3][1] == confirm_seeds(cfg, 3)
    k = c["clone"]
    assert k["against"] == (2 if c["promoted"] else 1) and k["promoted"] == (chosen == 0)
    assert k["z"] == pytest.approx(refine_mod.paired_z(clone_fresh, ru if c["promoted"] else kept))
    assert [s for s, _ in logged["refine/confirm_clone_z"]] == [c["env_steps"]]


def test_the_clone_sits_out_the_confirmation_when_five_triples_do_not_fit(clone, monkeypatch):
    """Room for 5 pairs but not 5 triples: the confirmation is the two-way one, not skipped."""
    import vidimit.refine as refine_mod

    policy, frames, actions = clone
    scripted = iter([[50, 60, 40, 70, 50, 45], [100, 100, 95, 100, 100, 98], [95, 100, 90, 100, 100, 96],
                     [90, 100, 80, 100, 95], [70, 90, 50, 100, 70]])
    monkeypatch.setattr(refine_mod, "score_policy", lambda *a, **k: score_of(next(scripted)))
    # the selection scores as scripted (315 + 593 + 581 = 1489 steps) and the rounds' play (at most 2 x 2 x 120 =
    # 480) leave 1680 - play >= 1200: always 5 pairs of 120-step episodes, never 5 triples (1800)
    cfg = RefineConfig(**{**TINY.__dict__, "env_steps": 1489 + 1200 + 480, "select_episodes": 6,
                          "confirm_episodes": 5})
    res = refine_policy(policy, make_env(FLAPPER), frames, actions, None, cfg, seed=3, progress=False)
    c = res.confirmation
    assert c is not None and c["episodes"] == 5 and "clone" not in c and c["kept_before"] == 1


def test_confirmation_is_skipped_when_the_budget_cannot_fit_five_pairs(clone):
    policy, frames, actions = clone
    # room for the clone's score and a round (worst case 6 x 120 steps), not for 5 pairs of 120-step episodes more
    cfg = RefineConfig(**{**TINY.__dict__, "env_steps": 820, "confirm_episodes": 20})
    res = refine_policy(policy, make_env(FLAPPER), frames, actions, None, cfg, seed=0, progress=False)
    assert len(res.rounds) > 1 and res.confirmation is None and res.env_steps <= cfg.env_steps


def test_refine_budget_is_never_exceeded_and_zero_is_off(clone):
    policy, frames, actions = clone
    small = RefineConfig(**{**TINY.__dict__, "env_steps": 2 * 120 + 1})  # room for the clone's score, not a round
    res = refine_policy(policy, make_env(FLAPPER), frames, actions, None, small, seed=0, progress=False)
    assert res.best_round == 0 and res.policy is policy and [r["round"] for r in res.rounds] == [0]
    assert res.env_steps <= small.env_steps
    off = refine_policy(policy, make_env(FLAPPER), frames, actions, None,
                        RefineConfig(**{**TINY.__dict__, "env_steps": 0}), seed=0, progress=False)
    assert off.policy is policy and off.env_steps == 0 and off.rounds == []


@pytest.mark.parametrize("failures, extend_to, rounds", [(3, 3.0, [0, 1]), (1, 3.0, [0]), (3, 1.0, [0])])
def test_the_budget_grows_only_while_the_kept_policy_fails_often(clone, monkeypatch, failures, extend_to, rounds):
    """1,000 env steps fit the clone's score (scripted: 4 x 100) but not a round after it (worst case 6 x 120).
    The clone ends `failures` of its 4 selection episodes in the env's termination: with 3 (>= extend_failures
    1/3) the budget grows to extend_to x 1,000 and round 1 runs, said once; with 1, or with extend_to 1 (off),
    refine stops at 1,000. (Later rounds judge by the play episodes instead: tests/test_refine_branch.py.)"""
    import vidimit.refine as refine_mod

    policy, frames, actions = clone
    scripted = iter([([100, 100, 100, 100], failures), ([90, 80, 100, 70], 4)])

    monkeypatch.setattr(refine_mod, "score_policy", lambda *args, **kwargs: score_of(*next(scripted)))
    said: list[str] = []
    cfg = RefineConfig(**{**TINY.__dict__, "env_steps": 1_000, "rounds": 1, "select_episodes": 4,
                          "extend_to": extend_to})
    res = refine_policy(policy, make_env(FLAPPER), frames, actions, None, cfg, seed=0, progress=False,
                        say=said.append)
    assert res.rounds[0]["env_steps"] + 6 * 120 > 1_000  # round 1 does not fit the base budget
    assert [r["round"] for r in res.rounds] == rounds and res.best_round == 0
    grew = len(rounds) == 2
    assert res.budget == (3_000 if grew else 1_000) and res.env_steps <= res.budget
    assert (res.extended is not None) == grew and len(said) == int(grew)
    if grew:
        assert res.extended["round"] == 1 and res.extended["terminated"] == failures
        assert "3 of 4 episodes" in said[0] and "3,000" in said[0]


@pytest.mark.parametrize("play_fails", [True, False])
def test_past_round_1_the_budget_follows_the_play_not_the_promoted_ones_selection(clone, monkeypatch, play_fails):
    """Round 1 runs on the grown budget (the clone failed 2 of 4 selection episodes) and is promoted with no
    failure on the selection seeds: those chose it, so they do not say how often it fails, and it has not played
    yet. Round 2 goes ahead or not by the episodes that chose nothing: the clone's 4 selection and 4 play episodes
    (the play forced to end in termination or not): 6 of 8, or 2 of 8 (under 1/3)."""
    import dataclasses

    import vidimit.refine as refine_mod

    policy, frames, actions = clone
    scripted = iter([([100, 100, 100, 100], 2), ([120, 120, 120, 120], 0), ([110, 110, 110, 110], 0)])

    real_play = refine_mod.play_episode
    monkeypatch.setattr(refine_mod, "score_policy", lambda *args, **kwargs: score_of(*next(scripted)))
    monkeypatch.setattr(refine_mod, "play_episode",
                        lambda *a, **k: dataclasses.replace(real_play(*a, **k), terminated=play_fails))
    cfg = RefineConfig(**{**TINY.__dict__, "env_steps": 1_000, "rounds": 2, "play_episodes": 4,
                          "select_episodes": 4, "extend_to": 3.0})
    res = refine_policy(policy, make_env(FLAPPER), frames, actions, None, cfg, seed=0, progress=False)
    assert res.extended is not None and res.extended["round"] == 1 and res.rounds[1].get("best")
    assert res.rounds[1]["env_steps"] + 8 * 120 <= res.budget  # round 2 fits the grown budget
    assert [r["round"] for r in res.rounds] == ([0, 1, 2] if play_fails else [0, 1])


def test_selection_seeds_are_refines_own():
    seeds = selection_seeds(RefineConfig(), 0) + selection_seeds(RefineConfig(), 2)
    assert min(seeds) >= 100_000 and len(set(seeds)) == len(seeds)


def test_selection_play_and_confirmation_seeds_never_meet():
    # at the largest settings the config accepts, and for neighbouring training seeds, no seed is used twice
    cfg = RefineConfig(select_episodes=1000, rounds=3, play_episodes=1000, confirm_episodes=5000)
    seeds = []
    for s in (0, 1):
        seeds += selection_seeds(cfg, s) + confirm_seeds(cfg, s)
        for r in range(cfg.rounds + 1):
            seeds += play_seeds(cfg, s, r)
    assert len(set(seeds)) == len(seeds)


@pytest.mark.parametrize("kw", [{"env_steps": -1}, {"method": "gail"}, {"explore": 1.0}, {"play_episodes": 0},
                                {"extend_to": 0.5}, {"extend_failures": 0.0}, {"extend_failures": 1.5},
                                {"max_episode_steps": 0}, {"confirm_episodes": -1}, {"select_episodes": 1001},
                                {"rounds": 4, "play_episodes": 801}, {"confirm_episodes": 5001},
                                {"branch_stride": 0}, {"branch_weight": 0}, {"branch_span": "first"},
                                {"play_from": "worst"}, {"final_z": -1.0}, {"play_share": -0.5},
                                {"anchor": -1.0}, {"anchor_at": "labels"},
                                {"branch_noise": 1.0}, {"branch_noise": -0.01}, {"test": "t"}])
def test_bad_refine_settings_are_input_errors(kw):
    with pytest.raises(InputError):
        RefineConfig(**kw)


def test_dagger_needs_the_model(clone):
    policy, frames, actions = clone
    with pytest.raises(ValueError, match="dynamics"):
        refine_policy(policy, make_env(FLAPPER), frames, actions, None,
                      RefineConfig(**{**TINY.__dict__, "method": "dagger"}), progress=False)


class _LaggedF:
    """A known f with one step of input lag, as Catcher's: x' = x + 3 dx(a_t) + 3 dx(a_{t-1}); -1 = no previous."""

    n_actions, history = 3, 1
    dx = np.array([0.0, 1.0, -1.0], np.float32)

    def predict_all(self, phi: np.ndarray, prev_actions: np.ndarray | None = None) -> np.ndarray:
        assert prev_actions is not None and prev_actions.shape == (len(phi), 1)
        p = prev_actions[:, 0]
        pending = np.where(p >= 0, 3 * self.dx[np.maximum(p, 0)], 0.0)
        return np.stack([phi + (3 * self.dx[a] + pending)[:, None] for a in range(3)], axis=1)


@pytest.mark.parametrize(("prev", "pred_dx", "want"), [
    ((), 3.0, 1), ((), -3.0, 2), ((), 0.0, 0),  # the episode's first step: nothing pending
    ((1,), 3.0, 0), ((1,), 6.0, 1), ((2,), -3.0, 0), ((2, 1), -6.0, 2),  # a_{t-1} first; only it counts (H = 1)
    ((1,), 0.0, 2),  # the press's second half would carry it past: the reverse press cancels it
])
def test_dagger_labels_through_lag_with_the_actions_taken_before(prev, pred_dx, want):
    """Model-based DAgger on a game with input lag (refine method "dagger", f with history 1): the label of a state
    is the action after which f, given the actions the policy took before, lands on the predictor's next phi."""
    sig = Signals(detector=None, online_phi=None, predictor=None, phi_names=("x",), dynamics=_LaggedF())
    sig.phi = np.array([10.0], np.float32)
    sig.pred_next = np.array([10.0 + pred_dx], np.float32)
    sig.filled = False
    label, margin = sig.label(prev)
    assert label == want and margin >= 2.9


def test_paired_z_and_promote_z_keep_the_best_unless_clearly_beaten():
    """The normal z (test "z", the default)."""
    from vidimit.refine import paired_z, promotes

    assert paired_z([10, 12, 14], [10, 12, 14]) == 0.0
    assert paired_z([11, 13, 15], [10, 12, 14]) == float("inf")  # +1 on every seed
    assert paired_z([12, 12, 16], [10, 12, 14]) == pytest.approx(4 / 3 / (np.std([2, 0, 2], ddof=1) / np.sqrt(3)))
    assert paired_z([9, 12, 14], [10, 12, 14]) < 0
    with pytest.raises(InputError, match="promote_z"):
        RefineConfig(promote_z=-1.0)

    best = score_of([500, 900, 300, 1000, 700, 400])
    lucky = score_of([1000, 400, 800, 1000, 300, 900])  # longer on average, by chance on some seeds (z 0.52)
    clear = score_of([700, 1000, 600, 1000, 900, 700])  # longer on every seed but one that ties (z 3.84)
    assert paired_z(lucky.lengths, best.lengths) < 2 < paired_z(clear.lengths, best.lengths)
    plain, strict = RefineConfig(promote_z=0.0, test="z"), RefineConfig(promote_z=2.0, test="z")
    assert promotes(lucky, best, plain) and not promotes(lucky, best, strict)
    assert promotes(clear, best, plain) and promotes(clear, best, strict)
    assert not promotes(best, clear, plain) and not promotes(best, clear, strict)


def test_paired_p_is_the_exact_sign_flip_tail():
    """Against an independent oracle: every one of the 2^k sign patterns of the unequal pairs, counted. Small
    differences take paired_p's histogram path, large ones its enumeration; both are checked."""
    import itertools

    from vidimit.refine import paired_p

    rng = np.random.default_rng(0)
    for i in range(300):
        k = int(rng.integers(0, 12))
        top = (4, 40, 1000)[i % 3]
        a, b = rng.integers(0, top, k), rng.integers(0, top, k)
        d = (a - b)[a != b]
        patterns = itertools.product([1, -1], repeat=len(d))
        want = np.mean([np.abs(d) @ np.array(s) >= d.sum() for s in patterns]) if len(d) else 1.0
        assert paired_p(a, b) == pytest.approx(want, abs=1e-12)
    assert paired_p([5, 5], [5, 5]) == 1.0  # nothing to tell them apart
    assert paired_p([2, 3, 4, 5], [1, 2, 3, 4]) == pytest.approx(1 / 16)  # 4 of 4 in favour
    with pytest.raises(ValueError, match="integer"):
        paired_p([1.5], [1.0])


def test_the_exact_test_promotes_only_what_its_level_allows():
    """Four unequal pairs, all in favour, with 16 that tie at the limit (Flapper's selection): the normal z (the
    default) says +2.18 and promotes; the exact p is 1/16, above the 0.023 that z 2 stands for, so test "sign_flip"
    keeps the best. Six in favour (p 1/64) clear both."""
    from vidimit.refine import clears, compared, judged, paired_z, promotes, z_level

    assert z_level(2.0) == pytest.approx(0.02275, abs=1e-5) and z_level(0.0) == 0.5
    best = score_of([600] * 4 + [1000] * 16)
    four = score_of([700] * 4 + [1000] * 16)
    six = score_of([700] * 6 + [1000] * 14)
    best6 = score_of([600] * 6 + [1000] * 14)
    assert paired_z(four.lengths, best.lengths) == pytest.approx(2.179, abs=1e-3)
    exact = RefineConfig(test="sign_flip")
    assert RefineConfig().test == "z"
    assert promotes(four, best, RefineConfig()) and not promotes(four, best, exact)
    assert promotes(six, best6, exact) and promotes(six, best6, RefineConfig())
    assert not promotes(best, four, exact)
    # final_z 1 (level 0.159) and confirm_z 0.5 (0.309) through the same rule: 3 of 3 in favour give p 1/8
    won, lost = [700] * 3 + [1000] * 17, [600] * 3 + [1000] * 17
    three, lost = compared(won, lost), compared(lost, won)
    assert three["p"] == pytest.approx(1 / 8)
    assert clears(three, 1.0, "sign_flip") and clears(three, 0.5, "sign_flip")
    assert not clears(three, 2.0, "sign_flip") and clears(three, 0.0, "sign_flip")
    assert not clears(lost, 0.0, "sign_flip") and not clears(lost, 0.0, "z")
    # what learn's lines say of a comparison, by the test that judged it
    seen = {"z": 2.0238, "p": 0.03125}
    assert judged(seen, 2.0, "sign_flip") == "z 2.02, exact p 0.031, needs p <= 0.023 (z 2)"
    assert judged(seen, 2.0, "z") == "z 2.02, needs 2"
