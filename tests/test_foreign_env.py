"""vidimit on a game it has never seen: a classic-FlapPyBird-style env defined outside vidimit
(tests/classic_flappy.py: pygame-rotated sprite blitted by its corner, other art and frame size, its own
expert), used only through the CLI as `--env classic_flappy:Classic-v0` with its sprite PNGs."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
ENV = "classic_flappy:Classic-v0"


def _vidimit(*args, timeout=600):
    env = {**os.environ, "PYTHONPATH": f"{HERE}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    return subprocess.run([sys.executable, "-m", "vidimit.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    import cv2

    sys.path.insert(0, str(HERE))
    import classic_flappy

    d = tmp_path_factory.mktemp("foreign")
    pngs = []
    for w in range(3):  # the user gives vidimit the game's sprites, nothing else
        p = d / f"bird{w}.png"
        cv2.imwrite(str(p), cv2.cvtColor(classic_flappy.sprite(w), cv2.COLOR_RGBA2BGRA))
        pngs.append(str(p))
    rec, run = d / "rec", d / "run"
    r = _vidimit("record", "--env", ENV, "--episodes", "2", "--seed", "0", "--max-steps", "200", "--out", str(rec),
                 "--quiet")
    assert r.returncode == 0, r.stderr
    r = _vidimit("learn", str(rec), "--env", ENV, "--detector", "template:" + ",".join(pngs), "--preset", "tiny",
                 "--steps", "1500", "--out", str(run), "--seed", "0", "--rerun", "off", "--quiet")
    assert r.returncode == 0, r.stderr[-3000:]
    return rec, run


def test_learns_the_unseen_game_from_its_videos_and_sprites(learned):
    rec, run = learned
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["env_id"] == ENV
    # the detector saw pygame's corner-anchored rotation, and phi follows the corner (the physics), not the centre
    assert cfg["phi"]["anchor"] == "topleft"
    s = json.loads((run / "summary.json").read_text())
    assert s["detector_found_fraction"] >= 0.99
    truths = sorted((rec / "truth").glob("*.npz"))
    true_a = np.concatenate([np.load(f)["actions"] for f in truths])
    inf_a = np.concatenate([np.load(run / "inferred" / f.name)["actions"] for f in truths])
    flaps = true_a == 1
    assert np.mean(inf_a == true_a) >= 0.98 and np.mean(inf_a[flaps] == 1) >= 0.9, (inf_a[flaps], true_a.mean())


def test_evaluate_plays_the_run_in_the_unseen_env(learned):
    _, run = learned
    r = _vidimit("evaluate", str(run), "--episodes", "2", "--max-steps", "60", "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["env_id"] == ENV and out["episodes"] == 2 and 0 < out["mean_length"] <= 60


def test_videos_of_another_size_than_the_env_are_warned_about(learned, tmp_path):
    """Flapper videos (288x512) with the unseen env (256x448): learn says so in one line before it starts."""
    import vidimit.envs  # noqa: F401
    from vidimit.envs import make_env
    from vidimit.envs.experts import get_expert
    from vidimit.record import run_episode
    from vidimit.video import VideoWriter

    env = make_env("vidimit/Flapper-v0")
    with VideoWriter(tmp_path / "v" / "flap.mp4", 30, (288, 512)) as w:
        run_episode(env, get_expert("vidimit/Flapper-v0", env), 0, 40, on_frame=w.write)
    env.close()
    r = _vidimit("learn", str(tmp_path / "v"), "--env", ENV, "--detector", "flapper", "--preset", "tiny",
                 "--steps", "200", "--out", str(tmp_path / "run"), "--rerun", "off", "--quiet", timeout=300)
    warn = [ln for ln in r.stderr.splitlines() if "warning" in ln]
    assert len(warn) == 1 and "288x512" in warn[0] and "256x448" in warn[0], r.stderr[-2000:]
