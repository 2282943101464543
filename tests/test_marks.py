"""vidimit.marks and refine's use of it: the lives a game draws but does not end on are found from the env's own
episode ends, on Catcher (three lives) and not on Flapper (none); a counter that is not one of lives is refused;
and refine branches at each lost life and does not imitate the steps before it. Tests may read the env's info
(the true lives) to check what refine found without it."""

from __future__ import annotations

import numpy as np
import pytest

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.explorer import make_env
from vidimit.frames import preprocess
from vidimit.marks import Band, episode_marks, find_band, persistent_changes
from vidimit.refine import RefineConfig, branch_labels, play_episode, refine_policy, render_frame

CATCHER, FLAPPER = "vidimit/Catcher-v0", "vidimit/Flapper-v0"
HORIZON, STRIDE, LIMIT = 30, 2, 1000


def _random_play(env_id: str, episodes: int = 6, seed: int = 0):
    """[(frames80, terminated)] of a policy that presses at random half the time, and the frames where the true
    lives dropped (info['lives'] is read here, by the test, never by refine)."""
    env = make_env(env_id)
    rng = np.random.default_rng(seed)
    played, drops = [], []
    for s in range(episodes):
        env.reset(seed=s)
        frames, lives, term = [preprocess(render_frame(env))], [], False
        for _ in range(LIMIT):
            a = int(rng.integers(env.action_space.n)) if rng.random() < 0.5 else 0
            _, _, term, trunc, info = env.step(a)
            frames.append(preprocess(render_frame(env)))
            lives.append(info.get("lives", 0))
            if term or trunc:
                break
        played.append((np.stack(frames), bool(term)))
        lv = np.asarray(lives)
        drops.append([int(t) + 1 for t in range(len(lv)) if lv[t] < (lv[t - 1] if t else lv[0])])
    return played, drops


@pytest.mark.parametrize("env_id", [CATCHER, FLAPPER])
def test_the_lives_are_found_where_a_game_draws_them(env_id):
    played, drops = _random_play(env_id)
    assert all(term for _f, term in played)  # random play fails in both games
    band = find_band(played)
    if env_id == FLAPPER:  # no lives: refine is as without marks
        assert band is None
        return
    assert band is not None and band.marks == 2 and band.bottom - band.top <= 8
    for (frames, term), truth in zip(played, drops, strict=True):
        assert len(truth) == 3  # three lives, the last one ends the episode
        assert episode_marks(frames, term, band) == tuple(truth[:-1])


def _synthetic(changes_before: list[int], terminated: list[bool], end_change: bool = True, T: int = 200):
    """Episodes of a flat frame with a counter at rows 2-3 that changes for good `n` times before the end (and at
    the end if `end_change`), and a sprite that crosses rows 2-3 and leaves again (not a persistent change)."""
    out = []
    for n, term in zip(changes_before, terminated, strict=True):
        f = np.zeros((T + 1, 80, 80), np.uint8)
        f[:, 2:4, 4:4 + 3 * 6] = 200
        for i in range(n):  # at steps 40, 80, ...: one pip goes out, for good
            f[40 * (i + 1):, 2:4, 4 + 3 * i:7 + 3 * i] = 0
        if term and end_change:
            f[T:, 2:4, 4 + 3 * n:7 + 3 * n] = 0
        f[100:102, 2:4, 60:62] = 255  # a sprite passing through the band's rows: two changes within 2 steps
        f[:, 70:72, :] = (np.arange(T + 1) * 37 % 256)[:, None, None]  # a row that changes all the time
        out.append((f, term))
    return out


def test_a_counter_that_is_not_of_lives_is_refused():
    lives = _synthetic([2, 2, 2, 1, 0], [True, True, True, False, False])
    band = find_band(lives)
    assert band == Band(2, 4, 2)
    assert episode_marks(*lives[0], band) == (40, 80) and episode_marks(*lives[3], band) == (40,)
    assert all(t not in (100, 102) for t, _y in persistent_changes(lives[0][0]))  # the passing sprite
    assert not any(y in (70, 71) for _t, y in persistent_changes(lives[0][0]))  # the busy row
    assert find_band(_synthetic([1, 3, 2, 4], [True] * 4)) is None  # a score: counts that differ
    assert find_band(_synthetic([0, 0, 0, 0], [True] * 4)) is None  # an overlay at the end only: no earlier marks
    assert find_band(_synthetic([2, 2, 2, 4], [True, True, True, False])) is None  # more marks than lives
    assert find_band(_synthetic([2, 2, 2], [True, True, True], end_change=False)) is None  # nothing at the end
    assert find_band(_synthetic([2, 2], [True, True])) is None  # too few failures to tell


