"""Continuous actions from state demos: gradient inference, eq. 4 through the dynamics, the demos format, the CLI."""

import json
import tempfile

import numpy as np
import pytest

from vidimit import continuous as C  # noqa: N812
from vidimit import ddpg_explorer as D  # noqa: N812
from vidimit import mlp_policy as P  # noqa: N812
from vidimit.cli import main
from vidimit.demos import StateDemos, load_demo_files, load_demos, record_state_demos, save_demos
from vidimit.envs.obstacles import MAX_STEP, PHI_NAMES, PHI_SLICE, heuristic
from vidimit.errors import InputError

OBST = "vidimit/Obstacles-v0"


class KnownLinearDynamics:
    """phi' = phi + B a + c, exactly: the known answer for inference (no parameters of its own)."""

    def __init__(self, B: np.ndarray, c: np.ndarray):
        import torch

        self.B, self.c = torch.as_tensor(B, dtype=torch.float32), torch.as_tensor(c, dtype=torch.float32)
        self.net = torch.nn.Sequential()
        self.stats = {"delta_std": np.ones(B.shape[0], np.float32)}
        self.action_dim = B.shape[1]

    def torch_forward(self, phi, actions):
        return phi + actions @ self.B.T + self.c


def test_gradient_inference_recovers_known_actions_under_known_linear_dynamics():
    rng = np.random.default_rng(0)
    B = np.array([[0.3, 0.1], [-0.05, 0.2]])
    dyn = KnownLinearDynamics(B, np.array([0.01, -0.02]))
    phi = rng.uniform(-5, 5, size=(200, 2)).astype(np.float32)
    a_true = rng.uniform(-0.9, 0.9, size=(200, 2)).astype(np.float32)
    nxt = phi + a_true @ B.T + np.array([0.01, -0.02], np.float32)
    a, res = P.infer_actions_gradient(dyn, phi, nxt, -np.ones(2), np.ones(2), steps=400, lr=0.1)
    assert np.max(np.abs(a - a_true)) < 2e-3
    assert np.max(res) < 1e-3


