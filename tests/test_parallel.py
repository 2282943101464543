"""vidimit.parallel (--workers N): per-video detection and per-episode evaluation over worker processes give the
results of one worker, in input order, on both built-in games; bad --workers / --ray is one line, exit 2, nothing
written. The videos come from the project's own env and scripted expert (`vidimit record`)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from _cli import cli as run_cli
from _cli import one_line_exit_2, record

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.detectors import make_detector
from vidimit.errors import InputError
from vidimit.evaluate import evaluate
from vidimit.expert_data import VideoJob, detect_one, load_experts
from vidimit.parallel import Engine, default_workers, make_engine, pmap
from vidimit.phi import PhiConfig
from vidimit.policy import CnnPolicy, PolicyConfig, TrainedPolicy, save_policy

GAMES = {"flapper": "vidimit/Flapper-v0", "catcher": "vidimit/Catcher-v0"}


def cli(*args: object, timeout: float = 600) -> subprocess.CompletedProcess:
    return run_cli(*args, timeout=timeout)


@pytest.fixture(scope="module", params=sorted(GAMES))
def rec(request, tmp_path_factory) -> tuple[str, Path]:
    """3 short expert videos of each game, of different lengths (so a result out of order shows)."""
    game = request.param
    out = tmp_path_factory.mktemp(f"rec-{game}") / game
    record(out, GAMES[game], episodes=3, seed=5, max_steps=150)
    return GAMES[game], out


def _track_arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_detect_cli_with_two_workers_writes_the_tracks_of_one(rec, tmp_path):
    env_id, videos = rec
    outs = {}
    for n in (1, 2):
        out = tmp_path / f"w{n}"
        r = cli("detect", videos, "--env", env_id, "--out", out, "--workers", n, "--quiet")
        assert r.returncode == 0, r.stderr
        assert ("2 worker processes" in r.stdout) == (n == 2), r.stdout
        outs[n] = {p.name: _track_arrays(p) for p in sorted(out.glob("*.npz"))}
    assert sorted(outs[1]) == sorted(p.stem + ".npz" for p in videos.glob("*.mp4")) == sorted(outs[2])
    for name, a in outs[1].items():
        b = outs[2][name]
        assert sorted(a) == sorted(b)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}:{k}")
        truth = np.load(videos / "truth" / name)["pos_px"]
        n = min(len(truth), len(a["pos_px"]))
        assert np.mean(np.linalg.norm(a["pos_px"][:n] - truth[:n], axis=1) <= 2) > 0.95  # a real detection


def test_learn_detection_stage_is_the_same_on_two_workers_and_in_input_order(rec, tmp_path):
    env_id, videos = rec
    paths = sorted(videos.glob("*.mp4"))
    det = make_detector(None, env_id)
    got = {}
    for n in (1, 2):
        run = tmp_path / f"run{n}"
        experts, phi_cfg = load_experts(paths, det, PhiConfig(), run / "tracks", progress=False, frames_dir=run,
                                        engine=Engine(workers=n))
        got[n] = (experts, phi_cfg)
        assert [e.stem for e in experts] == [p.stem for p in paths]
        for e in experts:
            assert Path(e.track.source).name == e.path.name  # each track is its own video's
            assert isinstance(e.frames80, np.memmap) and Path(e.frames80.filename).parent == run / "frames"
            assert len(e.frames80) == len(e.track) and e.frames80.dtype == np.uint8
    (e1, c1), (e2, c2) = got[1], got[2]
    assert c1 == c2
    for a, b in zip(e1, e2, strict=True):
        np.testing.assert_array_equal(a.track.pos_px, b.track.pos_px)
        np.testing.assert_array_equal(a.phi.values, b.phi.values)
        np.testing.assert_array_equal(np.asarray(a.frames80), np.asarray(b.frames80))


def test_every_video_starts_from_the_detector_as_built(rec):
    """The tracks do not depend on which videos came before (so not on how they are spread over workers)."""
    env_id, videos = rec
    paths = sorted(videos.glob("*.mp4"))
    det = make_detector(None, env_id)
    forward = pmap(detect_one, [VideoJob(i, p, det) for i, p in enumerate(paths)])
    backward = pmap(detect_one, [VideoJob(i, p, det) for i, p in reversed(list(enumerate(paths)))])[::-1]
    for a, b in zip(forward, backward, strict=True):
        assert a.index == b.index
        np.testing.assert_array_equal(a.track.pos_px, b.track.pos_px)


def _random_policy(n_actions: int, seed: int, env_id: str | None = None) -> TrainedPolicy:
    """An untrained CNN whose greedy action depends on the frames: its bias puts the median frame of a random
    episode of `env_id` on the decision boundary, so it takes more than one action and episodes differ."""
    from vidimit.explorer import make_env, render_rgb
    from vidimit.frames import FrameStacker

    torch.manual_seed(seed)
    cfg = PolicyConfig(channels=(4, 8, 8), hidden=16)
    pol = TrainedPolicy(CnnPolicy(n_actions, cfg.channels, cfg.hidden), np.zeros(n_actions, np.float32), cfg)
    env_id = env_id or ("vidimit/Flapper-v0" if n_actions == 2 else "vidimit/Catcher-v0")
    env = make_env(env_id, {})
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    st = FrameStacker()
    stacks = [st.reset(render_rgb(env, env_id))]
    for _ in range(60):
        _, _, term, trunc, _ = env.step(int(rng.integers(n_actions)))
        stacks.append(st.push(render_rgb(env, env_id)))
        if term or trunc:
            break
    env.close()
    logits = pol.logits(np.stack(stacks))
    return TrainedPolicy(pol.model, (-np.median(logits, axis=0)).astype(np.float32), cfg)


@pytest.mark.parametrize("env_id,n_actions", [("vidimit/Flapper-v0", 2), ("vidimit/Catcher-v0", 3)])
def test_evaluate_with_two_workers_plays_the_episodes_of_one(env_id, n_actions):
    pol = _random_policy(n_actions, seed=3)
    one = evaluate(pol, env_id, {}, episodes=4, seed=50, max_steps=120, progress=False, engine=Engine(1))
    two = evaluate(pol, env_id, {}, episodes=4, seed=50, max_steps=120, progress=False, engine=Engine(2))
    for k in ("returns", "lengths", "truncated", "action_counts"):
        np.testing.assert_array_equal(getattr(one, k), getattr(two, k), err_msg=k)
    assert (one.action_counts > 0).sum() >= 2  # the policy really acts on what it sees
    # episode i is seed 50 + i whatever the engine: each matches a one-episode run at that seed
    for i in range(4):
        alone = evaluate(pol, env_id, {}, episodes=1, seed=50 + i, max_steps=120, progress=False)
        assert alone.returns[0] == two.returns[i] and alone.lengths[0] == two.lengths[i]


def test_evaluate_cli_workers_same_json(tmp_path):
    import json

    ck = tmp_path / "policy.pt"
    save_policy(ck, _random_policy(2, seed=4), meta={"env_id": "vidimit/Flapper-v0", "env_kwargs": {}})
    res = {}
    for n in (1, 2):
        r = cli("evaluate", ck, "--episodes", "3", "--max-steps", "80", "--json", "--quiet", "--workers", n)
        assert r.returncode == 0, r.stderr
        res[n] = json.loads(r.stdout)
    for k in ("returns", "lengths", "action_rates", "truncated"):
        assert res[1][k] == res[2][k], k


def _only_in_the_parent(x: int) -> int:
    import multiprocessing

    if multiprocessing.parent_process() is not None:  # a worker process
        raise InputError("not in the parent")
    return x


def test_fails_there_reports_what_a_worker_raises_and_keeps_the_held_pool():
    from vidimit import parallel
    from vidimit.parallel import fails_there

    assert fails_there(_only_in_the_parent, 1, Engine(1)) is None  # in process: nothing to probe
    engine = Engine(2)
    with parallel.held(engine):
        pool = parallel._HELD[0]
        assert fails_there(abs, -1, engine) is None
        assert len(parallel._HELD) == 1 and parallel._HELD[0] is pool and not pool._shutdown_thread  # kept up
        err = fails_there(_only_in_the_parent, 1, engine)
        assert isinstance(err, InputError) and "not in the parent" in str(err)
        assert pmap(abs, [-4, -5], engine, progress=False) == [4, 5]  # the work goes on after a failed probe


@pytest.mark.parametrize("env_id,n_actions", [("vidimit/Flapper-v0", 2), ("vidimit/Catcher-v0", 3)])
def test_evaluate_plays_here_with_one_line_when_workers_do_not_know_the_env(env_id, n_actions, capfd):
    """An env registered in this process alone (gymnasium.register in a test, or under a script's __main__ guard)
    is unknown to a fresh worker: evaluate says so in one line and plays the same episodes here."""
    from _expert_play import registered_only_here

    with registered_only_here(env_id, f"ParentOnly{n_actions}-v0") as local:
        pol = _random_policy(n_actions, seed=3)
        want = evaluate(pol, env_id, {}, episodes=3, seed=50, max_steps=120, progress=False, engine=Engine(1))
        capfd.readouterr()
        got = evaluate(pol, local, {}, episodes=3, seed=50, max_steps=120, progress=False, engine=Engine(2))
        err = capfd.readouterr().err
    for k in ("returns", "lengths", "truncated", "action_counts"):
        np.testing.assert_array_equal(getattr(want, k), getattr(got, k), err_msg=k)
    lines = [ln for ln in err.splitlines() if "play in this process" in ln]
    assert len(lines) == 1 and local in lines[0] and "register it in a module's top level" in lines[0], err


def test_make_engine_checks_workers():
    assert make_engine(None, warm=False).workers == default_workers() >= 1
    assert make_engine(3, warm=False).workers == 3
    for bad in (0, -2, True, 1.5):
        with pytest.raises(InputError, match="--workers"):
            make_engine(bad)


def _opencv_threads(_: object) -> int:
    import cv2

    return cv2.getNumThreads()


def test_a_worker_is_one_core_and_the_warm_pool_is_taken_over():
    """OpenCV's own thread pool put one worker on both cores (2 workers were 1.29x one); each worker, and this
    process while pmap runs in it, must run OpenCV on one thread, and this process gets its count back after."""
    import cv2

    from vidimit import parallel

    cv2.setNumThreads(2)
    assert pmap(_opencv_threads, [0, 1], Engine(1), progress=False) == [1, 1]
    assert cv2.getNumThreads() == 2
    engine = make_engine(2)  # warm: the worker processes start now, and the next pmap with 2 workers uses them
    assert 2 in parallel._WARM
    pool = parallel._WARM[2]
    assert pmap(_opencv_threads, [0, 1, 2], engine, progress=False) == [1, 1, 1]
    assert 2 not in parallel._WARM and pool._shutdown_thread  # taken over, then shut down
    assert pmap(abs, [-1, -2], engine, progress=False) == [1, 2]  # a new pool when no warm one is left


def test_a_warm_pool_nothing_took_over_is_shut_down_at_exit():
    """A warm pool left for the interpreter's teardown was collected after concurrent.futures' globals were gone
    and printed 'Exception ignored ... weakref_cb' at the end of the suite (0e55269): the exit handler must take
    every warm pool and shut it down while the interpreter is whole (that message itself did not reproduce in a
    small process). The probe's own exit handler, registered first, runs after vidimit's."""
    import sys

    code = (
        "import atexit\n"
        "import vidimit.parallel as p\n"
        "def after():\n"
        "    print(pool._shutdown_thread, len(p._WARM), flush=True)\n"
        "atexit.register(after)\n"
        "if __name__ == '__main__':\n"
        "    p.make_engine(2)\n"
        "    pool = p._WARM[2]\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["True", "0"], (r.stdout, r.stderr)  # shut down, and no warm pool left
    assert "Exception ignored" not in r.stderr


def test_pmap_keeps_input_order_and_raises_the_first_failure():
    assert pmap(abs, [-3, 1, -2, 5], Engine(2), progress=False) == [3, 1, 2, 5]
    with pytest.raises(InputError, match="no such file"):
        pmap(detect_one, [VideoJob(0, Path("/nonexistent/a.mp4"), None), VideoJob(1, Path("/nonexistent/b.mp4"),
                                                                                     None)], Engine(2))


def _wait_for(job: tuple[str, str | None]) -> str:
    """Item ("wait", FLAG): returns once FLAG exists ("saw it"), or "gave up" after a minute; ("go", None): at once."""
    import time

    kind, flag = job
    if kind == "go":
        return "went"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if Path(flag).exists():
            return "saw it"
        time.sleep(0.05)
    return "gave up"


def test_pmap_reports_each_result_as_it_arrives_and_with_a_held_pool(tmp_path):
    """Progress (learn's refine bar counts env steps as episodes end): `each` gets a finished item's result while
    others still run. The first item waits for a file that only `each`, told of the second's result, writes;
    and a held pool serves several pmaps with the same processes."""
    from vidimit import parallel

    flag = tmp_path / "second-is-done"
    seen: list[tuple[int, str]] = []

    def each(i: int, r: str) -> None:
        seen.append((i, r))
        if i == 1:
            flag.touch()

    engine = Engine(2)
    with parallel.held(engine):
        pool = parallel._HELD[0]
        assert pmap(_wait_for, [("wait", str(flag)), ("go", None)], engine, progress=False, each=each) == \
            ["saw it", "went"]
        assert seen == [(1, "went"), (0, "saw it")]  # in the order they finished, not input order
        assert pmap(abs, [-1, -2, -3], engine, progress=False) == [1, 2, 3]
        assert len(parallel._HELD) == 1 and parallel._HELD[0] is pool and not pool._shutdown_thread  # still up
        with pytest.raises(InputError, match="no such file"):  # a failed map stops the held pool and lets it go
            pmap(detect_one, [VideoJob(0, Path("/nonexistent/a.mp4"), None),
                              VideoJob(1, Path("/nonexistent/b.mp4"), None)], engine, progress=False)
        assert parallel._HELD == [] and pool._shutdown_thread
        assert pmap(abs, [-4, -5], engine, progress=False) == [4, 5]  # on a pool of its own
    assert parallel._HELD == []


@pytest.mark.parametrize("n", ["0", "-1"])
def test_bad_workers_is_one_line_and_writes_nothing(rec, tmp_path, n):
    env_id, videos = rec
    out = tmp_path / "tracks"
    one_line_exit_2(cli("detect", videos, "--env", env_id, "--out", out, "--workers", n, "--quiet"))
    run = tmp_path / "run"
    one_line_exit_2(cli("learn", videos, "--env", env_id, "--out", run, "--workers", n, "--quiet", "--preset", "tiny"))
    ck = tmp_path / "policy.pt"
    save_policy(ck, _random_policy(2, seed=1), meta={"env_id": "vidimit/Flapper-v0", "env_kwargs": {}})
    one_line_exit_2(cli("evaluate", ck, "--episodes", "2", "--workers", n, "--rerun", "save"))
    assert not out.exists() and not run.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["policy.pt"]


def test_the_frame_store_is_reused_by_resume_and_never_half_written(rec, tmp_path):
    """A second pass over a run folder (what --resume does) reloads the track and maps the stored frames without
    decoding the video; a write that stops half-way (Ctrl-C) leaves no file under the store's name."""
    from vidimit.store import FrameWriter, frames_path, open_frames

    env_id, videos = rec
    path = sorted(videos.glob("*.mp4"))[0]
    run = tmp_path / "run"
    job = VideoJob(0, path, make_detector(None, env_id), track_path=run / "tracks" / "a.npz",
                   frames_path=frames_path(run, "a"))
    first = detect_one(job)
    stored = job.frames_path.stat()
    again = detect_one(job)
    assert first.detected and not again.detected
    assert job.frames_path.stat().st_mtime_ns == stored.st_mtime_ns and job.frames_path.stat().st_ino == stored.st_ino
    np.testing.assert_array_equal(first.track.pos_px, again.track.pos_px)
    f80 = open_frames(job.frames_path, len(first.track))
    from vidimit.frames import preprocess
    from vidimit.video import open_video

    for t, frame in enumerate(open_video(path)):  # the stored frames are the one preprocessing of the video's
        if t in (0, 7, len(f80) - 1):
            np.testing.assert_array_equal(f80[t], preprocess(frame))
    w = FrameWriter(run / "frames" / "b.u8")
    w.write(np.asarray(f80[0]))
    w.abort()
    assert sorted(p.name for p in (run / "frames").iterdir()) == [job.frames_path.name]
    with pytest.raises(InputError, match="holds"):
        open_frames(job.frames_path, len(first.track) + 1)
    # a worker killed by Ctrl-C mid-write leaves its temporary file: the next pass (the --resume) removes it
    left = run / "frames" / f".{path.stem}.v2.u8.x1y2.u8"
    left.write_bytes(b"\0" * 100)
    experts, _ = load_experts([path], job.detector, PhiConfig(), run / "tracks", progress=False, frames_dir=run)
    assert not left.exists() and len(experts[0].frames80) == len(first.track)
