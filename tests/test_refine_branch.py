"""vidimit.refine's "branch" method on both built-in games: the labels it finds at a failure are exactly the
actions after which the episode survives (checked by replaying each from its seed), the same with or without env
copies, within the budget, and none where an env does not replay.

The policy here is a test double that knows the game (tests may): it stands still (action 0) until step `s_on`,
then plays the scripted expert, reading the true state of whichever copy of the env it plays in. With `s_on` the
latest start from which the expert alone still fails, one other action before the failure can save the episode."""

from __future__ import annotations

import dataclasses

import gymnasium
import numpy as np
import pytest

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.envs.experts import get_expert
from vidimit.explorer import make_env
from vidimit.refine import RefineConfig, branch_labels, play_episode, refine_policy

HORIZON, STRIDE, LIMIT, SEED = 30, 2, 1000, 7


class _Tracked(gymnasium.Wrapper):
    """Remembers its last info, and which env (original or copy) stepped last."""

    current: _Tracked | None = None

    def reset(self, **kw):
        obs, self.info = self.env.reset(**kw)
        _Tracked.current = self
        return obs, self.info

    def step(self, a):
        out = self.env.step(a)
        self.info = out[4]
        _Tracked.current = self
        return out


class _LateExpert:
    def __init__(self, env_id: str, n: int, s_on: int):
        self.expert, self.n_actions, self.s_on = get_expert(env_id), n, s_on

    def _action(self) -> int:
        info = _Tracked.current.info
        return 0 if info["step"] < self.s_on else int(self.expert.rule(info))

    def logits(self, x: np.ndarray) -> np.ndarray:
        z = np.zeros((len(x), self.n_actions), np.float32)
        z[:, self._action()] = 1.0
        return z

    def act_batch(self, x: np.ndarray) -> np.ndarray:
        return np.full(len(x), self._action(), np.int64)


