"""`vidimit record`: a round trip through the real CLI, the refusals, atomic output, the shipped recordings."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vidimit import cli
from vidimit.envs import FLAPPER_ID
from vidimit.record import RecordConfig, _pos_px, episode_stem, record, run_episode

REPO = Path(__file__).resolve().parents[1]
MANIFEST_KEYS = {"env_id", "env_kwargs", "seeds", "fps", "size", "expert", "vidimit_version", "episodes", "timing"}


def _count_frames(path: Path) -> int:
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def _run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = cli.main(["record", "--quiet", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_round_trip(tmp_path, capsys):
    out = tmp_path / "rec"
    rc, stdout, _ = _run_cli(capsys, "--env", FLAPPER_ID, "--episodes", "2", "--seed", "5", "--max-steps", "40",
                             "--out", str(out))
    assert rc == 0 and "flapper_s0005" in stdout
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest.keys() >= MANIFEST_KEYS
    assert manifest["seeds"] == [5, 6] and manifest["fps"] == 30.0
    assert manifest["size"] == {"width": 288, "height": 512}
    assert manifest["expert"]["name"] == "FlapperExpert" and "params" in manifest["expert"]
    for ep in manifest["episodes"]:
        T = ep["length"]
        assert T == 40 and ep["n_frames"] == T + 1
        video = out / ep["video"]
        assert video.name == f"{episode_stem(FLAPPER_ID, ep['seed'])}.mp4"
        assert _count_frames(video) == T + 1
        cap = cv2.VideoCapture(str(video))
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0)
        assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (288, 512)
        truth = np.load(out / ep["truth"])
        assert truth["actions"].shape == (T,) and truth["actions"].dtype == np.int64
        assert truth["pos_px"].shape == (T + 1, 2) and truth["pos_px"].dtype == np.float32
        assert truth["rewards"].shape == (T,) and truth["rewards"].dtype == np.float32
        assert truth["vy"].shape == truth["angle_deg"].shape == truth["sprite"].shape == (T + 1,)
        assert truth["pipes"].shape == (T + 1, 3, 3)
        assert float(truth["rewards"].sum()) == pytest.approx(ep["return"], abs=1e-3)
    assert sorted(p.name for p in out.iterdir()) == ["flapper_s0005.mp4", "flapper_s0006.mp4", "manifest.json",
                                                      "truth"]


def test_video_frame_t_is_shown_before_action_t(tmp_path):
    """Decoded frames match the env's frames in order (mp4 is lossy: compare loosely), truth matches a replay."""
    import gymnasium as gym

    from vidimit.envs.experts import FlapperExpert

    record(tmp_path, RecordConfig(episodes=1, seed=3, max_steps=25), progress=False)
    env = gym.make(FLAPPER_ID, render_mode="rgb_array")
    frames: list[np.ndarray] = []
    truth = run_episode(env, FlapperExpert(), 3, 25, on_frame=frames.append)
    saved = np.load(tmp_path / "truth" / "flapper_s0003.npz")
    np.testing.assert_array_equal(saved["actions"], truth.actions)
    np.testing.assert_array_equal(saved["pos_px"], np.array([[i["bird_x"], i["bird_y"]] for i in truth.infos]))
    cap = cv2.VideoCapture(str(tmp_path / "flapper_s0003.mp4"))
    for t, ref in enumerate(frames):
        ok, bgr = cap.read()
        assert ok, t
        err = np.abs(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(int) - ref).mean()
        assert err < 6, (t, err)
        if t > 0:  # and it is closer to its own frame than to its neighbour
            assert err < np.abs(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(int) - frames[t - 1]).mean()


