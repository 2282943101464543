"""vidimit.evaluate and `vidimit evaluate`: known outcomes in the flapper, seeds, order independence, CLI errors."""

from __future__ import annotations

import json
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.cli import main
from vidimit.errors import InputError
from vidimit.evaluate import evaluate, format_result
from vidimit.explorer import make_env
from vidimit.policy import CnnPolicy, PolicyConfig, TrainedPolicy, save_policy

FLAPPER = "vidimit/Flapper-v0"
SMALL = PolicyConfig(channels=(4, 8, 8), hidden=16)


def constant_policy(action: int, n_actions: int = 2) -> TrainedPolicy:
    """A real CnnPolicy whose calibrated bias makes `action` win on every input."""
    torch.manual_seed(0)
    bias = np.full(n_actions, -1e4, np.float32)
    bias[action] = 1e4
    return TrainedPolicy(CnnPolicy(n_actions, SMALL.channels, SMALL.hidden), bias, SMALL)


def never_flap_length(bird_y: float) -> int:
    """Steps until a bird that never flaps hits the ground, from the documented Flapper physics.

    Start vy = -9; each step without a flap vy += 1 up to 10, then the bird moves by vy; the episode
    ends when the sprite's bottom row (top + 25 - 1) reaches row 403. The first pipe (x = 488 moving
    4 px/step) cannot reach the bird (x 57..92) in the ~30 steps this takes.
    """
    top, vy, n = int(bird_y) - 12, -9, 0
    while True:
        vy = min(vy + 1, 10)
        top += min(vy, 404 - top - 25)
        n += 1
        if top + 25 >= 403:
            return n


def test_never_flap_crashes_when_the_physics_says() -> None:
    res = evaluate(constant_policy(0), FLAPPER, {}, episodes=3, seed=11, max_steps=None, progress=False)
    expected = []
    for i in range(3):
        env = make_env(FLAPPER, {})
        _, info = env.reset(seed=11 + i)
        env.close()
        expected.append(never_flap_length(info["bird_y"]))
    np.testing.assert_array_equal(res.lengths, expected)
    # +0.1 per step survived, 0 on the crash step, no pipe passed
    np.testing.assert_allclose(res.returns, 0.1 * (np.array(expected) - 1), atol=1e-9)
    assert res.mean_return == pytest.approx(float(np.mean(res.returns)))
    assert res.std_return == pytest.approx(float(np.std(res.returns)))
    assert res.mean_length == pytest.approx(float(np.mean(expected)))
    assert res.scores is not None and res.mean_score == 0.0
    assert res.action_rates == [1.0, 0.0]
    assert not res.truncated.any()
    d = res.to_dict()
    assert d["episodes"] == 3 and d["lengths"] == expected
    assert "return" in format_result(res)


class HashPolicy(TrainedPolicy):
    """Flaps on about 1 in 10 frame stacks, chosen by a hash of the pixels: its play depends on what it sees."""

    def act(self, stack_u8: np.ndarray, rng: np.random.Generator | None = None) -> int:
        return int(zlib.crc32(stack_u8.tobytes()) % 10 == 0)


class RecordingViewer:
    """Collects what evaluate sends to a viewer (the calls of vidimit.viewer's eval_* methods)."""

    def __init__(self) -> None:
        self.frames: list[tuple[int, int]] = []
        self.actions: list[tuple[int, int, int]] = []
        self.returns: list[tuple[int, float]] = []

    def eval_frame(self, episode: int, step: int, frame_rgb: np.ndarray) -> None:
        assert frame_rgb.ndim == 3 and frame_rgb.shape[2] == 3
        self.frames.append((episode, step))

    def eval_action(self, episode: int, step: int, action: int) -> None:
        self.actions.append((episode, step, action))

    def eval_return(self, episode: int, ret: float) -> None:
        self.returns.append((episode, ret))


