"""End to end on the second game: Catcher's lagging controls through `vidimit learn` (the real CLI, tiny preset).
The test reads truth/ to score the inferred actions; `learn` itself never does.

The game is Catcher as a third party might ship it (tests/shifted_actions.py: its actions are -1, 0, 1,
`Discrete(3, start=-1)`, not vidimit's indices 0..2), through record, learn and evaluate."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from _cli import ENV as _ENV
from shifted_actions import CATCHER_ID

HERE = Path(__file__).resolve().parent
ENV = {**_ENV, "PYTHONPATH": f"{HERE}:{_ENV.get('PYTHONPATH', '')}"}  # the game is a user's module

VIDIMIT = [sys.executable, "-m", "vidimit.cli"]


def test_learn_on_catcher_finds_the_lag_and_decodes_the_actions(tmp_path):
    rec, run = tmp_path / "rec", tmp_path / "run"
    r = subprocess.run([*VIDIMIT, "record", "--env", CATCHER_ID, "--episodes", "2", "--seed", "20", "--max-steps",
                        "400", "--out", str(rec), "--quiet"], capture_output=True, text=True, env=ENV, timeout=300)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([*VIDIMIT, "learn", str(rec), "--env", CATCHER_ID, "--preset", "tiny", "--out", str(run),
                        "--rerun", "off", "--quiet"], capture_output=True, text=True, env=ENV, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert any("f sees 1 previous action" in ln for ln in r.stderr.splitlines()), r.stderr[-2000:]
    s = json.loads((run / "summary.json").read_text())
    assert s["dynamics_history"] == 1 and s["merged_actions"] == []
    # inference settled (tests/test_unsettled.py: the line when it does not)
    assert s["inference_last_changed_fraction"] < 0.01 and "still changing" not in r.stderr
    eq = n = 0
    for truth in sorted((rec / "truth").glob("*.npz")):
        z = np.load(truth)
        t = np.load(run / "tracks" / truth.name)
        # the built-in detector follows the paddle, not the floor band of its colour
        assert np.mean(np.linalg.norm(t["pos_px"] - z["pos_px"], axis=1) <= 2.0) >= 0.99
        a = np.load(run / "inferred" / truth.name)["actions"]
        eq, n = eq + int((a == z["actions"]).sum()), n + len(a)
    assert eq / n >= 0.95
    # the learned policy plays the env in its own actions (an unshifted index 2 would be refused there)
    r = subprocess.run([*VIDIMIT, "evaluate", str(run), "--episodes", "2", "--max-steps", "100", "--json"],
                       capture_output=True, text=True, env=ENV, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["env_id"] == CATCHER_ID and out["episodes"] == 2 and sum(out["lengths"]) > 0
