"""The learn loop in-process: config round trip, presets, and determinism (same seed, same inferred actions and policy).
"""

from __future__ import annotations

import dataclasses
import io
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from vidimit.dynamics import DynamicsConfig
from vidimit.errors import InputError
from vidimit.explorer import ExplorerConfig
from vidimit.learn import LearnConfig, config_from_dict, config_to_dict, learn, preset
from vidimit.predictor import PredictorConfig

torch.set_num_threads(1)


def test_config_round_trip_and_presets():
    for name in ("default", "tiny"):
        cfg = preset(name, seed=3, env_kwargs={"theme": "night"})
        d = json.loads(json.dumps(config_to_dict(cfg)))
        assert config_from_dict(d) == cfg
    assert preset("default").budget_steps <= 50_000
    with pytest.raises(InputError):
        preset("huge")
    with pytest.raises(ValueError):
        config_from_dict({**config_to_dict(LearnConfig()), "no_such_field": 1})


@pytest.fixture(scope="module")
def one_video(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    r = subprocess.run([sys.executable, "-m", "vidimit.cli", "record", "--episodes", "1", "--seed", "7",
                        "--max-steps", "200", "--out", str(out), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out


def _micro(seed: int) -> LearnConfig:
    cfg = preset("tiny", seed=seed, budget_steps=600, steps_per_cycle=300)
    return dataclasses.replace(
        cfg, predictor=PredictorConfig(steps=10, eval_every=10, hidden=16),
        explorer=ExplorerConfig(learning_starts=100, buffer_size=600, eps_decay_steps=500, train_freq=8,
                                target_update_interval=100),
        dynamics=DynamicsConfig(steps=600))


def test_same_seed_same_inferred_actions_and_policy(one_video, tmp_path):
    from vidimit.policy import load_policy

    outs = []
    for k in range(2):
        run = tmp_path / f"run{k}"
        table = io.StringIO()
        s = learn([one_video], _micro(seed=5), run, progress=False, out=table)
        assert "inferred action rates" in table.getvalue()
        inf = np.load(run / "inferred" / "flapper_s0007.npz")
        pol, meta = load_policy(run / "policy.pt")
        frames = np.load(run / "tracks" / "flapper_s0007.npz")  # any fixed input will do for the policy check
        assert meta["env_id"] == "vidimit/Flapper-v0"
        stacks = np.random.default_rng(0).integers(0, 255, (8, 4, 80, 80), dtype=np.uint8)
        outs.append((inf["actions"], inf["confidence"], pol.logits(stacks), s["env_steps"], len(frames["found"])))
    a, b = outs
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert np.array_equal(a[2], b[2])
    assert a[3] == b[3] >= 600
    truth = np.load(one_video / "truth" / "flapper_s0007.npz")["actions"]
    assert len(a[0]) == len(truth) == a[4] - 1