@pytest.mark.parametrize("argv, message", [
    (["--env", "vidimit/NoSuch-v0"], "unknown env"),
    (["--env", "no_such_module_xyz:Game-v0"], "no module named 'no_such_module_xyz'; is it on PYTHONPATH?"),
    (["--episodes", "0"], "--episodes must be at least 1"),
    (["--episodes", "-3"], "--episodes must be at least 1"),
    (["--env", "CartPole-v1"], "no scripted expert"),
    (["--env-kwarg", "theme=purple"], "unknown Flapper theme"),
    (["--env-kwargs", "colour=3"], "bad env arguments"),
    (["--max-steps", "0"], "--max-steps must be at least 1"),
])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, argv, message):
    out = tmp_path / "rec"
    rc, _, err = _run_cli(capsys, *argv, "--out", str(out))
    assert rc == 2
    assert message in err and err.count("\n") == 1
    assert not out.exists()


def test_an_env_module_whose_own_imports_fail_is_one_line(tmp_path, capsys, monkeypatch):
    (tmp_path / "users_game.py").write_text("from vidimit.envs.flapper import NoSuchThing\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "rec"
    rc, _, err = _run_cli(capsys, "--env", "users_game:Game-v0", "--out", str(out))
    assert rc == 2 and err.count("\n") == 1 and "its module failed to import" in err and "NoSuchThing" in err, err
    assert not out.exists()


def test_an_env_that_does_not_say_where_its_agent_is_cannot_be_recorded(tmp_path, capsys, monkeypatch):
    (tmp_path / "users_game2.py").write_text(
        "import gymnasium\n"
        "from vidimit.envs.experts import FlapperExpert\n"
        "from vidimit.envs.flapper import FlapperEnv\n"
        "class Game(FlapperEnv):  # its expert reads the info; record also needs the agent's position there\n"
        "    def reset(self, *, seed=None, options=None):\n"
        "        obs, info = super().reset(seed=seed, options=options)\n"
        "        return obs, {k: v for k, v in info.items() if k != 'pos_px' and k not in ('bird_x', 'bird_y')}\n"
        "    def expert(self):\n"
        "        return FlapperExpert()\n"
        "gymnasium.register('Game-v0', entry_point=Game)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "rec"
    rc, _, err = _run_cli(capsys, "--env", "users_game2:Game-v0", "--out", str(out))
    assert rc == 2 and err.count("\n") == 1 and "info['pos_px'] = (x, y)" in err, err
    assert not out.exists()


def test_refuses_non_empty_and_unwritable_folders(tmp_path, capsys):
    out = tmp_path / "rec"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    rc, _, err = _run_cli(capsys, "--episodes", "1", "--out", str(out))
    assert rc == 2 and "not empty" in err and err.count("\n") == 1
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    rc, _, err = _run_cli(capsys, "--episodes", "1", "--out", str(blocker / "sub"))
    assert rc == 2 and "not writable" in err and err.count("\n") == 1
    rc, _, err = _run_cli(capsys, "--episodes", "1", "--out", str(blocker))
    assert rc == 2 and "not a folder" in err


def test_force_replaces_its_own_files_only(tmp_path, capsys):
    out = tmp_path / "rec"
    assert _run_cli(capsys, "--episodes", "3", "--max-steps", "5", "--out", str(out))[0] == 0
    (out / "keep.txt").write_text("mine")
    assert _run_cli(capsys, "--episodes", "1", "--max-steps", "5", "--seed", "1", "--out", str(out))[0] == 2
    assert _run_cli(capsys, "--episodes", "1", "--max-steps", "5", "--seed", "1", "--out", str(out), "--force")[0] == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["flapper_s0001.mp4", "keep.txt", "manifest.json", "truth"]
    assert sorted(p.name for p in (out / "truth").iterdir()) == ["flapper_s0001.npz"]


def test_interrupted_recording_leaves_only_whole_files(tmp_path, monkeypatch):
    from vidimit.envs.experts import FlapperExpert

    calls = {"n": 0}
    real_act = FlapperExpert.act

    def act_then_fail(self, obs, info):
        calls["n"] += 1
        if calls["n"] > 15:  # during the second episode
            raise KeyboardInterrupt
        return real_act(self, obs, info)

    monkeypatch.setattr(FlapperExpert, "act", act_then_fail)
    with pytest.raises(KeyboardInterrupt):
        record(tmp_path, RecordConfig(episodes=3, max_steps=10), progress=False)
    files = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    assert files == ["flapper_s0000.mp4", "truth/flapper_s0000.npz"]  # no manifest: not a complete recording
    assert _count_frames(tmp_path / "flapper_s0000.mp4") == 11


@pytest.mark.parametrize("game", ["flapper", "catcher"])
def test_shipped_recordings_are_what_the_command_makes(game):
    import gymnasium as gym

    from vidimit.envs import resolve_env_id
    from vidimit.envs.experts import get_expert

    env_id = resolve_env_id(game)
    rec = REPO / "recordings" / game
    manifest = json.loads((rec / "manifest.json").read_text())
    assert manifest["env_id"] == env_id and manifest["seeds"] == list(range(10))
    assert all(e["length"] == 1000 and not e["terminated"] for e in manifest["episodes"])
    assert sum(p.stat().st_size for p in rec.rglob("*") if p.is_file()) < 40e6
    assert (rec / "README.md").is_file()
    truth = run_episode(gym.make(env_id, render_mode="rgb_array"), get_expert(env_id), 0, None)
    saved = np.load(rec / "truth" / f"{game}_s0000.npz")
    np.testing.assert_array_equal(saved["actions"], truth.actions)
    np.testing.assert_array_equal(saved["pos_px"], [_pos_px(i) for i in truth.infos])


def test_record_demos_round_trip_and_refusals(tmp_path, capsys):
    """`record --demos`: state trajectories of the env's state expert with its declared phi, reproducible from the
    seed, readable by `learn`'s loader; a second write needs --force; envs without a state expert, a bad
    suffix and bad env arguments are one line, exit 2, and leave no file."""
    from vidimit.demos import load_demo_files, load_demos
    from vidimit.envs.obstacles import PHI_NAMES, PHI_SLICE, heuristic

    out = tmp_path / "one.npz"
    argv = ["record", "--demos", "--env", "obstacles", "--env-kwargs", "n_obstacles=2", "--episodes", "4", "--seed",
            "7", "--out", str(out), "--quiet"]
    assert cli.main(argv) == 0
    assert "4 state trajectories" in capsys.readouterr().out
    d = load_demos(out, with_actions=True)
    assert d.env_id == "vidimit/Obstacles-v0" and d.env_kwargs == {"n_obstacles": 2}
    assert tuple(d.phi_slice) == PHI_SLICE and d.phi_names == PHI_NAMES and len(d.states) == 4
    assert all(s.shape[1] == 16 for s in d.states)  # 8 + 4 per obstacle
    np.testing.assert_allclose(d.actions[0][0], heuristic(_obst_env(2), d.states[0][0]))
    assert load_demo_files([out]).actions is None  # what learn sees: no actions
    before = out.read_bytes()
    assert cli.main(argv) == 2 and "--force" in capsys.readouterr().err
    assert cli.main([*argv, "--force"]) == 0 and out.read_bytes() == before  # same seed -> same file
    for bad, msg in ((["--env", "flapper", "--out", str(tmp_path / "f.npz")], "no state-demo expert"),
                     (["--env", "obstacles", "--out", str(tmp_path / "f.mp4")], ".npz"),
                     (["--env", "obstacles", "--env-kwargs", "n_obstacles=5", "--out", str(tmp_path / "f.npz")],
                      "n_obstacles")):
        capsys.readouterr()
        assert cli.main(["record", "--demos", "--episodes", "1", "--quiet", *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.npz"]


def _obst_env(n: int):
    from vidimit.envs import make_env

    env = make_env("obstacles", render_mode=None, n_obstacles=n)
    env.reset(seed=0)
    return env
