"""Cycles that end on the --steps budget while the inferred actions still change are told of in one line (learn's
`unsettled_warning`), on two games: gymnasium's CartPole (tests/cartpole_user.py, a push moves the cart by under
half a pixel) changes 7.5% of its actions in the tiny preset's second cycle, and Catcher with 100-step cycles 25%.
Flapper's and Catcher's tiny runs settle (under 1%), and tests/test_e2e_learn.py and tests/test_e2e_catcher.py
check that they say nothing."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
from _cli import ENV, cli, record

from vidimit.learn import UNSETTLED_WARN, unsettled_warning

TESTS = os.path.dirname(os.path.abspath(__file__))


def test_the_rule_needs_two_cycles_and_no_convergence():
    assert unsettled_warning(False, [(1, 1.0)]) is None  # one cycle: nothing to compare with
    assert unsettled_warning(True, [(1, 1.0), (2, 0.5)]) is None
    assert unsettled_warning(False, [(1, 1.0), (2, UNSETTLED_WARN / 2)]) is None
    line = unsettled_warning(False, [(1, 1.0), (2, 0.5), (3, 0.075)])
    assert line is not None and "7.5%" in line and "cycle 3" in line and "--steps" in line and "\n" not in line


@pytest.mark.parametrize("game", ["cartpole", "catcher"])
def test_actions_still_changing_at_the_budget_are_told_of(game, tmp_path):
    env = {**ENV, "PYTHONPATH": os.pathsep.join([TESTS, os.environ.get("PYTHONPATH", "")])}
    rec, run = tmp_path / "rec", tmp_path / "run"
    if game == "cartpole":
        env_id = "cartpole_user:Cart-v0"
        r = cli("record", "--env", env_id, "--episodes", 2, "--seed", 0, "--max-steps", 300, "--out", rec,
                "--quiet", env=env)
        assert r.returncode == 0, r.stderr
        sprite = np.zeros((31, 51, 4), np.uint8)  # gymnasium's cart: a black 50x30 box
        sprite[..., 3] = 255
        cv2.imwrite(str(tmp_path / "cart.png"), sprite)
        extra = ["--detector", f"template:{tmp_path / 'cart.png'}"]
    else:
        env_id = "vidimit/Catcher-v0"
        record(rec, env_id, 2, 20, 400)
        extra = ["--steps", "200", "--set", "steps_per_cycle=100"]  # f from 100 random steps a cycle
    r = cli("learn", rec, "--env", env_id, "--preset", "tiny", "--refine-steps", 0, "--out", run, "--seed", 0,
            "--rerun", "off", "--quiet", *extra, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((run / "summary.json").read_text())
    rows = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    last = [row["value"] for row in rows if row["metric"] == "inference/changed_fraction"][-1]
    assert not s["converged"] and s["inference_last_changed_fraction"] == pytest.approx(last)
    assert last >= UNSETTLED_WARN, last
    lines = [ln for ln in r.stderr.splitlines() if "still changing" in ln]
    assert len(lines) == 1 and f"{100 * last:.1f}% of the expert's steps" in lines[0], r.stderr[-2000:]