def test_gradient_inference_through_a_learned_dynamics_model():
    """The shared stage (vidimit.dynamics, continuous actions) fit on linear data, then inverted by gradient."""
    from vidimit.dynamics import DynamicsConfig, train_dynamics
    from vidimit.types import Transitions

    rng = np.random.default_rng(1)
    B = np.array([[0.25, 0.0], [0.0, 0.25]], np.float32)
    phi = rng.uniform(0, 10, size=(3000, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(3000, 2)).astype(np.float32)
    tr = Transitions(phi=phi, actions=act, next_phi=phi + act @ B.T, reward=np.ones(3000, np.float32))
    dyn = train_dynamics(tr, DynamicsConfig(hidden=8, steps=1500), seed=0, names=("x", "y"))
    a_true = rng.uniform(-0.8, 0.8, size=(100, 2)).astype(np.float32)
    p = rng.uniform(1, 9, size=(100, 2)).astype(np.float32)
    a, _ = P.infer_actions_gradient(dyn, p, p + a_true @ B.T, -np.ones(2), np.ones(2))
    assert np.mean(np.abs(a - a_true)) < 0.05


@pytest.fixture(scope="module")
def demos1():
    return record_state_demos(OBST, {"n_obstacles": 1}, heuristic, 40, 0, PHI_SLICE, PHI_NAMES)


def test_eq4_policy_recovers_the_experts_actions(demos1):
    """Eq. 4 with the obstacle env's exact dynamics (phi' = phi + MAX_STEP a): the policy learns the expert's
    actions without ever seeing them."""
    import torch

    torch.manual_seed(0)
    dyn = KnownLinearDynamics(MAX_STEP * np.eye(2), np.zeros(2))
    dyn.stats = {"delta_std": np.full(2, 0.1, np.float32)}
    s, p, n = P.expert_pairs(demos1.states, demos1.phi_slice)
    mean, std = P.state_stats(demos1.states)
    pol = P.make_policy(s.shape[1], 2, (64, 64), mean, std, -np.ones(2), np.ones(2), seed=0)
    before = P.phi_error(pol, dyn, s, p, n)
    P.model_based_update(pol, dyn, s, p, n, steps=800, batch=256, lr=2e-3, rng=np.random.default_rng(0))
    after = P.phi_error(pol, dyn, s, p, n)
    a_true = np.concatenate(demos1.actions)
    with torch.no_grad():
        a_pol = pol(torch.as_tensor(s)).numpy()
    assert after < 0.25 * before
    assert np.mean(np.abs(a_pol - a_true)) < 0.1


def test_demos_round_trip_and_format(tmp_path, demos1):
    path = tmp_path / "d.npz"
    save_demos(path, demos1)
    back = load_demos(path)
    assert back.actions is None  # learning's view: no true actions unless asked
    assert len(back.states) == 40 and back.state_dim == 12 and back.phi_names == ("x", "y")
    np.testing.assert_array_equal(back.states[3], demos1.states[3])
    np.testing.assert_array_equal(back.phis()[3], demos1.states[3][:, [0, 1]])
    with_a = load_demos(path, with_actions=True)
    np.testing.assert_array_equal(with_a.actions[5], demos1.actions[5])
    assert back.env_id == OBST and back.env_kwargs == {"n_obstacles": 1}
    # the episode_starts alternative
    d = dict(np.load(path))
    lengths = d.pop("episode_lengths")
    d["episode_starts"] = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    np.savez(tmp_path / "starts.npz", **d)
    np.testing.assert_array_equal(load_demos(tmp_path / "starts.npz").states[7], demos1.states[7])


def _bad(tmp_path, name, **arrays):
    p = tmp_path / name
    np.savez(p, **arrays)
    return p


def test_bad_demos_are_input_errors(tmp_path, demos1):
    good = tmp_path / "good.npz"
    save_demos(good, demos1)
    d = dict(np.load(good))
    no_phi = {k: v for k, v in d.items() if k not in ("phi_slice", "phi_names")}
    with pytest.raises(InputError, match="no phi declared"):
        load_demos(_bad(tmp_path, "nophi.npz", **no_phi))
    with pytest.raises(InputError, match="outside the 12 state columns"):
        load_demos(_bad(tmp_path, "slice.npz", **{**d, "phi_slice": np.array([0, 12])}))
    with pytest.raises(InputError, match="sum to"):
        load_demos(_bad(tmp_path, "len.npz", **{**d, "episode_lengths": d["episode_lengths"][:-1]}))
    other = record_state_demos(OBST, {"n_obstacles": 2}, heuristic, 3, 0, PHI_SLICE, PHI_NAMES)
    save_demos(tmp_path / "two.npz", other)
    with pytest.raises(InputError, match="columns"):
        load_demo_files([good, tmp_path / "two.npz"])
    with pytest.raises(InputError, match="no such file"):
        load_demos(tmp_path / "missing.npz")


def test_state_demos_make_their_env_the_one_way_vidimit_does():
    """record_state_demos makes its env through vidimit.envs.make_env, so a wrong id or argument is one line."""
    with pytest.raises(InputError, match="unknown env"):
        record_state_demos("vidimit/NoSuchEnv-v0", {}, heuristic, 1, 0, PHI_SLICE, PHI_NAMES)
    with pytest.raises(InputError, match="bad env arguments"):
        record_state_demos(OBST, {"no_such_argument": 1}, heuristic, 1, 0, PHI_SLICE, PHI_NAMES)


def test_dynamics_checkpoint_for_another_phi_is_refused(tmp_path, demos1):
    from vidimit.dynamics import DynamicsConfig, save_dynamics, train_dynamics
    from vidimit.types import Transitions

    rng = np.random.default_rng(0)
    phi = rng.normal(size=(50, 2)).astype(np.float32)
    act = rng.normal(size=(50, 2)).astype(np.float32)
    dyn = train_dynamics(Transitions(phi=phi, actions=act, next_phi=phi + act, reward=np.ones(50, np.float32)),
                         DynamicsConfig(hidden=8, steps=10), seed=0, names=("angle", "speed"))
    save_dynamics(tmp_path / "dyn.pt", dyn)
    save_demos(tmp_path / "d.npz", demos1)
    cfg = C.preset("tiny", dynamics=str(tmp_path / "dyn.pt"))
    with pytest.raises(InputError, match="phi"):
        C.learn_from_demos([tmp_path / "d.npz"], tmp_path / "run", cfg, seed=0, progress=False)


def test_tiny_one_shot_transfer_end_to_end(tmp_path, demos1, capsys, monkeypatch):
    """Algorithm 1 on one-obstacle demos through the CLI, then one-shot on two obstacles with its frozen f."""
    tmp = tmp_path / "tmp"  # the DDPG's learn calls make no SB3-<date> folder in the temp dir
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    d1, d2 = tmp_path / "one.npz", tmp_path / "two.npz"
    save_demos(d1, demos1)
    save_demos(d2, record_state_demos(OBST, {"n_obstacles": 2}, heuristic, 10, 500, PHI_SLICE, PHI_NAMES))
    run1, run2 = tmp_path / "run1", tmp_path / "run2"
    # in-process through the CLI's own parser and dispatcher (a subprocess per call costs seconds of imports)
    assert main(["learn", str(d1), "--out", str(run1), "--preset", "tiny", "--rerun", "off", "--quiet",
                 "--seed", "0"]) == 0
    for f in ("policy.pt", "dynamics.pt", "predictor.pt", "summary.json", "metrics.jsonl", "config.json"):
        assert (run1 / f).is_file(), f
    assert not list(tmp.glob("SB3-*")), sorted(p.name for p in tmp.iterdir())
    # one-shot: frozen dynamics from run1, no exploration
    tail = ["--preset", "tiny", "--rerun", "off", "--quiet", "--seed", "0", "--dynamics", str(run1 / "dynamics.pt")]
    assert main(["learn", str(d2), "--out", str(run2), *tail]) == 0
    s = json.loads((run2 / "summary.json").read_text())
    assert s["mode"] == "one-shot" and s["explorer_episodes"] == 0 and s["env_kwargs"] == {"n_obstacles": 2}
    assert not (run2 / "dynamics.pt").exists()  # the frozen model stays where it was
    pol, meta = P.load_mlp_policy(run2 / "policy.pt")
    assert meta["state_dim"] == 16 and pol.act(np.zeros(16, np.float32)).shape == (2,)
    # `vidimit evaluate RUN` plays a state-policy run in the env it learned (two obstacles), continuous actions
    capsys.readouterr()
    assert main(["evaluate", str(run2), "--episodes", "2", "--seed", "5", "--json", "--quiet"]) == 0
    ev = json.loads(capsys.readouterr().out)
    want = C.rollout_returns(C.policy_actor(pol), OBST, {"n_obstacles": 2}, 2, seed=5)
    assert ev["episodes"] == 2 and ev["env_id"] == OBST
    assert np.allclose(ev["mean_return"], want["mean_return"]) and np.allclose(ev["mean_length"], want["mean_length"])
    # demos whose phi differs from the checkpoint's: one line, exit 2, and no run folder left behind
    bad = StateDemos(states=demos1.states, phi_slice=np.array([2, 3]), phi_names=("tx", "ty"), env_id=OBST,
                     env_kwargs={"n_obstacles": 1})
    save_demos(tmp_path / "bad.npz", bad)
    run3 = tmp_path / "run3"
    capsys.readouterr()
    assert main(["learn", str(tmp_path / "bad.npz"), "--out", str(run3), *tail]) == 2
    err = capsys.readouterr().err
    assert "phi" in err and len(err.strip().splitlines()) == 1, err
    assert not run3.exists()


def test_learn_command_one_shot_in_process(tmp_path, demos1):
    """The state-demos learner that `vidimit learn DEMOS.npz` calls (vidimit.learn.learn_command), in-process."""
    save_demos(tmp_path / "one.npz", demos1)
    from vidimit.dynamics import DynamicsConfig, save_dynamics, train_dynamics
    from vidimit.types import Transitions

    rng = np.random.default_rng(0)
    phi = rng.uniform(0, 10, size=(500, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(500, 2)).astype(np.float32)
    tr = Transitions(phi=phi, actions=act, next_phi=phi + MAX_STEP * act, reward=np.ones(500, np.float32))
    save_dynamics(tmp_path / "dyn.pt", train_dynamics(tr, DynamicsConfig(hidden=8, steps=300), 0, names=PHI_NAMES))
    summary = C.learn_demos_command([str(tmp_path / "one.npz")], out=str(tmp_path / "run"), seed=0,
                                    preset_name="tiny", dynamics=str(tmp_path / "dyn.pt"), progress=False)
    assert summary["mode"] == "one-shot"
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["mode"] == "one-shot"


def test_leash_ends_an_explorer_episode_when_phi_leaves_the_experts_box():
    """A constant push to the right wall: the leashed explorer's episode ends (terminated) on the step phi
    leaves the box, before the wall; every step up to it is in the buffer; without a leash it runs on."""
    from vidimit.replay import ReplayBuffer, ReplayConfig

    def run(leash):
        env = C.make_env(OBST, {"n_obstacles": 1}, 200)
        buf = ReplayBuffer(ReplayConfig(alpha=0.0))
        w = D.explorer_env_class()(env, np.array(PHI_SLICE), np.zeros(12, np.float32),
                                           np.ones(12, np.float32), buf, leash=leash)
        obs, _ = w.reset(seed=3)
        x0, steps = float(obs[0]), 0
        while True:
            obs, _, term, trunc, _ = w.step(np.array([1.0, 0.0], np.float32))
            steps += 1
            if term or trunc:
                return w, buf, float(obs[0]), x0, steps, term

    hi = 8.0
    w, buf, x_end, x0, steps, term = run((np.array([0.5, 0.5]), np.array([hi, 9.5])))
    assert x0 < hi and term and w.leashed == 1
    assert hi < x_end <= hi + MAX_STEP + 1e-5  # the first step out of the box ends it, well before the wall at 10
    assert len(buf) == steps == int(np.ceil((hi - x0) / MAX_STEP + 1e-9))
    w2, buf2, *_ = run(None)
    assert w2.leashed == 0 and len(buf2) > len(buf)  # unleashed, it drives on (into the wall or the obstacle)


def test_leash_box_comes_from_the_demos_and_only_with_the_estimated_reward():
    """run_algorithm1 builds the leash from the expert's phi range (widened by leash_margin) with the estimated
    reward, and none with the true reward (where an early end could be a reward of its own)."""
    demos = record_state_demos(OBST, {"n_obstacles": 1}, heuristic, 6, 0, PHI_SLICE, PHI_NAMES).without_actions()
    seen = {}
    orig = C.explorer_env_class

    def spy():
        cls = orig()

        class Spy(cls):
            def __init__(self, *a, leash=None, **kw):
                seen["leash"] = leash
                super().__init__(*a, leash=leash, **kw)

        return Spy

    try:
        C.explorer_env_class = spy
        cfg = C.preset("tiny", cycles=1, switching_frequency=1, leash_margin=0.1)
        C.run_algorithm1(demos, cfg, 0, log=lambda *a: None)
        phis = np.concatenate(demos.phis())
        lo, hi = phis.min(0), phis.max(0)
        assert np.allclose(seen["leash"][0], lo - 0.1 * (hi - lo))
        assert np.allclose(seen["leash"][1], hi + 0.1 * (hi - lo))
        C.run_algorithm1(demos, C.preset("tiny", cycles=1, switching_frequency=1, reward="true"), 0,
                         log=lambda *a: None)
        assert seen["leash"] is None
    finally:
        C.explorer_env_class = orig


def test_algorithm1_ends_with_the_model_based_fit_only_for_imitation():
    """With the estimated reward Algorithm 1's policy ends as an eq. 4 fit through the final f (by default as long
    as a one-shot fit), which leaves it closer to the expert's next phi on held-out demos than the loop's shared
    actor; with the true reward the default is no closing fit."""
    demos = record_state_demos(OBST, {"n_obstacles": 1}, heuristic, 8, 0, PHI_SLICE, PHI_NAMES).without_actions()
    assert C.final_mb_steps(C.preset("tiny")) == C.preset("tiny").oneshot_steps > 0
    assert C.final_mb_steps(C.preset("tiny", reward="true")) == 0
    assert C.final_mb_steps(C.preset("tiny", reward="true", final_mb_steps=7)) == 7
    kw = {"cycles": 2, "switching_frequency": 2, "mb_min_transitions": 50}
    plain = C.run_algorithm1(demos, C.preset("tiny", final_mb_steps=0, **kw), 0, log=lambda *a: None)
    fitted = C.run_algorithm1(demos, C.preset("tiny", final_mb_steps=400, **kw), 0, log=lambda *a: None)
    assert "polish_mb_loss" in fitted and "polish_mb_loss" not in plain
    assert fitted["val_phi_rmse"] < 0.5 * plain["val_phi_rmse"], (fitted["val_phi_rmse"], plain["val_phi_rmse"])


def test_ctrl_c_leaves_a_usable_state_demos_run(tmp_path, demos1):
    """SIGINT during Algorithm 1's cycles: exit 130, the policy and f as they were (evaluate plays the run), a
    state.json that says so, and no summary.json (the run is not taken for finished)."""
    from _cli import interrupt_cli

    save_demos(tmp_path / "one.npz", demos1)
    run = tmp_path / "run"
    metrics = run / "metrics.jsonl"
    rc, err = interrupt_cli(["learn", tmp_path / "one.npz", "--out", run, "--preset", "tiny", "--set", "cycles=500",
                             "mb_min_transitions=50", "--rerun", "off", "--quiet"],
                            lambda: metrics.is_file() and metrics.read_text().count("eval/return") >= 3,
                            timeout=120, poll=0.1)
    assert rc == 130, err[-2000:]
    assert "interrupted" in err and "vidimit evaluate" in err
    state = json.loads((run / "state.json").read_text())
    assert state["interrupted"] and len(state["curve"]) >= 3 and state["has_dynamics"]
    assert (run / "policy.pt").is_file() and (run / "dynamics.pt").is_file() and not (run / "summary.json").exists()
    assert main(["evaluate", str(run), "--episodes", "1", "--json", "--quiet"]) == 0


def test_demos_that_do_not_fit_are_refused_before_any_run_folder_is_touched(tmp_path, demos1, capsys):
    """Several demos files are one set (and must agree); demos the env cannot take are refused before a folder is
    made, and before --force-new replaces an existing run: one line, exit 2, the old run intact."""
    two = record_state_demos(OBST, {"n_obstacles": 2}, heuristic, 3, 0, PHI_SLICE, PHI_NAMES)
    save_demos(tmp_path / "one.npz", demos1)
    save_demos(tmp_path / "two.npz", two)
    tail = ["--preset", "tiny", "--rerun", "off", "--quiet", "--seed", "0"]
    run = tmp_path / "run"
    assert main(["learn", str(tmp_path / "one.npz"), str(tmp_path / "two.npz"), "--out", str(run), *tail]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "16 columns" in err[0] and "12" in err[0], err
    assert not run.exists()
    assert main(["learn", str(tmp_path / "one.npz"), "--out", str(run), *tail]) == 0
    before = sorted(p.name for p in run.iterdir())
    capsys.readouterr()
    assert main(["learn", str(tmp_path / "one.npz"), "--out", str(run), "--force-new", "--env", OBST,
                 "--env-kwargs", "n_obstacles=2", *tail]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "observes (16,)" in err[0], err
    assert sorted(p.name for p in run.iterdir()) == before and (run / "summary.json").is_file()
