"""End to end through the CLI: record expert videos, `learn --preset tiny`, `evaluate --json`; bad input; Ctrl-C
and --resume. The tests read truth/ to score the inferred actions; `learn` itself never does."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from _cli import cli, interrupt_cli, one_line_exit_2, record


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "flapper"
    record(out, "vidimit/Flapper-v0", episodes=2, seed=3, max_steps=300)
    assert len(list(out.glob("*.mp4"))) == 2 and len(list((out / "truth").glob("*.npz"))) == 2
    return out


@pytest.fixture(scope="module")
def run(rec, tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """`learn --preset tiny` (2 cycles of 1000 steps), Ctrl-C'd (SIGINT) after its first cycle, then --resume'd.

    One learn serves every test here (the suite's time budget); tests/test_learn.py runs uninterrupted ones.
    """
    run_dir = tmp_path_factory.mktemp("runs") / "tiny"
    state = run_dir / "state.json"
    rc, err = interrupt_cli(["learn", rec, "--preset", "tiny", "--out", run_dir, "--seed", "0", "--quiet"],
                            lambda: state.is_file() and json.loads(state.read_text()).get("cycle", 0) >= 1)
    assert rc == 130, err[-2000:]
    assert "interrupted" in err
    # What Ctrl-C left: the first cycle complete, the second not started as far as the files go.
    st = json.loads(state.read_text())
    assert st["cycle"] == 1 and not st["done"] and st["env_steps"] == 1000
    assert (run_dir / "dynamics.pt").is_file() and (run_dir / "checkpoint" / "replay.npz").is_file()
    assert not (run_dir / "summary.json").exists() and not (run_dir / "policy.pt").exists()
    assert len(list((run_dir / "inferred").glob("*.npz"))) == 2
    r = cli("learn", "--resume", str(run_dir), "--quiet")
    return run_dir, r


def _agreement(run_dir: Path, rec: Path) -> float:
    eq, n = 0, 0
    for truth in sorted((rec / "truth").glob("*.npz")):
        true_a = np.load(truth)["actions"]
        inf = np.load(run_dir / "inferred" / truth.name)
        assert inf["actions"].shape == true_a.shape and inf["confidence"].shape == true_a.shape
        eq, n = eq + int((inf["actions"] == true_a).sum()), n + len(true_a)
    return eq / n


def test_learn_interrupted_and_resumed_leaves_a_complete_run_folder(run, rec):
    run_dir, r = run
    assert r.returncode == 0, r.stderr[-3000:]
    for name in ("config.json", "predictor.pt", "dynamics.pt", "policy.pt", "metrics.jsonl", "summary.json",
                 "state.json", "run.rrd", "run-resumed.rrd"):
        assert (run_dir / name).is_file(), name
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["env_id"] == "vidimit/Flapper-v0" and cfg["env_kwargs"] == {} and cfg["seed"] == 0
    assert cfg["phi"]["anchor"] in ("centre", "topleft")  # resolved, not "auto"
    assert sorted(p.name for p in (run_dir / "tracks").glob("*.npz")) == sorted(
        p.stem + ".npz" for p in rec.glob("*.mp4"))
    assert {p.stem for p in (run_dir / "plots").glob("*.png")} >= {"predictor", "dynamics", "explorer", "inference"}
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    metrics = {row["metric"] for row in rows}
    assert all("/" in m for m in metrics)
    assert {"predictor/val_error_px", "dynamics/loss", "explorer/td_loss", "inference/changed_fraction"} <= metrics
    s = json.loads((run_dir / "summary.json").read_text())
    for key in ("env_steps", "wall_seconds", "predictor_val_error", "seed", "inferred_flap_rate"):
        assert key in s, key
    # SB3 collects whole train_freq (8) blocks, so a budget may be overshot by a few steps
    assert 2000 <= s["env_steps"] < 2008 and s["cycles"] == 2 and s["resumed"]
    assert s["seed"] == 0 and np.isfinite(s["predictor_val_error"])
    assert "inferred action rates" in r.stdout  # the summary table
    # inference settled (tests/test_unsettled.py: the line when it does not)
    assert s["inference_last_changed_fraction"] < 0.01 and "still changing" not in r.stderr
    assert 1 <= s["video_level_offset"] <= 8  # the mp4's darker frames (tests/test_levels.py)
    # The point of it all: the actions inferred from the videos alone match the expert's.
    assert _agreement(run_dir, rec) >= 0.98


def test_evaluate_json_on_the_run(run):
    run_dir, r = run
    assert r.returncode == 0
    e = cli("evaluate", str(run_dir), "--episodes", "2", "--max-steps", "60", "--json", "--quiet")
    assert e.returncode == 0, e.stderr[-2000:]
    res = json.loads(e.stdout)
    assert res["episodes"] == 2 and {"mean_return", "std_return", "mean_length"} <= set(res)


def test_compare_adds_the_model_free_baselines(run):
    """`compare RUN --dqn-estimated --dqn-true`: the run's own explorer (its env steps as in summary.json) and a DQN
    trained on the true reward with the run's explorer settings; both greedy, so a second call plays the same."""
    run_dir, r = run
    assert r.returncode == 0
    steps = json.loads((run_dir / "summary.json").read_text())["env_steps"]
    args = ("compare", str(run_dir), "--dqn-estimated", "--dqn-true", "--dqn-steps", "400", "--episodes", "2",
            "--max-steps", "80", "--json")
    outs = []
    for _ in range(2):
        c = cli(*args)
        assert c.returncode == 0, c.stderr[-2000:]
        outs.append({m["name"]: m for m in json.loads(c.stdout)["methods"]})
    names = list(outs[0])
    assert names == [f"dqn-estimated ({steps} steps)", "dqn-true (400 steps)", str(run_dir)]
    for name in names:
        a, b = outs[0][name], outs[1][name]
        assert a["lengths"] == b["lengths"] and a["action_rates"] == b["action_rates"], name
        assert 1 <= a["mean_length"] <= 80


def test_bad_input_is_one_line_and_loses_nothing(run, rec, tmp_path):
    run_dir, r = run
    assert r.returncode == 0
    before = {p: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()}
    one_line_exit_2(cli("learn", str(rec), "--out", str(run_dir), "--quiet"))  # existing run, no --resume
    assert {p: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()} == before
    one_line_exit_2(cli("learn", str(rec), "--env", "Pendulum-v1", "--out", str(tmp_path / "a"), "--quiet"))
    one_line_exit_2(cli("learn", str(rec), "--env-kwargs", "nonsense", "--out", str(tmp_path / "b"), "--quiet"))
    one_line_exit_2(cli("learn", str(rec), "--env-kwargs", "no_such_arg=1", "--out", str(tmp_path / "c"),
                         "--quiet"))
    one_line_exit_2(cli("learn", str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "d"), "--quiet"))
    # a detector that finds nothing in the videos (a sprite no frame shows)
    import cv2

    sprite = np.zeros((21, 21, 4), np.uint8)
    sprite[..., 3] = 255
    sprite[::2, ::2, :3] = (255, 0, 255)
    sprite[1::2, 1::2, :3] = (0, 255, 0)
    cv2.imwrite(str(tmp_path / "odd.png"), sprite)
    r2 = cli("learn", str(rec), "--detector", f"template:{tmp_path / 'odd.png'}", "--out", str(tmp_path / "e"),
             "--quiet", "--rerun", "off")
    one_line_exit_2(r2)
    assert "found" in r2.stderr
    for d in "abcde":
        assert not (tmp_path / d).exists()
    # --resume of something that is not a run, or of a run whose checkpoint is corrupt
    one_line_exit_2(cli("learn", "--resume", str(tmp_path / "nowhere")))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text((run_dir / "config.json").read_text())
    (broken / "tracks").mkdir()
    for p in (run_dir / "tracks").glob("*.npz"):
        (broken / "tracks" / p.name).write_bytes(p.read_bytes())
    (broken / "predictor.pt").write_bytes(b"garbage")
    one_line_exit_2(cli("learn", "--resume", str(broken), "--quiet", "--rerun", "off"))
    assert (broken / "predictor.pt").read_bytes() == b"garbage"
    # a setting beside --resume: the line names the flag the user gave (not the --set it becomes)
    r3 = cli("learn", "--resume", str(run_dir), "--frame-stride", "2", "--quiet")
    one_line_exit_2(r3)
    assert "drop --frame-stride" in r3.stderr and "--set" not in r3.stderr
    assert {p: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()} == before


def test_resume_of_a_finished_run_only_rebuilds_the_summary(run):
    run_dir, r = run
    assert r.returncode == 0
    policy = (run_dir / "policy.pt").read_bytes()
    r2 = cli("learn", "--resume", str(run_dir), "--quiet", "--rerun", "off")
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert (run_dir / "policy.pt").read_bytes() == policy
    assert json.loads((run_dir / "summary.json").read_text())["cycles"] == 2