def test_seed_repeats_and_episode_order_does_not_matter() -> None:
    pol = HashPolicy(CnnPolicy(2, SMALL.channels, SMALL.hidden), None, SMALL)

    def play(episodes: int, seed: int) -> tuple[list[list[int]], np.ndarray]:
        viewer = RecordingViewer()
        res = evaluate(pol, FLAPPER, {}, episodes=episodes, seed=seed, max_steps=None, viewer=viewer,
                       progress=False)
        per_episode = [[a for e, _, a in viewer.actions if e == i] for i in range(episodes)]
        return per_episode, res.returns

    acts_a, ret_a = play(4, 100)
    acts_b, ret_b = play(4, 100)
    assert acts_a == acts_b
    np.testing.assert_array_equal(ret_a, ret_b)
    # episode i uses seed + i in a fresh env, whatever ran before it
    acts_c, ret_c = play(1, 102)
    assert acts_c[0] == acts_a[2] and ret_c[0] == ret_a[2]
    # the episodes differ (the policy reacts to what it sees), so the comparisons above mean something
    assert len({tuple(x) for x in acts_a}) == 4
    assert any(1 in x for x in acts_a)


def test_max_steps_caps_an_episode_and_counts_as_truncated() -> None:
    res = evaluate(constant_policy(0), FLAPPER, {}, episodes=2, seed=0, max_steps=5, progress=False)
    np.testing.assert_array_equal(res.lengths, [5, 5])
    assert res.truncated.all()
    np.testing.assert_allclose(res.returns, [0.5, 0.5])


def test_viewer_and_video(tmp_path: Path) -> None:
    import cv2

    viewer = RecordingViewer()
    video = tmp_path / "play.mp4"
    res = evaluate(constant_policy(0), FLAPPER, {}, episodes=2, seed=0, max_steps=None, video_path=str(video),
                   viewer=viewer, progress=False)
    assert [r for _, r in viewer.returns] == res.returns.tolist()
    assert len(viewer.actions) == int(res.lengths.sum()) and {a for *_, a in viewer.actions} == {0}
    cap = cv2.VideoCapture(str(video))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == int(res.lengths.sum()) + res.episodes  # every decision frame plus each episode's last frame
    assert sorted(p.name for p in tmp_path.iterdir()) == ["play.mp4"]


def test_bad_env_and_policy_mismatch() -> None:
    with pytest.raises(InputError, match="Nope"):
        evaluate(constant_policy(0), "Nope-v0", {}, episodes=1, seed=0, max_steps=None, progress=False)
    with pytest.raises(InputError, match="Discrete"):
        evaluate(constant_policy(0), "Pendulum-v1", {}, episodes=1, seed=0, max_steps=None, progress=False)
    with pytest.raises(InputError, match="actions"):
        evaluate(constant_policy(0, n_actions=3), FLAPPER, {}, episodes=1, seed=0, max_steps=None, progress=False)
    with pytest.raises(InputError, match="kwargs"):
        evaluate(constant_policy(0), FLAPPER, {"no_such_arg": 1}, episodes=1, seed=0, max_steps=None,
                 progress=False)


# --- the CLI ----------------------------------------------------------------------------------------------


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    """A run folder as `vidimit learn` leaves it: policy.pt without env in its meta, config.json with it."""
    run = tmp_path / "run"
    run.mkdir()
    save_policy(run / "policy.pt", constant_policy(0), {})
    (run / "config.json").write_text(json.dumps({"env_id": FLAPPER, "env_kwargs": {}}))
    return run


