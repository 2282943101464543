"""The rerun viewer: every entity lands in the .rrd with the rows we logged, modes fall back instead of hanging,
`--rerun off` writes and imports nothing, and `vidimit inspect` reads recordings back."""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from vidimit.errors import InputError
from vidimit.viewer import (
    ENTITY_PATHS,
    INFERENCE_AGREEMENT,
    INFERENCE_TRUE_ACTION,
    NullViewer,
    ViewerConfig,
    add_rerun_args,
    make_viewer,
    make_viewer_from_args,
    parse_url,
    port_open,
    read_rrd_summary,
)

H, W = 512, 288
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def strict_rerun():
    """Make rerun raise on a bad archetype argument instead of logging a warning and dropping the row."""
    import rerun as rr

    old = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(old)


def _frame(seed: int) -> np.ndarray:
    """A Flapper-like frame: sky, a ground band, a red square where the 'bird' is (RGB order matters)."""
    f = np.zeros((H, W, 3), np.uint8)
    f[:] = (110, 190, 230)
    f[440:] = (200, 170, 90)
    y = 100 + 7 * seed % 300
    f[y:y + 24, 60:84] = (230, 30, 30)
    return f


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(extra)
    return env


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _log_everything(v, n_videos=2, n_frames=12, n_steps=40, n_episodes=3, ep_len=9) -> dict[str, int]:
    """Call every logging method with small data; return the temporal rows each entity must hold."""
    misses = 0
    for k in range(n_videos):
        for t in range(n_frames):
            v.video_frame(k, t, _frame(t))
            found = t % 5 != 2
            misses += not found
            v.video_phi(k, t, (72.0, 110.0 + t) if found else None, "bird")
            v.predictor_next_phi(k, t, (72.5, 111.0 + t), 1.5)
            v.inference_action(k, t, t % 2, 0.25 + 0.01 * t, true_action=(t // 2) % 2)
    for s in range(n_steps):
        v.reward_estimated(s, np.exp(-s / 10))
        v.explorer_frame(s, _frame(s))
        v.explorer_td_loss(s, 1.0 / (1 + s))
        if s % 10 == 9:
            v.explorer_return(s, float(s))
        v.dynamics_loss(s, 2.0 / (1 + s))
        v.policy_loss(s, 0.7 - 0.01 * s)
        v.policy_balanced_accuracy(s, 0.5 + 0.01 * s)
    for ep in range(n_episodes):
        for s in range(ep_len):
            v.eval_frame(ep, s, _frame(s))
            v.eval_action(ep, s, s % 2)
        v.eval_return(ep, float(ep_len))
    v.scalar("learn/iteration_s", 0, 1.25)
    for k in range(3):
        v.refine_signal("refine/mean_length", 1000 * k, 100.0 + k)
    n_vid = n_videos * n_frames
    every_x, every_e = v.cfg.explorer_frame_every, v.cfg.eval_frame_every
    return {
        "video/frame": n_vid, "video/phi": n_vid, "video/gap": n_vid, "predictor/next_phi": n_vid,
        "predictor/error": n_vid, "inference/action": n_vid, "inference/confidence": n_vid,
        "inference/true_action": n_vid, "inference/agreement": n_vid,
        "reward/estimated": n_steps, "explorer/frame": -(-n_steps // every_x), "explorer/td_loss": n_steps,
        "explorer/return": n_steps // 10, "dynamics/loss": n_steps, "policy/loss": n_steps,
        "policy/balanced_accuracy": n_steps,
        "eval/frame": n_episodes * -(-ep_len // every_e), "eval/action": n_episodes * ep_len,
        "eval/return": n_episodes, "learn/iteration_s": 1, "refine/mean_length": 3, "_misses": misses,
    }


def test_save_holds_every_entity_with_the_rows_logged(tmp_path):
    v = make_viewer("save", tmp_path, config=ViewerConfig(explorer_frame_every=4, eval_frame_every=2))
    want = _log_everything(v)
    v.close()
    misses = want.pop("_misses")
    s = read_rrd_summary(tmp_path / "run.rrd")
    assert s.has_footer
    assert set(ENTITY_PATHS) <= set(want)
    for path, n in want.items():
        assert s.rows(path) == n, (path, s.rows(path), n)
    # a miss is a red box on video/gap and no point on video/phi (an empty batch), never a stale detection
    phi, gap = s.entities["/video/phi"].components, s.entities["/video/gap"].components
    assert gap["Boxes2D:centers"] == misses and phi["Points2D:positions"] == want["video/phi"] - misses
    assert s.entities["/video/phi"].static_rows == 1  # the style (colour, radius), logged once
    # the two videos are laid end to end on the one `frame` axis; episodes likewise on `eval_step`
    assert s.entities["/video/frame"].timelines["frame"] == (0, 23)
    assert s.entities["/video/frame"].timelines["video"] == (0, 1)
    assert s.entities["/eval/action"].timelines["eval_step"] == (0, 26)
    assert s.entities["/eval/return"].timelines["episode"] == (0, 2)
    assert s.entities["/eval/return"].timelines["eval_step"] == (8, 26)  # each at its episode's last step
    assert s.entities["/reward/estimated"].timelines == {"step": (0, 39)}
    # the blueprint built in code is stored beside the data
    assert "expert video: detection (green), gap (red), prediction (orange)" in s.blueprint_views
    assert {"training (timeline: step)", "policy balanced accuracy", "evaluation return"} <= set(s.blueprint_views)


def test_frames_are_jpeg_rgb_and_small(tmp_path):
    import cv2
    from rerun.chunk import RrdReader

    v = make_viewer("save", tmp_path)
    frame = _frame(3)
    v.video_frame(0, 0, frame)
    v.close()
    blobs = []
    for c in RrdReader(tmp_path / "run.rrd").stream():
        if c.entity_path == "/video/frame" and not c.is_static:
            batch = c.to_record_batch()
            blobs += batch.column("EncodedImage:blob").to_pylist()
            assert batch.column("EncodedImage:media_type").to_pylist() == [["image/jpeg"]]
    assert len(blobs) == 1
    data = bytes(np.asarray(blobs[0][0], np.uint8))
    assert len(data) < 30_000  # raw would be 442 kB
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert back.shape == frame.shape
    assert np.abs(back.astype(int) - frame).mean() < 4
    bird = back[100 + 21 + 4:100 + 21 + 20, 64:80].reshape(-1, 3).mean(0)
    assert bird[0] > 180 and bird[2] < 80  # red stays red: no RGB/BGR swap


def test_off_logs_nothing_writes_nothing_and_imports_no_rerun(tmp_path):
    code = f"""
import sys, numpy as np
from vidimit.viewer import make_viewer, NullViewer
v = make_viewer("off", {str(tmp_path)!r})
assert isinstance(v, NullViewer) and not v.enabled
f = np.zeros((8, 8, 3), np.uint8)
for t in range(5):
    v.video_frame(0, t, f); v.video_phi(0, t, (1, 2), "x"); v.predictor_next_phi(0, t, (1, 2), 0.1)
    v.inference_action(0, t, 1, 0.5, 1); v.reward_estimated(t, 1.0); v.explorer_frame(t, f)
    v.explorer_return(t, 1.0); v.explorer_td_loss(t, 1.0); v.dynamics_loss(t, 1.0); v.policy_loss(t, 1.0)
    v.policy_balanced_accuracy(t, 1.0); v.eval_frame(0, t, f); v.eval_action(0, t, 1); v.scalar("a/b", t, 1.0)
v.eval_return(0, 1.0); v.close()
assert "rerun" not in sys.modules, "--rerun off imported rerun"
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr
    assert list(tmp_path.iterdir()) == []


def test_null_viewer_is_free():
    v, f = NullViewer(), np.zeros((H, W, 3), np.uint8)
    t0 = time.perf_counter()
    for t in range(10_000):
        v.video_frame(0, t, f)
        v.reward_estimated(t, 1.0)
    assert (time.perf_counter() - t0) < 0.5  # ~0.2 us a call; a logging viewer is ~1000x that per frame


def test_spawn_without_display_falls_back_to_save_without_hanging(tmp_path):
    # only make_viewer is timed (in the child), not the interpreter's start-up on a busy machine
    code = f"""
import time
from vidimit.viewer import make_viewer
t0 = time.monotonic()
v = make_viewer("spawn", {str(tmp_path)!r})
print(time.monotonic() - t0)
assert v.mode == "save", v.mode
for s in range(25):
    v.reward_estimated(s, 0.5)
v.close()
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT,
                       env=_env())
    assert r.returncode == 0, r.stderr
    assert float(r.stdout.split()[0]) < 10  # no viewer is started; rerun's own spawn would wait ~16 s
    warning = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(warning) == 1 and "no display" in warning[0] and "saving to" in warning[0]
    assert read_rrd_summary(tmp_path / "run.rrd").rows("reward/estimated") == 25


def test_spawn_with_a_broken_display_falls_back_to_save(tmp_path):
    # spawn streams into a viewer already listening on its port; rerun's 9876 may be taken by another suite or
    # user on this machine, so this test's viewer gets a port of its own
    code = f"""
import vidimit.viewer.sinks as S
S.SPAWN_PORT = {_closed_port()}
from vidimit.viewer import make_viewer
v = make_viewer("spawn", {str(tmp_path)!r})
assert v.mode == "save", v.mode
v.dynamics_loss(0, 1.0)
v.close()
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT,
                       env=_env(DISPLAY=":97"))  # an X display nobody serves: the viewer exits at once
    assert r.returncode == 0, r.stderr
    assert "did not start" in r.stderr and "saving to" in r.stderr
    assert read_rrd_summary(tmp_path / "run.rrd").rows("dynamics/loss") == 1


def test_display_reachable_asks_the_display_not_the_variable(tmp_path, monkeypatch):
    """spawn starts no viewer on a display that does not answer: rerun listens on its port ~50 ms before it fails to
    open its window, so on a busy machine such a viewer looked started. A listening socket is a display, a name
    in DISPLAY is not."""
    from vidimit.viewer.sinks import display_reachable

    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("DISPLAY", ":97")  # nobody serves it (as in the broken-display test above)
    assert not display_reachable()
    with socket.socket() as srv:  # an X server over TCP is a listener on 6000 + n
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        port = srv.getsockname()[1]
        assert port > 6000
        monkeypatch.setenv("DISPLAY", f"127.0.0.1:{port - 6000}.0")
        assert display_reachable()
    assert not display_reachable()  # closed
    monkeypatch.delenv("DISPLAY")
    path = tmp_path / "wl"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as wl:  # a Wayland compositor's socket
        wl.bind(str(path))
        wl.listen()
        monkeypatch.setenv("WAYLAND_DISPLAY", str(path))
        assert display_reachable()
    path.unlink()
    assert not display_reachable()


def test_frame_strides_do_not_compound_with_a_caller_that_already_thins(tmp_path):
    v = make_viewer("save", tmp_path, config=ViewerConfig(explorer_frame_every=10, eval_frame_every=3))
    for s in range(0, 1000, 50):  # the explorer logs one frame per 50 steps itself: keep them all
        v.explorer_frame(s, _frame(s))
    for s in range(100):  # per step: one per 10 steps
        v.explorer_frame(1000 + s, _frame(s))
    for ep in range(2):
        for s in range(7):
            v.eval_frame(ep, s, _frame(s))  # steps 0, 3, 6 of each episode
    v.close()
    s = read_rrd_summary(tmp_path / "run.rrd")
    assert s.rows("explorer/frame") == 20 + 10
    assert s.rows("eval/frame") == 2 * 3


def test_connect_to_nothing_warns_and_saves_quickly(tmp_path, capfd):
    url = f"rerun+http://127.0.0.1:{_closed_port()}/proxy"
    t0 = time.monotonic()
    v = make_viewer("connect", tmp_path, url)
    assert time.monotonic() - t0 < 8  # probed (a refused connection), not the ~10 s gRPC connect timeout
    assert v.mode == "save"
    v.dynamics_loss(0, 1.0)
    v.close()
    err = capfd.readouterr().err
    assert "no rerun viewer listening at" in err and url in err
    assert read_rrd_summary(tmp_path / "run.rrd").rows("dynamics/loss") == 1


def test_connect_without_run_folder_to_nothing_is_input_error():
    with pytest.raises(InputError, match="no rerun viewer listening"):
        make_viewer("connect", None, str(_closed_port()))


def test_connect_streams_to_a_listening_server_and_still_saves(tmp_path):
    from vidimit.viewer import rerun_executable

    port = _closed_port()
    server = subprocess.Popen([str(rerun_executable()), "--serve-grpc", "--port", str(port), "--bind", "127.0.0.1"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env(RERUN_APP_ONLY="true"))
    try:
        deadline = time.monotonic() + 20
        while not port_open("127.0.0.1", port, 0.2):
            assert server.poll() is None and time.monotonic() < deadline, "rerun --serve-grpc did not start"
            time.sleep(0.1)
        v = make_viewer("connect", tmp_path, f"127.0.0.1:{port}")
        assert v.mode == "connect" and v.url == f"rerun+http://127.0.0.1:{port}/proxy"
        for s in range(10):
            v.policy_loss(s, 1.0)
        server.kill()  # the viewer goes away mid-run: logging goes on, nothing blocks
        server.wait(timeout=10)
        t0 = time.monotonic()
        for s in range(10, 500):
            v.policy_loss(s, 1.0)
        v.close()
        assert time.monotonic() - t0 < 10
    finally:
        server.kill()
        server.wait(timeout=10)
    assert read_rrd_summary(tmp_path / "run.rrd").rows("policy/loss") == 500  # the tee kept the file


def test_serve_hosts_a_web_viewer_on_localhost_and_saves(tmp_path, capfd):
    v = make_viewer("serve", tmp_path)
    try:
        assert v.web_url.startswith("http://127.0.0.1:")
        assert v.web_url in capfd.readouterr().err
        html = urllib.request.urlopen(v.web_url, timeout=10).read()
        assert b"<html" in html.lower()
        v.eval_return(0, 3.0)
    finally:
        v.close()
    assert read_rrd_summary(tmp_path / "run.rrd").rows("eval/return") == 1


def test_unwritable_run_is_input_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(InputError, match=r"not writable|not a folder"):
        make_viewer("save", blocker / "run")
    with pytest.raises(InputError, match="not a folder"):
        make_viewer("save", blocker)
    with pytest.raises(InputError, match="needs a run folder"):
        make_viewer("save", None)


def test_bad_mode_url_and_config_are_input_errors():
    with pytest.raises(InputError, match="unknown --rerun mode"):
        make_viewer("bogus")
    with pytest.raises(InputError, match="not a rerun gRPC address"):
        parse_url("http://example.com:9876/proxy")
    assert parse_url("9877")[0] == "rerun+http://127.0.0.1:9877/proxy"
    assert parse_url("rerun+http://10.0.0.2:1234/proxy")[1:] == ("10.0.0.2", 1234)
    with pytest.raises(InputError, match="explorer_frame_every"):
        ViewerConfig(explorer_frame_every=0)


def test_cli_flags_build_the_viewer(tmp_path):
    p = argparse.ArgumentParser()
    add_rerun_args(p)
    assert p.parse_args([]).rerun == "save"
    v = make_viewer_from_args(p.parse_args(["--rerun", "save", "--rerun-frame-every", "3"]), tmp_path)
    assert v.cfg.explorer_frame_every == 3 and v.cfg.eval_frame_every == 3
    v.close()
    assert isinstance(make_viewer_from_args(p.parse_args(["--rerun", "off"]), tmp_path), NullViewer)
    with pytest.raises(InputError, match="only applies to --rerun connect"):
        make_viewer_from_args(p.parse_args(["--rerun-url", "9876"]), tmp_path)
    port = _closed_port()
    v = make_viewer_from_args(p.parse_args(["--rerun", f"connect=127.0.0.1:{port}"]), tmp_path)  # nothing there
    assert v.mode == "save"
    v.close()
    with pytest.raises(SystemExit):
        p.parse_args(["--rerun", "bogus"])


def test_two_viewers_in_one_process_do_not_collide(tmp_path):
    a, b = make_viewer("save", tmp_path / "a"), make_viewer("save", tmp_path / "b")
    for s in range(7):
        a.dynamics_loss(s, 1.0)
    for s in range(3):
        b.dynamics_loss(s, 1.0)
    a.close()
    b.close()
    sa, sb = read_rrd_summary(tmp_path / "a" / "run.rrd"), read_rrd_summary(tmp_path / "b" / "run.rrd")
    assert (sa.rows("dynamics/loss"), sb.rows("dynamics/loss")) == (7, 3)
    assert {k for k in sa.entities if not k.startswith("/__")} == {"/dynamics/loss"}  # no style-only entities
    assert sa.recording_ids != sb.recording_ids


def test_frame_budget_bounds_an_endless_stream_and_keeps_frames_coming():
    from vidimit.viewer.frames import FrameBudget, share_budget

    budget, frame = FrameBudget(1.0), 100
    budget.active = True
    share_budget({"x": budget}, 1000.0 * 100)  # room for 1000 frames of 100 bytes
    kept, last_kept = 0, None
    for step in range(100_000):  # 100x more frames than fit
        if last_kept is not None and step - last_kept < budget.thin:
            continue
        last_kept = step
        kept += 1
        budget.add(frame)
    assert budget.used <= budget.budget + frame
    assert 700 < kept <= 1001  # full rate until 70% of the share, then thinned
    assert last_kept > 50_000  # still a frame in the second half of the run


def test_the_frame_budget_goes_to_the_streams_that_have_frames():
    from vidimit.viewer.frames import FrameBudget, share_budget

    video, explorer, ev = FrameBudget(3.0), FrameBudget(1.0), FrameBudget(1.0)
    streams = {"v": video, "x": explorer, "e": ev}
    ev.active = True
    share_budget(streams, 80.0)
    assert (video.budget, explorer.budget, ev.budget) == (0.0, 0.0, 80.0)  # a standalone evaluation: all of it
    ev.active, video.active, explorer.active = False, True, True
    share_budget(streams, 80.0)
    assert (video.budget, explorer.budget, ev.budget) == (60.0, 20.0, 0.0)  # a learn run
    video.used, explorer.used, ev.active = 50.0, 4.0, True  # eval frames arrive late: they share what is left
    share_budget(streams, 80.0)
    assert (video.budget, explorer.budget, ev.budget) == pytest.approx((65.6, 9.2, 5.2))
    assert video.budget + explorer.budget + ev.budget == pytest.approx(80.0)


def test_image_budget_thins_frames_to_the_end_but_never_scalars(tmp_path, capfd):
    from rerun.chunk import RrdReader

    one = len(__import__("cv2").imencode(".jpg", _frame(0)[..., ::-1], [1, 75])[1])  # ~ one frame's JPEG bytes
    share = 150 * one  # the explorer, alone in the file, has all of the budget: about 150 frames
    cfg = ViewerConfig(explorer_frame_every=1, image_budget_mb=share / 1e6, expected_frame_kb=one / 1e3)
    v = make_viewer("save", tmp_path, config=cfg)
    for s in range(4000):
        v.explorer_frame(s, _frame(s % 40))
        v.explorer_td_loss(s, 0.5)
    v.close()
    s = read_rrd_summary(tmp_path / "run.rrd")
    assert s.rows("explorer/td_loss") == 4000
    assert 105 < s.rows("explorer/frame") < 250  # thinned ...
    assert s.entities["/explorer/frame"].timelines["step"][1] >= 1500  # ... yet still coming late in the run
    total = sum(sum(len(b[0]) for b in c.to_record_batch().column("EncodedImage:blob").to_pylist())
                for c in RrdReader(tmp_path / "run.rrd").stream() if c.entity_path == "/explorer/frame")
    assert total <= share * 1.15  # the budget, give or take the spread of frame sizes
    assert capfd.readouterr().err.count("70% of their") == 1


def test_video_start_spreads_the_frame_budget_evenly_over_all_videos(tmp_path):
    # 3 videos x 90 frames at an expected 10 kB: 2.7 MB, where the budget leaves room for 0.7 * 1.3 MB
    cfg = ViewerConfig(image_budget_mb=1.3, expected_frame_kb=10.0)
    v = make_viewer("save", tmp_path, config=cfg)
    for k in range(3):
        v.video_start(k, 90, name=f"episode_{k}.mp4")
    for k in range(3):
        for t in range(90):
            v.video_frame(k, t, _frame(t))
    v.close()
    s = read_rrd_summary(tmp_path / "run.rrd")
    assert s.rows("video/frame") == 3 * 30  # one in 3 for every video, not all of the first and few of the last
    assert s.entities["/video/frame"].timelines["frame"] == (0, 3 * 90 - 3)
    assert s.rows("video/source") == 3


def test_a_killed_run_keeps_what_was_flushed(tmp_path):
    code = f"""
import os, signal, time
from vidimit.viewer import make_viewer
v = make_viewer("save", {str(tmp_path)!r})
for s in range(300):
    v.reward_estimated(s, 0.1)
v._rec.flush()
os.kill(os.getpid(), signal.SIGKILL)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == -signal.SIGKILL
    s = read_rrd_summary(tmp_path / "run.rrd")
    assert s.rows("reward/estimated") == 300 and not s.has_footer


def test_a_run_that_forgets_close_still_gets_its_frames_and_footer(tmp_path):
    code = f"""
import numpy as np
from vidimit.viewer import make_viewer
v = make_viewer("save", {str(tmp_path)!r})
for t in range(12):
    v.video_frame(0, t, np.full((64, 48, 3), 20 * t % 255, np.uint8))
"""  # no close(): the interpreter exits with frames still queued for the encoder
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    s = read_rrd_summary(tmp_path / "run.rrd")
    assert s.rows("video/frame") == 12 and s.has_footer


# ---- vidimit inspect -------------------------------------------------------------------------------------------


def _vidimit(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "vidimit.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=_env())


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    v = make_viewer("save", d)
    want = _log_everything(v)
    v.close()
    want.pop("_misses")
    return d, want


def test_inspect_summary_lists_entities_rows_and_ranges(run_dir):
    d, want = run_dir
    r = _vidimit("inspect", str(d), "--summary")
    assert r.returncode == 0, r.stderr
    rows = {ln.split()[0]: ln.split() for ln in r.stdout.splitlines() if ln.strip().startswith("/")}
    for path, n in want.items():
        assert int(rows[f"/{path}"][1]) == n, path
    assert "frame 0..23" in " ".join(rows["/video/frame"]) and "blueprint: " in r.stdout
    j = json.loads(_vidimit("inspect", str(d / "run.rrd"), "--summary", "--json").stdout)
    assert len(j) == 1
    assert j[0]["entities"]["/policy/loss"]["rows"] == want["policy/loss"]
    assert j[0]["entities"]["/reward/estimated"]["timelines"] == {"step": [0, 39]}


def test_inspect_lists_every_recording_of_a_run_with_run_rrd_first(tmp_path):
    from vidimit.viewer.replay import recordings_of

    for name in ("run-resumed", "run", "eval/run"):
        v = make_viewer("save", tmp_path / Path(name).parent, name=Path(name).name)
        v.dynamics_loss(0, 1.0)
        v.close()
    (tmp_path / ".run.rrd.tmp123.rrd").write_bytes(b"")  # a writer's temporary file is not a recording
    got = [str(p.relative_to(tmp_path)) for p in recordings_of(str(tmp_path))]
    assert got == ["run.rrd", "run-resumed.rrd", "eval/run.rrd"]
    r = _vidimit("inspect", str(tmp_path), "--summary")
    assert r.returncode == 0 and r.stdout.count("/dynamics/loss") == 3


def test_inspect_loads_the_runs_recording_last_so_the_viewer_opens_on_it(tmp_path):
    """The rerun viewer (native and web) makes the recording it loaded last the active one: inspect hands it the
    run's other recordings first and run.rrd last, so a newcomer lands on the run, not on an eval recording."""
    from vidimit.viewer.replay import load_order, recordings_of

    for name in ("run", "eval", "run-resumed"):
        v = make_viewer("save", tmp_path, name=name)
        v.dynamics_loss(0, 1.0)
        v.close()
    files = recordings_of(str(tmp_path))
    assert files[0].name == "run.rrd"
    assert [f.name for f in load_order(files)] == ["eval.rrd", "run-resumed.rrd", "run.rrd"]
    assert load_order([files[0]]) == [files[0]]


@pytest.mark.parametrize("content", [None, b"", b"not an rrd file at all", "cut"])
def test_inspect_missing_or_corrupt_is_one_line_exit_2(tmp_path, run_dir, content):
    bad = tmp_path / "bad"
    bad.mkdir()
    if content == "cut":
        full = (run_dir[0] / "run.rrd").read_bytes()
        (bad / "run.rrd").write_bytes(full[: len(full) // 3])
    elif content is not None:
        (bad / "run.rrd").write_bytes(content)
    for args in (["--summary"], []):
        r = _vidimit("inspect", str(bad), *args)
        assert r.returncode == 2, (content, args, r.stdout, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


@pytest.mark.parametrize("display", [None, ":97"])  # none, or one nobody serves (the native viewer exits 1)
def test_inspect_without_a_usable_display_serves_the_web_viewer(run_dir, display):
    d, _ = run_dir
    env = _env(DISPLAY=display) if display else _env()
    proc = subprocess.Popen([sys.executable, "-m", "vidimit.cli", "inspect", str(d), "--port", str(_closed_port())],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        line = proc.stdout.readline()  # blocks until inspect says where it serves, or exits
        assert "serving" in line and "http://127.0.0.1:" in line, (line, proc.stderr.read() if not line else "")
        url = line.split(" at ")[1].split()[0]
        port = int(url.split(":")[2].split("/")[0])
        grpc_port = int(urllib.parse.unquote(url).rsplit(":", 1)[1].split("/")[0])
        assert grpc_port != 9876  # a private port: nothing another process streams to rerun's default shows up
        deadline = time.monotonic() + 120  # the rerun server starts in well under a second on an idle machine
        while True:
            try:
                html = urllib.request.urlopen(url, timeout=10).read()
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < deadline, "web viewer never answered"
                time.sleep(0.2)
        assert b"<html" in html.lower()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
    assert proc.returncode == 0
    if display:
        assert "native viewer exited" in proc.stderr.read()
    assert not port_open("127.0.0.1", port, 0.3)  # the server went down with inspect (it waits for it)


# ---- a real (tiny) learn and evaluate --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def learned(tmp_path_factory) -> tuple[Path, dict]:
    """Two short expert videos recorded with the project's own env and expert, `learn --preset tiny --rerun save`
    on them, then `evaluate --rerun save` of the run (which writes RUN/eval.rrd)."""
    d = tmp_path_factory.mktemp("e2e")
    rec, run = d / "rec", d / "run"
    r = _vidimit("record", "--env", "vidimit/Flapper-v0", "--episodes", "2", "--seed", "3", "--max-steps", "60",
                 "--out", str(rec), "--quiet")
    assert r.returncode == 0, r.stderr
    r = _vidimit("learn", str(rec), "--preset", "tiny", "--steps", "800", "--out", str(run), "--seed", "0",
                 "--quiet", "--rerun", "save", "--truth", str(rec / "truth"), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    r = _vidimit("evaluate", str(run), "--episodes", "2", "--max-steps", "40", "--json", "--quiet", "--rerun", "save",
                 timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return run, json.loads(r.stdout)


def test_a_tiny_learn_and_evaluate_record_every_entity_with_the_rows_of_the_run(learned):
    from vidimit.runs import read_metrics
    from vidimit.viewer.replay import recordings_of

    run, ev = learned
    files = recordings_of(str(run))
    assert [f.relative_to(run).as_posix() for f in files] == ["run.rrd", "eval.rrd"]
    learn_s, eval_s = (read_rrd_summary(f) for f in files)
    # every entity of the issue, incl. the diagnosis-only true actions of `learn --truth`
    logged = set(learn_s.entities) | set(eval_s.entities)
    missing = {f"/{p}" for p in ENTITY_PATHS} - logged
    assert not missing, missing
    assert learn_s.rows(INFERENCE_TRUE_ACTION) == learn_s.rows(INFERENCE_AGREEMENT) == 2 * 60
    assert 0.5 <= json.loads((run / "summary.json").read_text())["truth_agreement"] <= 1.0
    # rows: one per expert frame / inferred action / explorer step / metric the run wrote
    lengths = [len(np.load(f)["found"]) for f in sorted((run / "tracks").glob("*.npz"))]
    inferred = sum(len(np.load(f)["actions"]) for f in (run / "inferred").glob("*.npz"))
    assert learn_s.rows("video/frame") == learn_s.rows("video/phi") == sum(lengths) == 2 * 61
    assert learn_s.rows("predictor/next_phi") == learn_s.rows("predictor/error") == sum(n - 1 for n in lengths)
    assert learn_s.rows("inference/action") == learn_s.rows("inference/confidence") == inferred == 2 * 60
    assert learn_s.rows("reward/estimated") == json.loads((run / "summary.json").read_text())["env_steps"] == 800
    metrics = read_metrics(run / "metrics.jsonl")
    for m in ("dynamics/loss", "policy/loss", "policy/balanced_accuracy", "explorer/return", "explorer/td_loss"):
        assert learn_s.rows(m) == len(metrics[m]) > 0, m
    # the explorer's other scalars reach the viewer too (learn only leaves out the two it logs itself)
    assert learn_s.rows("explorer/episode_length") == len(metrics["explorer/episode_length"]) > 0
    assert eval_s.rows("eval/action") == sum(ev["lengths"]) and eval_s.rows("eval/return") == 2
    assert learn_s.blueprint_views and eval_s.blueprint_views