def _failing_late_expert(env_id: str):
    """(env, policy, its failed episode with env copies): the latest s_on from which the expert still fails."""
    env = _Tracked(make_env(env_id))
    n = int(env.action_space.n)
    T0 = play_episode(_LateExpert(env_id, n, 10**9), env, SEED, LIMIT).length  # standing still all along
    for d in range(0, T0):
        late = _LateExpert(env_id, n, T0 - d - 1)
        if not play_episode(late, env, SEED, LIMIT).terminated:  # one step earlier the expert makes it
            pol = _LateExpert(env_id, n, T0 - d)
            ep = play_episode(pol, env, SEED, LIMIT, snapshot_every=STRIDE, snapshot_keep=HORIZON // STRIDE + 1)
            assert ep.terminated
            return env, pol, ep
    raise AssertionError(f"{env_id}: the expert never recovered")


def _survives(env_id: str, pol: _LateExpert, ep, t: int, action: int) -> bool:
    """Independently of refine: replay the episode from its seed to t, take `action`, let the policy play on."""
    env = _Tracked(make_env(env_id))
    env.reset(seed=ep.seed)
    for a in ep.actions[:t]:
        env.step(int(a))
    a = action
    for _ in range(t, min(LIMIT, ep.length + HORIZON)):
        _, _, term, trunc, _ = env.step(a)
        if term:
            return False
        if trunc:
            return True
        a = int(pol.act_batch(np.zeros((1, 4, 80, 80), np.uint8))[0])
    return True


@pytest.mark.parametrize("env_id", ["vidimit/Flapper-v0", "vidimit/Catcher-v0"])
def test_branch_labels_are_the_actions_that_survive_the_failure(env_id):
    env, pol, ep = _failing_late_expert(env_id)
    labels, spent, counts = branch_labels(pol, env, ep, LIMIT, HORIZON, STRIDE, budget=10**6, span="all")
    assert labels, f"{env_id}: no branch saved the episode"
    T = ep.length
    points = [t for t in range(max(0, T - HORIZON), T) if t % STRIDE == 0]
    snaps = {t for t, _ in ep.snapshots}  # play kept an env copy at every branch point, and only the latest ones
    assert set(points) <= snaps and len(snaps) <= HORIZON // STRIDE + 1
    assert counts["points"] == len(points) and counts["skipped"] == 0
    found = dict(labels)
    for t in points:  # a label wherever some other action survives, and it is one that does; none elsewhere
        alts = [a for a in range(pol.n_actions) if a != int(ep.actions[t])]
        ok = [a for a in alts if _survives(env_id, pol, ep, t, a)]
        if t in found:
            assert found[t] in ok
        else:
            assert not ok, f"{env_id}: step {t} could be saved by {ok} but got no label"
    # the same labels without env copies (replayed from the seed), which costs the replayed steps as well
    labels2, spent2, _ = branch_labels(pol, env, dataclasses.replace(ep, snapshots=()), LIMIT, HORIZON, STRIDE,
                                       budget=10**6, span="all")
    assert labels2 == labels and spent2 > spent
    # a smaller budget is never exceeded, and what it finds is what the full search found first
    few, spent3, _ = branch_labels(pol, env, ep, LIMIT, HORIZON, STRIDE, budget=spent - 1, span="all")
    assert spent3 <= spent - 1 and few == labels[: len(few)]
    # span "last" (the default): the same labels from the latest one back, up to the first point none survives
    last, spent4, _ = branch_labels(pol, env, ep, LIMIT, HORIZON, STRIDE, budget=10**6)
    labelled = [t for t in reversed(points) if t in found]
    run = [t for t in reversed(points) if t <= labelled[0]]
    run = run[: next((i for i, t in enumerate(run) if t not in found), len(run))]
    assert last == [(t, found[t]) for t in run] and spent4 <= spent


class _Corridor(gymnasium.Env):
    """A test env with known rescues: it ends in its termination at step `fail` unless action 1 is taken at one
    of the `rescues` steps (then it runs to the time limit). Frames show the step count, so they differ."""

    def __init__(self, fail: int, rescues: set[int], limit: int = 200):
        self.metadata = {"render_modes": ["rgb_array"]}
        self.fail, self.rescues, self.limit = fail, set(rescues), limit
        self.action_space = gymnasium.spaces.Discrete(2)
        self.observation_space = gymnasium.spaces.Discrete(1)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.saved = 0, False
        return 0, {}

    def step(self, a):
        self.saved |= int(a) == 1 and self.t in self.rescues
        self.t += 1
        return 0, 0.0, self.t >= self.fail and not self.saved, self.t >= self.limit, {}

    def render(self):
        img = np.zeros((80, 80, 3), np.uint8)
        img[:, :, 0] = self.t % 256
        return img


class _Stay:
    """Always action 0: with exploration, the steps whose action is not 0 are exactly the explored ones."""

    def __init__(self, n: int = 2):
        self.n_actions = n

    def logits(self, x: np.ndarray) -> np.ndarray:
        z = np.zeros((len(x), self.n_actions), np.float32)
        z[:, 0] = 1.0
        return z

    def act_batch(self, x: np.ndarray) -> np.ndarray:
        return np.zeros(len(x), np.int64)


def test_branch_span_last_keeps_only_the_last_run_of_rescues():
    """Rescues at 36 and 34 (the failure's last chances: 38 is too late) and, separately, at 20 (an earlier
    change of route): "all" labels the three, "last" only 36 and 34, and spends fewer env steps on it."""
    env = _Corridor(fail=40, rescues={36, 34, 20})
    ep = play_episode(_Stay(), env, 0, 200, snapshot_every=STRIDE, snapshot_keep=HORIZON // STRIDE + 1)
    assert ep.terminated and ep.length == 40
    every, spent_all, c_all = branch_labels(_Stay(), env, ep, 200, HORIZON, STRIDE, 10**6, span="all")
    last, spent_last, c_last = branch_labels(_Stay(), env, ep, 200, HORIZON, STRIDE, 10**6, span="last")
    assert every == [(36, 1), (34, 1), (20, 1)]
    assert last == [(36, 1), (34, 1)]
    assert c_last["points"] == 4 < c_all["points"] and spent_last < spent_all  # 38, 36, 34, then 32 fails: stop
    # no rescue at all: both branch every point and label none
    env0 = _Corridor(fail=40, rescues=set())
    ep0 = play_episode(_Stay(), env0, 0, 200, snapshot_every=STRIDE, snapshot_keep=HORIZON // STRIDE + 1)
    for span in ("all", "last"):
        labels, _, counts = branch_labels(_Stay(), env0, ep0, 200, HORIZON, STRIDE, 10**6, span=span)
        assert labels == [] and counts["points"] == 15


def test_no_branches_for_an_episode_that_did_not_fail_or_an_env_that_does_not_replay():
    env_id = "vidimit/Flapper-v0"
    env, pol, ep = _failing_late_expert(env_id)
    ok = dataclasses.replace(ep, terminated=False)
    assert branch_labels(pol, env, ok, LIMIT, HORIZON, STRIDE, 10**6)[:2] == ([], 0)

    class Unseeded(_Tracked):  # reset ignores the seed: a replay from it is another episode
        resets = 0

        def reset(self, **kw):
            Unseeded.resets += 1
            return super().reset(seed=1000 + Unseeded.resets)

    labels, _, counts = branch_labels(pol, Unseeded(make_env(env_id)), dataclasses.replace(ep, snapshots=()),
                                      LIMIT, HORIZON, STRIDE, 10**6)
    assert labels == [] and counts["skipped"] == 1


class _Uncopyable(gymnasium.Wrapper):
    def __deepcopy__(self, memo):
        raise TypeError("this env holds something that cannot be copied")


def test_refine_branch_rounds_report_their_labels_within_the_budget_with_or_without_env_copies():
    from _expert_play import tiny_clone
    from test_refine import TINY

    policy, frames, actions = tiny_clone("vidimit/Flapper-v0", 2)
    cfg = RefineConfig(**{**TINY.__dict__, "method": "branch", "env_steps": 20_000})
    res = refine_policy(policy, make_env("vidimit/Flapper-v0"), frames, actions, None, cfg, seed=1, progress=False)
    assert [r["round"] for r in res.rounds] == [0, 1, 2] and res.env_steps <= cfg.env_steps
    for r in res.rounds[1:]:
        assert r["branch_failures"] >= 1 and r["branch_points"] >= 1
        assert r["branch_skipped"] == 0 and r["branch_replayed"] == 0  # vidimit's games deep-copy
        assert r["kept_steps"] >= r["branch_labels"] * cfg.branch_weight  # the kept greedy play, and the labels
    # an env that cannot be copied: every failure is replayed from its seed, with the same labels, at a cost
    rep = refine_policy(policy, _Uncopyable(make_env("vidimit/Flapper-v0")), frames, actions, None, cfg, seed=1,
                        progress=False)
    for a, b in zip(res.rounds[1:], rep.rounds[1:], strict=True):
        assert b["branch_replayed"] == b["branch_failures"] == a["branch_failures"]
        assert b["branch_labels"] == a["branch_labels"] and b["lengths"] == a["lengths"]
    assert rep.env_steps > res.env_steps


@pytest.mark.parametrize("env_id", ["vidimit/Flapper-v0", "vidimit/Catcher-v0"])
@pytest.mark.parametrize("fails", [True, False])
def test_the_budget_grows_on_either_game_only_for_a_policy_that_fails_often(env_id, fails, monkeypatch):
    """Real play on both games, fine-tuning stubbed (each candidate is its player): a policy that stands still
    ends every episode in the env's termination (Flapper falls, Catcher misses three objects), so once a round no
    longer fits the base budget refine goes on into 3x it; the scripted expert never fails in 200 steps, so refine
    stops at the base budget. Past round 1 the decision reads the latest play episodes (fresh seeds), and the
    stand-still policy fails in all of them too, so refine runs its rounds until the grown budget or the count ends
    it."""
    import vidimit.refine as refine_mod
    from vidimit.policy import PolicyConfig

    env = _Tracked(make_env(env_id))
    n = int(env.action_space.n)
    pol = _LateExpert(env_id, n, 10**9 if fails else 0)
    pol.cfg = PolicyConfig()
    monkeypatch.setattr(refine_mod, "train_policy", lambda *args, **kwargs: kwargs["init"])
    limit, sel, play = 200, 4, 2
    worst = (sel + play) * limit
    cfg = RefineConfig(env_steps=sel * limit + worst, rounds=3, play_episodes=play, select_episodes=sel,
                       max_episode_steps=limit, horizon=10, extend_to=3.0)
    frames = [np.zeros((limit + 1, 80, 80), np.uint8)]
    res = refine_policy(pol, env, frames, [np.zeros(limit, np.int64)], None, cfg, seed=0, progress=False)
    assert res.rounds[0]["terminated"] == (sel if fails else 0)
    assert (res.extended is not None) == fails and res.env_steps <= res.budget
    if fails:
        r = res.extended["round"]
        assert res.budget == 3 * cfg.env_steps and r in [row["round"] for row in res.rounds]
        assert res.rounds[r - 1]["env_steps"] + worst > cfg.env_steps  # that round ran only on the grown budget
        assert len(res.rounds) == 1 + cfg.rounds or res.env_steps + worst > res.budget
    else:
        assert res.budget == cfg.env_steps and res.env_steps <= cfg.env_steps and len(res.rounds) == 2


@pytest.mark.parametrize("env_id", ["vidimit/Flapper-v0", "vidimit/Catcher-v0"])
def test_play_marks_the_explored_steps(env_id):
    env = make_env(env_id)
    pol = _Stay(int(env.action_space.n))
    ep = play_episode(pol, env, SEED, 300, 0.3, np.random.default_rng(0))
    assert ep.explored.shape == ep.actions.shape and 0 < ep.explored.sum() < ep.length
    assert np.array_equal(ep.explored, ep.actions != 0)
    rng = np.random.default_rng(0)
    greedy = play_episode(pol, env, SEED, 300, 0.0, rng)
    assert not greedy.explored.any() and rng.random() == np.random.default_rng(0).random()  # no draw taken


@pytest.mark.parametrize("env_id", ["vidimit/Flapper-v0", "vidimit/Catcher-v0"])
def test_branch_noise_branches_from_the_noisy_failures_and_imitates_only_the_policys_own_steps(env_id, monkeypatch):
    """The scripted expert (fine-tuning stubbed: each candidate is its player) never fails in 200 greedy steps on
    either game, so greedy play has no failure to branch from; with branch_noise its play takes random actions,
    and on Flapper a random flap is fatal, so there are failures to branch from. Either way the fine-tuning
    imitates only the play's own choices (never an explored step), and the noisy play's failures do not count as
    the policy's own: refine does not extend its budget for them."""
    import vidimit.refine as refine_mod
    from vidimit.policy import PolicyConfig

    env = _Tracked(make_env(env_id))
    pol = _LateExpert(env_id, int(env.action_space.n), 0)
    pol.cfg = PolicyConfig()
    played, trained = [], []
    real_play = refine_mod.play_episode

    def recording_play(*args, **kwargs):
        ep = real_play(*args, **kwargs)
        if kwargs.get("snapshot_every"):  # refine's play for data (selection takes no env copies)
            played.append(ep)
        return ep

    def stub_train(frames, actions, valid, n, cfg, **kwargs):
        trained.append(valid)
        return kwargs["init"]

    monkeypatch.setattr(refine_mod, "play_episode", recording_play)
    monkeypatch.setattr(refine_mod, "train_policy", stub_train)
    limit, sel, play = 200, 2, 4
    frames = [np.zeros((limit + 1, 80, 80), np.uint8)]
    out = {}
    for noise in (0.0, 0.05):
        played.clear()
        trained.clear()
        cfg = RefineConfig(env_steps=(sel + 2 * (sel + play)) * limit, rounds=2, play_episodes=play,
                           select_episodes=sel, max_episode_steps=limit, horizon=10, extend_to=3.0,
                           branch_noise=noise)
        res = refine_policy(pol, env, frames, [np.zeros(limit, np.int64)], None, cfg, seed=0, progress=False)
        assert len(res.rounds) == 3 and res.extended is None  # greedy selection never fails: no extension
        assert len(trained) == 2 and len(played) == 2 * play
        at = 1  # the entries of the last fine-tuning: the expert's, then each round's play and its labels
        for r in (1, 2):
            eps = played[(r - 1) * play:r * play]
            for e, v in zip(eps, trained[-1][at:at + play], strict=True):
                assert np.array_equal(v, e.kept(cfg.horizon) & ~e.explored)
                assert not v[e.explored].any()
            at += play + res.rounds[r]["branch_labels"] * cfg.branch_weight
        assert at == len(trained[-1])
        out[noise] = (sum(e.terminated for e in played), sum(int(e.explored.sum()) for e in played),
                      sum(r.get("branch_labels", 0) for r in res.rounds[1:]))
    # a budget that fits one round: the next one needs the extension, which the noisy failures must not buy
    cfg = RefineConfig(env_steps=(sel + (sel + play)) * limit, rounds=2, play_episodes=play, select_episodes=sel,
                       max_episode_steps=limit, horizon=10, extend_to=3.0, branch_noise=0.05)
    res = refine_policy(pol, env, frames, [np.zeros(limit, np.int64)], None, cfg, seed=0, progress=False)
    assert len(res.rounds) == 2 and res.extended is None and res.budget == cfg.env_steps
    assert out[0.0] == (0, 0, 0)  # greedy: no failure, no random step, no label
    assert out[0.05][1] > 0
    if env_id == "vidimit/Flapper-v0":
        assert out[0.05][0] >= play and out[0.05][2] >= 1  # noisy failures, and branches that rescue them