def _keeps_its_lives(pol, ep, t: int, action: int, until: int) -> bool:
    """Independently of refine: replay from the seed to t, take `action`, the policy plays on: no life lost by
    `until`."""
    from test_refine_branch import _Tracked

    env = _Tracked(make_env(CATCHER))
    env.reset(seed=ep.seed)
    for a in ep.actions[:t]:
        env.step(int(a))
    lives = env.info["lives"]
    a = action
    for _ in range(t, until):
        _, _, term, trunc, info = env.step(a)
        if term or info["lives"] < lives:
            return False
        if trunc:
            return True
        a = int(pol.act_batch(np.zeros((1, 4, 80, 80), np.uint8))[0])
    return True


def test_refine_branches_at_a_lost_life_and_does_not_imitate_the_steps_before_it():
    """The policy stands still until step s_on, then plays Catcher's scripted expert (test_refine_branch's double,
    which reads the true state of whichever copy of the env stepped last)."""
    from test_refine_branch import _LateExpert, _Tracked

    def late(s_on: int) -> _LateExpert:
        return _LateExpert(CATCHER, 3, s_on)

    band = find_band(_random_play(CATCHER)[0])
    env = _Tracked(make_env(CATCHER))
    first = play_episode(late(10**9), env, 7, LIMIT, band=band).marks[0]  # the still paddle's 1st miss
    s_on = first
    while play_episode(late(s_on - 1), env, 7, LIMIT, band=band).marks[:1] == (first,):
        s_on -= 1  # the latest start from which the expert still misses that object: one step earlier saves it
    pol = late(s_on)
    ep = play_episode(pol, env, 7, LIMIT, snapshot_every=STRIDE, snapshot_keep=HORIZON // STRIDE + 1, band=band)
    assert not ep.terminated and ep.marks == (first,)  # the expert keeps its last two lives
    assert [m for m, _s in ep.mark_snapshots] == [first]
    keep = ep.kept(HORIZON)
    assert not keep[first - HORIZON:first].any() and keep[first:].all() and keep[:first - HORIZON].all()
    # no band, no failure to branch from (the episode reached its limit); with it, the lost life is branched
    assert branch_labels(pol, env, ep, LIMIT, HORIZON, STRIDE, 10**6)[0] == []
    labels, spent, counts = branch_labels(pol, env, ep, LIMIT, HORIZON, STRIDE, 10**6, band)
    assert labels and counts["marks"] == 1 and spent > 0
    found = dict(labels)
    points = [t for t in range(first - HORIZON, first) if t % STRIDE == 0]
    assert counts["points"] == len(points)
    for t in points:  # a label wherever some other action keeps the life, and one that does; none elsewhere
        ok = [a for a in range(3) if a != int(ep.actions[t]) and _keeps_its_lives(pol, ep, t, a, first + HORIZON)]
        if t in found:
            assert found[t] in ok
        else:
            assert not ok, f"step {t} could be saved by {ok} but got no label"
    # an env that cannot be copied: the episode has its marks but no copies, and the mark is replayed from the
    # seed instead, with the same labels and points, at the cost of the steps up to each try
    from test_refine_branch import _Uncopyable

    bare = _Tracked(_Uncopyable(make_env(CATCHER)))
    ep2 = play_episode(pol, bare, 7, LIMIT, snapshot_every=STRIDE, snapshot_keep=HORIZON // STRIDE + 1, band=band)
    assert ep2.marks == (first,) and ep2.snapshots == () and ep2.mark_snapshots == ()
    assert np.array_equal(ep2.actions, ep.actions)
    labels2, spent2, counts2 = branch_labels(pol, bare, ep2, LIMIT, HORIZON, STRIDE, 10**6, band)
    assert labels2 == labels and counts2["points"] == counts["points"] and counts2["skipped"] == 0
    assert counts2["marks"] == counts["marks"] == 1
    assert spent2 >= spent + counts2["tries"] * (first - HORIZON)


@pytest.mark.parametrize("env_id", [CATCHER, FLAPPER])
def test_refine_with_marks_on_either_game(env_id, monkeypatch):
    """Real play, fine-tuning stubbed (each candidate is its player, a policy that stands still and so fails):
    on Catcher refine finds the lives in the clone's selection episodes, says so, and its rounds keep fewer steps
    and branch at the marks; on Flapper, which has no lives, marks change nothing."""
    from test_refine_branch import _LateExpert, _Tracked

    import vidimit.refine as refine_mod
    from vidimit.policy import PolicyConfig

    monkeypatch.setattr(refine_mod, "train_policy", lambda *args, **kwargs: kwargs["init"])
    limit, sel, play = 400, 4, 3
    runs = {}
    for marks in (False, True):
        env = _Tracked(make_env(env_id))
        pol = _LateExpert(env_id, int(env.action_space.n), 10**9)
        pol.cfg = PolicyConfig()
        cfg = RefineConfig(env_steps=10**6, rounds=1, play_episodes=play, select_episodes=sel,
                           max_episode_steps=limit, extend_to=1.0, marks=marks)
        said: list[str] = []
        logged: list[tuple[str, int, float]] = []
        frames = [np.zeros((limit + 1, 80, 80), np.uint8)]
        res = refine_policy(pol, env, frames, [np.zeros(limit, np.int64)], None, cfg, seed=0, progress=False,
                            say=said.append, log=lambda *m, into=logged: into.append(m))
        runs[marks] = (res, said, logged)
    (off, said_off, log_off), (on, said_on, log_on) = runs[False], runs[True]
    assert said_off == [] and off.band is None and not [m for m in log_off if m[0] == "refine/lives_lost"]
    if env_id == FLAPPER:
        assert on.band is None and said_on == [] and on.rounds == off.rounds and log_on == log_off
        return
    assert [m[2] for m in log_on if m[0] == "refine/lives_lost"] == [on.rounds[1]["marks"]]  # the refine curve
    assert on.band is not None and on.band.marks == 2
    assert len(said_on) == 1 and "count 3 lives" in said_on[0] and "refine__marks=False" in said_on[0]
    r_on, r_off = on.rounds[1], off.rounds[1]
    assert r_on["marks"] == 2 * r_on["branch_failures"]  # each failed episode lost two lives before its end
    assert r_on["branch_marks"] == r_on["marks"] and "marks" not in r_off
    assert r_on["kept_steps"] < r_off["kept_steps"]  # the steps before each lost life are not imitated
    assert r_on["branch_points"] > r_off["branch_points"]


def test_lives_first_seen_in_a_rounds_play_are_branched_in_that_round_without_env_copies(monkeypatch):
    """Refine usually finds the lives in the clone's selection episodes. Where they first show in a round's play
    (here the selection's search is made to find none), that round was branched before the band was known; in an
    env that cannot be copied refine replays those episodes from their seeds with the band, so the round branches
    its lost lives exactly as a round that knew the band from the start (real Catcher play, fine-tuning stubbed)."""
    from test_refine_branch import _LateExpert, _Tracked, _Uncopyable

    import vidimit.refine as refine_mod
    from vidimit.policy import PolicyConfig

    monkeypatch.setattr(refine_mod, "train_policy", lambda *args, **kwargs: kwargs["init"])
    limit = 400
    cfg = RefineConfig(env_steps=10**6, rounds=1, play_episodes=3, select_episodes=4, max_episode_steps=limit,
                       extend_to=1.0, marks=True)
    runs = {}
    for late in (False, True):
        searched: list[int] = []

        def search(played, searched=searched, late=late):
            searched.append(len(played))
            return None if late and len(searched) == 1 else find_band(played)

        monkeypatch.setattr(refine_mod, "find_band", search)
        pol = _LateExpert(CATCHER, 3, 10**9)  # stands still: it loses its lives and fails
        pol.cfg = PolicyConfig()
        said: list[str] = []
        res = refine_policy(pol, _Tracked(_Uncopyable(make_env(CATCHER))), [np.zeros((limit + 1, 80, 80), np.uint8)],
                            [np.zeros(limit, np.int64)], None, cfg, seed=0, progress=False, say=said.append)
        runs[late] = (res, said, searched)
    (known, said_known, searched_known), (late, said_late, searched_late) = runs[False], runs[True]
    assert searched_known == [4] and searched_late == [4, 3]  # the clone's selection; then round 1's play
    assert "the clone's selection episodes" in said_known[0] and "round 1's play" in said_late[0]
    assert late.band == known.band is not None
    r_known, r_late = known.rounds[1], late.rounds[1]
    assert r_late["marks"] == 2 * r_late["branch_failures"] > 0 and r_late["branch_marks"] == r_late["marks"]
    assert r_late["branch_replayed"] == r_late["branch_failures"]  # every failed episode, replayed from its seed
    for k in ("marks", "branch_marks", "branch_points", "branch_tries", "branch_labels", "kept_steps", "env_steps"):
        assert r_late[k] == r_known[k], k
