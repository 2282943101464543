"""--ray (the optional extra vidimit[ray]): the same per-video detection and per-episode evaluation as Ray tasks on a
local Ray instance (ray.init(num_cpus=2)) give the in-process results, on both built-in games; `--ray auto` through
the CLI; Ray missing or an address where nothing answers is one line, exit 2, nothing written; the default install
does not pull Ray in. The Makefile installs the extra, so these run in `make test`."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _cli import ENV, one_line_exit_2
from test_parallel import GAMES, _random_policy, cli

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.detectors import make_detector
from vidimit.evaluate import evaluate
from vidimit.expert_data import VideoJob, detect_one
from vidimit.parallel import Engine, pmap
from vidimit.policy import save_policy

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def local_ray():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module", params=sorted(GAMES))
def rec(request, tmp_path_factory) -> tuple[str, Path]:
    game = request.param
    out = tmp_path_factory.mktemp(f"ray-rec-{game}") / game
    r = cli("record", "--env", GAMES[game], "--episodes", "3", "--seed", "8", "--max-steps", "120", "--out", out,
            "--quiet")
    assert r.returncode == 0, r.stderr
    return GAMES[game], out


def test_ray_tasks_detect_the_tracks_of_one_process(rec, local_ray):
    env_id, videos = rec
    det = make_detector(None, env_id)
    jobs = [VideoJob(i, p, det) for i, p in enumerate(sorted(videos.glob("*.mp4")))]
    here = pmap(detect_one, jobs, Engine(1), progress=False)
    on_ray = pmap(detect_one, jobs, Engine(ray="auto"), progress=False)
    assert [r.index for r in on_ray] == [0, 1, 2]
    for a, b in zip(here, on_ray, strict=True):
        assert a.track.found.mean() > 0.95
        np.testing.assert_array_equal(a.track.pos_px, b.track.pos_px)
        np.testing.assert_array_equal(a.track.found, b.track.found)


@pytest.mark.parametrize("env_id,n_actions", [("vidimit/Flapper-v0", 2), ("vidimit/Catcher-v0", 3)])
def test_ray_tasks_play_the_episodes_of_one_process(env_id, n_actions, local_ray):
    pol = _random_policy(n_actions, seed=6)
    here = evaluate(pol, env_id, {}, episodes=3, seed=70, max_steps=100, progress=False, engine=Engine(1))
    on_ray = evaluate(pol, env_id, {}, episodes=3, seed=70, max_steps=100, progress=False, engine=Engine(ray="auto"))
    for k in ("returns", "lengths", "truncated", "action_counts"):
        np.testing.assert_array_equal(getattr(here, k), getattr(on_ray, k), err_msg=k)
    assert len(set(here.lengths.tolist())) > 1 or (here.action_counts > 0).sum() >= 2  # not all the same episode


def test_refine_episodes_as_ray_tasks_refine_as_one_process(local_ray):
    """learn --ray: refine's play and selection episodes as Ray tasks, each worker its own env (EnvMaker). One game
    (Catcher: lives, so marks too); the two games' equality is tests/test_refine_workers.py's, on worker processes,
    through the same run_episode."""
    from _expert_play import tiny_clone, weights

    from vidimit.explorer import make_env
    from vidimit.refine import EnvMaker, RefineConfig, refine_policy

    env_id = "vidimit/Catcher-v0"
    pol, frames, actions = tiny_clone(env_id, 3)
    cfg = RefineConfig(env_steps=2_500, rounds=1, play_episodes=3, select_episodes=3, max_episode_steps=150,
                       epochs=1.0, extend_to=1.0)
    here = refine_policy(pol, make_env(env_id), frames, actions, None, cfg, seed=2, progress=False)
    on_ray = refine_policy(pol, make_env(env_id), frames, actions, None, cfg, seed=2, progress=False,
                           engine=Engine(ray="auto"), env_maker=EnvMaker(env_id))
    assert on_ray.played_in == "Ray (local instance)" and here.played_in == "in process"
    assert on_ray.rounds == here.rounds and len(here.rounds) == 2 and here.rounds[1]["branch_tries"] > 0
    sa, sb = weights(here.policy), weights(on_ray.policy)
    assert all(np.array_equal(sa[k], sb[k]) for k in sa)


def test_detect_cli_ray_auto_writes_the_tracks_of_one_worker(tmp_path):
    """`--ray auto` in its own process starts a local Ray instance, runs the videos there and shuts it down."""
    videos = tmp_path / "v"
    r = cli("record", "--env", "vidimit/Catcher-v0", "--episodes", "2", "--seed", "2", "--max-steps", "100",
            "--out", videos, "--quiet")
    assert r.returncode == 0, r.stderr
    for flag in (["--workers", "1"], ["--ray", "auto"]):
        out = tmp_path / flag[1]
        r = cli("detect", videos, "--env", "vidimit/Catcher-v0", "--out", out, "--quiet", *flag)
        assert r.returncode == 0, r.stderr
    assert "Ray (local instance)" in r.stdout, r.stdout
    for p in sorted((tmp_path / "1").glob("*.npz")):
        a, b = np.load(p), np.load(tmp_path / "auto" / p.name)
        np.testing.assert_array_equal(a["pos_px"], b["pos_px"])


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # nothing listens there once closed


def _policy(tmp_path: Path) -> Path:
    ck = tmp_path / "policy.pt"
    save_policy(ck, _random_policy(2, seed=1), meta={"env_id": "vidimit/Flapper-v0", "env_kwargs": {}})
    return ck


def test_unreachable_ray_address_is_one_line_and_writes_nothing(tmp_path):
    addr = f"127.0.0.1:{_closed_port()}"
    ck = _policy(tmp_path)
    videos = ROOT / "recordings" / "catcher"
    for args in (["detect", videos, "--env", "vidimit/Catcher-v0", "--out", tmp_path / "tracks"],
                 ["learn", videos, "--env", "vidimit/Catcher-v0", "--out", tmp_path / "run", "--preset", "tiny"],
                 ["evaluate", ck, "--episodes", "2", "--rerun", "save"]):
        r = cli(*args, "--ray", addr, "--quiet")
        one_line_exit_2(r)
        assert addr in r.stderr and "ray start --head" in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.pt"]


def test_ray_not_installed_is_one_line_and_writes_nothing(tmp_path):
    """Ray hidden from the import system (sys.modules['ray'] = None), as on a default install."""
    ck = _policy(tmp_path)
    code = ("import sys; sys.modules['ray'] = None; from vidimit.cli import main; "
            "sys.exit(main(sys.argv[1:]))")
    for args in (["detect", str(ROOT / "recordings" / "catcher"), "--env", "vidimit/Catcher-v0", "--out",
                  str(tmp_path / "tracks")],
                 ["learn", str(ROOT / "recordings" / "catcher"), "--out", str(tmp_path / "run")],
                 ["evaluate", str(ck), "--rerun", "save"]):
        r = subprocess.run([sys.executable, "-c", code, *args, "--ray", "auto"], capture_output=True, text=True,
                           timeout=300, env=ENV)
        one_line_exit_2(r)
        assert "pip install 'vidimit[ray]'" in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.pt"]


def test_ray_is_an_optional_extra_not_a_default_dependency():
    import tomllib

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not any(d.lower().startswith("ray") for d in meta["dependencies"])
    assert any(d.lower().startswith("ray") for d in meta["optional-dependencies"]["ray"])
    assert "ray" in (ROOT / "Makefile").read_text().split("pip install -q -e '.[")[1].split("]")[0].split(",")
    # and the default command path imports no Ray
    r = subprocess.run([sys.executable, "-c", "import sys, vidimit.cli, vidimit.parallel, vidimit.expert_data, "
                        "vidimit.evaluate; print('ray' in sys.modules)"], capture_output=True, text=True, env=ENV)
    assert r.stdout.strip() == "False", r.stderr
