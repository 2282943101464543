"""A clone that cannot predict its held-out video's actions better than chance is told of in one line (learn's
`clone_chance_warning`), on two games: with the expert's frames and true actions the clone is well above chance
(Flapper 0.67 against the line's 0.55, Catcher 0.55 against 0.40) and nothing is said; with the same actions on
frames that show nothing it is at chance, and the line says so. CartPole, where a clone failed this way (the pole
a pixel wide at 80x80), costs minutes to clone (BENCHMARKS.md, Sessions 22-23)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _cli import record

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.baselines import load_frames80
from vidimit.learn import clone_chance_warning
from vidimit.policy import PolicyConfig, train_policy
from vidimit.video import list_videos


@pytest.mark.parametrize("env_id, n_actions, n_videos, steps", [("vidimit/Flapper-v0", 2, 3, 500),
                                                              ("vidimit/Catcher-v0", 3, 2, 400)])
def test_a_clone_at_chance_is_told_of_and_a_real_one_is_not(env_id, n_actions, n_videos, steps, tmp_path):
    record(tmp_path / "rec", env_id, n_videos, 3, steps)
    videos = list_videos([str(tmp_path / "rec")])
    frames = [load_frames80(v) for v in videos]
    actions = [np.load(tmp_path / "rec" / "truth" / f"{v.stem}.npz")["actions"].astype(np.int64) for v in videos]
    cfg = dataclasses.replace(PolicyConfig(), epochs=8, val_fraction=0.4)
    real = train_policy(frames, actions, None, n_actions, cfg, seed=0)
    blind = train_policy([np.zeros_like(f) for f in frames], actions, None, n_actions, cfg, seed=0)
    assert real.stats.n_val >= 100 and blind.stats.n_val >= 100
    assert clone_chance_warning(real.stats, n_actions) is None, real.stats
    line = clone_chance_warning(blind.stats, n_actions)
    assert line is not None and "no better than chance" in line and f"chance {1 / n_actions:.2f}" in line, blind.stats
    assert "\n" not in line
    short = dataclasses.replace(blind.stats, n_val=50)  # too few held-out frames to say
    assert clone_chance_warning(short, n_actions) is None