def test_cli_json_is_one_object_on_stdout(run_dir: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "vidimit.cli", "evaluate", str(run_dir), "--episodes", "2", "--seed", "11", "--json"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1
    out = json.loads(lines[0])
    for key in ("episodes", "mean_return", "std_return", "mean_length"):
        assert key in out
    assert out["episodes"] == 2 and out["env_id"] == FLAPPER  # the env came from RUN/config.json
    direct = evaluate(constant_policy(0), FLAPPER, {}, episodes=2, seed=11, max_steps=None, progress=False)
    assert out["returns"] == direct.returns.tolist()


def test_cli_table(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", str(run_dir / "policy.pt"), "--env", FLAPPER, "--episodes", "1", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "return" in out and "length" in out and "score" in out


@pytest.mark.parametrize(
    "extra",
    [
        ["--env", "Nope-v0"],
        ["--env", "no_such_module:X-v0"],
        ["--env-kwargs", "=3"],
        ["--env-kwargs", "no_such_arg=1"],
        ["--episodes", "0"],
    ],
)
def test_cli_bad_flags_exit_2(run_dir: Path, extra: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", str(run_dir), "--quiet", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


def test_cli_bad_checkpoints_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00garbage")
    empty_run = tmp_path / "empty_run"
    empty_run.mkdir()
    for target in (tmp_path / "missing.pt", corrupt, empty_run):
        assert main(["evaluate", str(target), "--quiet"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(target.name) in err[0]


def test_cli_compare_side_by_side(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for a in (0, 1):
        save_policy(tmp_path / f"always{a}.pt", constant_policy(a), {"env_id": FLAPPER, "env_kwargs": {}})
    args = ["compare", str(tmp_path / "always0.pt"), str(tmp_path / "always1.pt"), "--expert", "--episodes", "1",
            "--max-steps", "200", "--json"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    names = [m["name"] for m in out["methods"]]
    assert names == ["expert", str(tmp_path / "always0.pt"), str(tmp_path / "always1.pt")]
    expert, never, always = out["methods"]
    assert expert["mean_length"] == 200 and expert["pct_of_expert"] == pytest.approx(100.0)
    assert never["mean_length"] in {never_flap_length(y) for y in range(247, 264)}  # any start height: 30..32
    assert never["pct_of_expert"] == pytest.approx(100 * never["mean_return"] / expert["mean_return"])
    assert always["action_rates"] == [0.0, 1.0]
    assert main(["compare", str(tmp_path / "always0.pt"), "--episodes", "1"]) == 0
    table = capsys.readouterr().out
    assert "method" in table and "always0.pt" in table
    assert main(["compare"]) == 2


@pytest.mark.parametrize("env_id, n_actions", [(FLAPPER, 2), ("vidimit/Catcher-v0", 3)])
def test_cli_compare_pairs_every_method_with_the_first_policy(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                              env_id: str, n_actions: int) -> None:
    """Every other row against the first RUN|POLICY (not the expert before it), episode by episode: against an
    oracle, each policy evaluated alone on the same seeds. A policy against itself is "cannot tell apart"."""
    paths = []
    for a in (0, n_actions - 1):
        paths.append(tmp_path / f"always{a}.pt")
        save_policy(paths[-1], constant_policy(a, n_actions), {"env_id": env_id, "env_kwargs": {}})
    args = ["compare", *map(str, paths), str(paths[0]), "--expert", "--episodes", "4", "--max-steps", "150"]
    assert main([*args, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["paired_against"] == str(paths[0])
    expert, first, other, again = out["methods"]
    assert "paired" not in first
    alone = [evaluate(constant_policy(a, n_actions), env_id, {}, episodes=4, seed=1000, max_steps=150,
                      progress=False).returns for a in (0, n_actions - 1)]
    for row, ret in ((other, alone[1]), (expert, np.asarray(expert["returns"]))):
        d = ret - alone[0]
        p = row["paired"]
        assert p["mean_diff"] == pytest.approx(d.mean()) and p["se"] == pytest.approx(d.std(ddof=1) / 2)
        assert (p["better"], p["equal"], p["worse"]) == ((d > 0).sum(), (d == 0).sum(), (d < 0).sum())
    assert again["paired"] == {"mean_diff": 0.0, "se": 0.0, "z": 0.0, "better": 0, "equal": 4, "worse": 0}
    assert main(args) == 0
    said = capsys.readouterr().out.splitlines()
    assert "vs the first" in said[1] and said[-1].startswith("paired: every method on the same 4 seeds")
    assert str(paths[0]) in said[-1].split("apart: ")[1].split(", ")  # itself: within the noise


def test_cli_rerun_save_writes_eval_recording(run_dir: Path) -> None:
    pytest.importorskip("vidimit.viewer")
    assert main(["evaluate", str(run_dir), "--episodes", "1", "--max-steps", "20", "--rerun", "save", "--quiet"]) == 0
    rrd = run_dir / "eval.rrd"  # beside learn's run.rrd, never over it
    assert rrd.is_file() and rrd.stat().st_size > 0
