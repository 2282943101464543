"""--device: every stage trains where it is told and hands back a CPU model; without CUDA, --device cuda is one
line, exit 2, nothing written (learn and evaluate). The CUDA path itself runs in bench/bench_gpu.py where a GPU is."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _cli import ENV, one_line_exit_2
from test_parallel import _random_policy

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.dynamics import DynamicsConfig, train_dynamics
from vidimit.policy import PolicyConfig, save_policy, train_policy
from vidimit.predictor import PredictorConfig, train_predictor
from vidimit.types import Transitions

ROOT = Path(__file__).resolve().parents[1]
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA: bench/bench_gpu.py checks it")


def cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vidimit.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300, env=ENV)


@NO_CUDA
def test_device_cuda_without_cuda_is_one_line_and_writes_nothing(tmp_path):
    ck = tmp_path / "policy.pt"
    save_policy(ck, _random_policy(2, seed=1), meta={"env_id": "vidimit/Flapper-v0", "env_kwargs": {}})
    r = cli("evaluate", ck, "--episodes", "1", "--device", "cuda", "--rerun", "save", "--video", tmp_path / "v.mp4")
    one_line_exit_2(r)
    assert "--device cuda" in r.stderr
    r = cli("learn", ROOT / "recordings" / "catcher", "--env", "vidimit/Catcher-v0", "--out", tmp_path / "run",
            "--device", "cuda", "--preset", "tiny")
    one_line_exit_2(r)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.pt"]


def _all_on_cpu(module: torch.nn.Module) -> bool:
    return all(p.device.type == "cpu" for p in module.parameters())


def test_stages_take_a_device_and_hand_back_cpu_models_with_the_same_result():
    """device="cpu" given explicitly trains exactly what the default does, and each model comes back on the CPU
    (where the explorer's reward, inference and play call it step by step)."""
    rng = np.random.default_rng(0)
    phi = [np.cumsum(rng.normal(size=(60, 2)), 0).astype(np.float32) for _ in range(3)]
    frames = [rng.integers(0, 255, (60, 80, 80), dtype=np.uint8) for _ in range(3)]
    pcfg = PredictorConfig(steps=6, eval_every=3, hidden=8, chunk=20, burn_in=4)
    a = train_predictor(phi, frames, pcfg, 0, names=("x", "y"))
    b = train_predictor(phi, frames, pcfg, 0, names=("x", "y"), device="cpu")
    assert _all_on_cpu(b.net)
    np.testing.assert_array_equal(a.predict_sequence(phi[0], frames[0]), b.predict_sequence(phi[0], frames[0]))

    N = 200
    x = rng.normal(size=(N, 2)).astype(np.float32)
    act = rng.integers(0, 2, N)
    tr = Transitions(phi=x, actions=act, next_phi=x + np.where(act[:, None] == 1, 1.0, -1.0).astype(np.float32),
                     reward=np.zeros(N, np.float32))
    dcfg = DynamicsConfig(steps=20)
    fa = train_dynamics(tr, dcfg, 0, names=("x", "y"), n_actions=2)
    fb = train_dynamics(tr, dcfg, 0, names=("x", "y"), n_actions=2, device="cpu")
    assert _all_on_cpu(fb.net)
    np.testing.assert_array_equal(fa.predict(x, act), fb.predict(x, act))

    acts = [rng.integers(0, 2, 59) for _ in range(3)]
    cfg = PolicyConfig(channels=(4, 8, 8), hidden=16, epochs=1)
    pa = train_policy(frames, acts, None, 2, cfg, seed=0)
    pb = train_policy(frames, acts, None, 2, cfg, seed=0, device="cpu")
    assert _all_on_cpu(pb.model)
    stacks = np.stack([frames[0][i:i + 4] for i in range(5)])
    np.testing.assert_array_equal(pa.logits(stacks), pb.to("cpu").logits(stacks))
