"""The rerun side channel: what vidimit saw and decided, frame by frame. The only module that imports rerun.

Every stage may feed a `Viewer` and none depends on one: callers take `viewer: Viewer = NullViewer()` and call
one method per entity path. `NullViewer` does nothing and never imports rerun, so `--rerun off` costs nothing.

Entity paths follow the data flow (video -> predictor -> reward -> explorer -> dynamics -> inference -> policy
-> eval), one logging method each:

    video/frame          video_frame         expert frame (JPEG)                     timelines frame, video
    video/phi            video_phi           detected position, point + label        frame, video
    video/gap            video_phi           where the detector missed (red box)     frame, video
    video/source         video_start         which file video k is (optional)        frame, video
    predictor/next_phi   predictor_next_phi  predicted position, drawn on the frame  frame, video
    predictor/error      predictor_next_phi  |predicted - detected| in px            frame, video
    reward/estimated     reward_estimated    heuristic reward per explorer step      step
    explorer/return      explorer_return     estimated return of an explorer episode step
    explorer/td_loss     explorer_td_loss    DQN/DDPG TD loss                        step
    explorer/frame       explorer_frame      the explorer's rendered frame (every k) step
    dynamics/loss        dynamics_loss       f(phi, a) -> phi' training loss         step
    inference/action     inference_action    inferred expert action                  frame, video
    inference/confidence inference_action    its margin                              frame, video
    inference/true_action, inference/agreement   (only with true actions, diagnosis)  frame, video
    policy/loss, policy/balanced_accuracy        policy_loss, policy_balanced_accuracy step
    eval/frame, eval/action                      eval_frame, eval_action             eval_step, episode
    eval/return                                  eval_return                         episode, eval_step
    <stage>/<metric>     scalar              any other training metric               step

Timelines. `frame` is ONE axis for all expert videos, laid end to end: video k's frame t sits at
`offset[k] + t`, where offset[k] is fixed when video k is first logged (after every frame logged so far), or
exactly by `video_start(k, n_frames)`. One axis, so that scrubbing shows one video's frame, not whichever video
was logged last at that index; the `video` timeline carries k. `step` is the training step as each stage counts
it (each stage's plot has its own view). Evaluation uses `eval_step`, one axis for all episodes laid end to end
the same way, and `episode`, on which `eval/return` is one point per episode.

Modes (`make_viewer`): `save` writes RUN/<name>.rrd; `spawn`, `connect` and `serve` ALSO write it (a tee), so
a viewer that is not there, closes, or falls behind never costs the run its record. `spawn` without a display
and `connect` with nothing listening print one warning line and fall back to `save`.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import os
import socket
import subprocess
import sys
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.errors import InputError

MODES = ("save", "spawn", "connect", "serve", "off")
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
APP_ID = "vidimit"
SPAWN_PORT = 9876
SPAWN_WAIT_S = 10.0  # how long a freshly spawned native viewer may take to listen before we fall back to save

# Entity paths (one logging method each; see the table above).
VIDEO_FRAME = "video/frame"
VIDEO_PHI = "video/phi"
VIDEO_GAP = "video/gap"
VIDEO_SOURCE = "video/source"
PREDICTOR_NEXT_PHI = "predictor/next_phi"
PREDICTOR_ERROR = "predictor/error"
REWARD_ESTIMATED = "reward/estimated"
EXPLORER_RETURN = "explorer/return"
EXPLORER_TD_LOSS = "explorer/td_loss"
EXPLORER_FRAME = "explorer/frame"
DYNAMICS_LOSS = "dynamics/loss"
INFERENCE_ACTION = "inference/action"
INFERENCE_CONFIDENCE = "inference/confidence"
INFERENCE_TRUE_ACTION = "inference/true_action"
INFERENCE_AGREEMENT = "inference/agreement"
POLICY_LOSS = "policy/loss"
POLICY_BALANCED_ACCURACY = "policy/balanced_accuracy"
EVAL_FRAME = "eval/frame"
EVAL_ACTION = "eval/action"
EVAL_RETURN = "eval/return"

ENTITY_PATHS = (
    VIDEO_FRAME, VIDEO_PHI, VIDEO_GAP, PREDICTOR_NEXT_PHI, PREDICTOR_ERROR, REWARD_ESTIMATED, EXPLORER_RETURN,
    EXPLORER_TD_LOSS, EXPLORER_FRAME, DYNAMICS_LOSS, INFERENCE_ACTION, INFERENCE_CONFIDENCE, INFERENCE_TRUE_ACTION,
    INFERENCE_AGREEMENT, POLICY_LOSS, POLICY_BALANCED_ACCURACY, EVAL_FRAME, EVAL_ACTION, EVAL_RETURN,
)

_NO_XY = np.zeros((0, 2), np.float32)  # an empty batch of positions: "nothing here at this time"

# Colours (RGB) of the overlays on the expert frame.
GREEN, RED, ORANGE = (40, 220, 60), (235, 40, 40), (255, 150, 0)


@dataclass(frozen=True)
class ViewerConfig:
    """How much of a run goes into the recording. The defaults keep the demo run's .rrd well under 100 MB.

    video_frame_every:    keep one expert frame per k frames of a video (overlays and scalars: every frame)
    explorer_frame_every: keep one explorer frame per k steps (the explorer sees many more frames than the videos)
    eval_frame_every:     keep one evaluation frame per k steps of an episode
    jpeg_quality:         JPEG quality of every logged frame (75: small, artefacts hardly visible at 288x512)
    image_budget_mb:      MB the frames may add to the file. When a stream gets its first frame, what is left
                          is re-split by weight among the streams that have frames (video 3 / explorer 1 /
                          eval 1; a standalone evaluation has all of it), so the shares always sum to it. Each stream
                          keeps every frame due until it has used 70% of its share, then quarters its frame rate
                          each time it has used half of what is left, so frames keep coming to the end of any
                          run while the total stays under the budget (one warning line per stream when thinning
                          starts; scalars and overlays are never thinned)
    expected_frame_kb:    file kB one expert frame is expected to add (a shipped Flapper video at quality 75:
                          8.25 kB after rerun's chunk compression, 13.7 kB as a lone JPEG), used to choose one
                          even video stride when `video_start` announces the videos' lengths
    """

    video_frame_every: int = 1
    explorer_frame_every: int = 10
    eval_frame_every: int = 2
    jpeg_quality: int = 75
    image_budget_mb: float = 80.0
    expected_frame_kb: float = 8.5

    def __post_init__(self) -> None:
        for name in ("video_frame_every", "explorer_frame_every", "eval_frame_every"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"viewer {name} must be >= 1, got {getattr(self, name)}")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise InputError(f"viewer jpeg_quality must be in 1..100, got {self.jpeg_quality}")


class Viewer:
    """What every stage may call. This base class does nothing; `RerunViewer` logs, `NullViewer` is `--rerun off`.

    All arguments are plain numpy / python values. Frames are RGB uint8 [H, W, 3] (or grey [H, W]); positions
    are (x, y) in frame pixels. `video_idx` is the index of the expert video, `frame` the frame index inside it.
    """

    enabled = False  # callers may skip preparing data for the viewer when False
    rrd_path: Path | None = None

    def video_start(self, video_idx: int, n_frames: int, name: str = "") -> None:
        """Optional, best called for every video before any frame: reserves video `video_idx`'s place on the
        `frame` axis exactly (else it is placed lazily), names it, and lets the viewer spread the frame budget
        evenly over all the declared frames (one frame in k for every video) instead of thinning the last ones."""

    def video_frame(self, video_idx: int, frame: int, frame_rgb: np.ndarray) -> None:
        """The expert's frame `frame` of video `video_idx`."""

    def video_phi(self, video_idx: int, frame: int, pos_px: Any, label: str = "agent") -> None:
        """The detection in that frame: (x, y) px, or None / NaN where the detector missed (drawn as a gap)."""

    def predictor_next_phi(self, video_idx: int, frame: int, pred_pos_px: Any, error_px: float) -> None:
        """The predictor's position FOR frame `frame` (made from the history up to frame-1), drawn on that frame
        beside its detection, and |predicted - detected| in px."""

    def reward_estimated(self, step: int, r: float) -> None:
        """The heuristic reward of explorer step `step`."""

    def explorer_frame(self, step: int, frame_rgb: np.ndarray) -> None:
        """The explorer's rendered frame at step `step`; call it every step (or every k-th): the viewer keeps one
        frame per `explorer_frame_every` steps."""

    def explorer_return(self, step: int, ret: float) -> None:
        """The estimated return of the explorer episode that ended at step `step`."""

    def explorer_td_loss(self, step: int, loss: float) -> None:
        """The explorer's TD loss at step `step`."""

    def dynamics_loss(self, step: int, loss: float) -> None:
        """The dynamics model's training loss at step `step`."""

    def inference_action(self, video_idx: int, frame: int, action: Any, confidence: float,
                         true_action: Any = None) -> None:
        """The action inferred for the expert between frame and frame+1, its confidence, and (diagnosis only,
        `learn --truth`) the true action and whether they agree."""

    def policy_loss(self, step: int, loss: float) -> None:
        """The policy's training loss at step `step`."""

    def policy_balanced_accuracy(self, step: int, acc: float) -> None:
        """The policy's class-balanced accuracy on the inferred actions at step `step`."""

    def eval_frame(self, episode: int, step: int, frame_rgb: np.ndarray) -> None:
        """Frame `step` of evaluation episode `episode` (one per `eval_frame_every` steps is kept)."""

    def eval_action(self, episode: int, step: int, action: Any) -> None:
        """The policy's action at step `step` of evaluation episode `episode`."""

    def eval_return(self, episode: int, ret: float) -> None:
        """The return of evaluation episode `episode` (log it after the episode's frames)."""

    def scalar(self, metric: str, step: int, value: float) -> None:
        """Any training metric named `stage/metric` on the `step` timeline (`policy/loss` is the same entity as
        `policy_loss`), so a `log(metric, step, value)` callback can be `viewer.scalar`."""

    def close(self) -> None:
        """Flush and finish the recording. Idempotent."""

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class NullViewer(Viewer):
    """`--rerun off`: every method is the base class's no-op; nothing is imported, nothing is written."""


# --------------------------------------------------------------------------------------------------------------
# Helpers that need no rerun import


def has_display() -> bool:
    """True where a native window can open: macOS and Windows always; elsewhere only with X11 or Wayland."""
    if sys.platform == "darwin" or sys.platform.startswith("win"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_executable() -> Path:
    """The viewer binary shipped in the rerun-sdk wheel (found without relying on PATH)."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        raise InputError("the rerun viewer is not installed (pip install 'rerun-sdk>=0.41,<0.42')")
    exe = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
    if not exe.is_file():
        raise InputError(f"the rerun viewer binary is missing at {exe}; reinstall rerun-sdk")
    return exe


def parse_url(url: str) -> tuple[str, str, int]:
    """A gRPC viewer address -> (url, host, port). Accepts a full `rerun+http://host:port/proxy` URL, host:port,
    or a bare port."""
    raw = url.strip()
    if raw.isdigit():
        raw = f"rerun+http://127.0.0.1:{raw}/proxy"
    elif "://" not in raw:
        raw = f"rerun+http://{raw}/proxy"
    parts = urllib.parse.urlsplit(raw)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise InputError(f"--rerun-url {url!r} is not a rerun gRPC address; expected e.g. {DEFAULT_URL}")
    try:
        port = parts.port or (443 if parts.scheme in ("rerun", "rerun+https") else 9876)
    except ValueError:
        raise InputError(f"--rerun-url {url!r} has a bad port; expected e.g. {DEFAULT_URL}") from None
    path = parts.path or "/proxy"
    return urllib.parse.urlunsplit((parts.scheme, parts.netloc, path, "", "")), parts.hostname, port


def port_open(host: str, port: int, timeout_s: float = 1.0) -> bool:
    """Is something accepting TCP connections there? A probe, so that `connect` never blocks ~10 s on nothing."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def free_port(preferred: int | None = None) -> int:
    """`preferred` if it is free on localhost, else any free port."""
    for p in ([preferred] if preferred else []) + [0]:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", p))
            except OSError:
                continue
            return int(s.getsockname()[1])
    raise OSError("no free port on 127.0.0.1")  # pragma: no cover - bind(0) does not fail


def web_viewer_url(web_port: int, grpc_url: str) -> str:
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"


def _warn(msg: str) -> None:
    sys.stderr.write(f"vidimit viewer: {msg}\n")
    sys.stderr.flush()


def _check_writable(run_dir: Path) -> None:
    from vidimit.runs import ensure_writable_dir

    ensure_writable_dir(run_dir, "choose another --out or --rerun off")


class _FrameBudget:
    """Thinning for a stream of unknown length under a byte budget: full rate until the stream has used 70% of
    its share, then its stride is multiplied by 4 each time it has used half of what is left (phase k ends at
    budget * (1 - 0.3 / 2^k)). Phase k >= 1 spends 0.3 * budget / 2^k bytes at stride 4^k, twice the steps of
    phase k-1: frames keep coming to the end of any run (density ~ 1/steps) while an endless stream sums to at
    most `budget` (plus a frame). `budget` may shrink when another stream starts sharing the file."""

    def __init__(self, weight: float):
        self.weight = weight
        self.budget = 0.0
        self.active = False
        self.raw = 0.0  # JPEG bytes of the frames admitted (estimated at admission)
        self.used = 0.0  # their share of the file
        self.thin = 1
        self.warned = False
        self.encoded_bytes = 0  # actual JPEG sizes, from the encoder thread
        self.encoded_n = 0

    def threshold(self) -> float:
        k = (self.thin.bit_length() - 1) // 2  # thin = 4^k
        return self.budget * (1.0 - 0.3 / 2**k)

    def add(self, n_bytes: float, file_ratio: float = 1.0) -> bool:
        """Count an admitted frame's JPEG bytes; `file_ratio` (file bytes per JPEG byte, as measured so far) turns
        them into what the stream adds to the file. True when the frame rate was just lowered."""
        self.raw += n_bytes
        self.used = self.raw * file_ratio
        lowered = False
        while self.used > self.threshold() and self.thin < 4**40:
            self.thin *= 4
            lowered = True
        return lowered


def _share_budget(streams: dict[str, _FrameBudget], total_bytes: float) -> None:
    """Split what is left of the file's frame budget over the streams that have frames, by weight, on top of
    what each has used: the budgets always sum to the total, however late a stream starts. A learn run's file
    shares it between the expert video (3) and the explorer (1); a standalone evaluation gives it all to eval."""
    weights = sum(s.weight for s in streams.values() if s.active)
    left = max(0.0, total_bytes - sum(s.used for s in streams.values()))
    for s in streams.values():
        s.budget = s.used + left * s.weight / weights if s.active and weights else s.used


def _as_pos(pos_px: Any) -> np.ndarray | None:
    """(x, y) as float32 [2], or None for a miss (None, NaN, wrong shape)."""
    if pos_px is None:
        return None
    p = np.asarray(pos_px, dtype=np.float64).reshape(-1)
    if p.size < 2 or not np.all(np.isfinite(p[:2])):
        return None
    return p[:2].astype(np.float32)


def _as_values(x: Any) -> np.ndarray:
    """A discrete action (int) or a continuous one ([A] floats) as the float64 vector Scalars wants."""
    return np.atleast_1d(np.asarray(x, dtype=np.float64)).reshape(-1)


# --------------------------------------------------------------------------------------------------------------
# The blueprint


def default_blueprint() -> Any:
    """Four tabs: the expert video with the detection and prediction overlaid; training curves; evaluation;
    every scalar. The time panel starts on `frame` (switch to `step` for the training tab, `eval_step` for eval)."""
    import rerun.blueprint as rrb

    video = rrb.Horizontal(
        rrb.Spatial2DView(
            name="expert video: detection (green), gap (red), prediction (orange)",
            origin="/",
            contents=[f"/{VIDEO_FRAME}", f"/{VIDEO_PHI}", f"/{VIDEO_GAP}", f"/{PREDICTOR_NEXT_PHI}"],
        ),
        rrb.Vertical(
            rrb.TimeSeriesView(name="predictor error (px)", origin="/predictor", contents=f"/{PREDICTOR_ERROR}"),
            rrb.TimeSeriesView(name="inferred action vs confidence", origin="/inference",
                               contents=[f"/{p}" for p in (INFERENCE_ACTION, INFERENCE_CONFIDENCE,
                                                           INFERENCE_TRUE_ACTION, INFERENCE_AGREEMENT)]),
            rrb.TextLogView(name="videos", origin=f"/{VIDEO_SOURCE}"),
            row_shares=[2, 2, 1],
        ),
        column_shares=[2, 1],
        name="video (timeline: frame)",
    )
    training = rrb.Grid(
        rrb.TimeSeriesView(name="estimated reward", origin=f"/{REWARD_ESTIMATED}"),
        rrb.TimeSeriesView(name="explorer return", origin=f"/{EXPLORER_RETURN}"),
        rrb.TimeSeriesView(name="explorer TD loss", origin=f"/{EXPLORER_TD_LOSS}"),
        rrb.Spatial2DView(name="explorer frame", origin=f"/{EXPLORER_FRAME}"),
        rrb.TimeSeriesView(name="dynamics loss", origin=f"/{DYNAMICS_LOSS}"),
        rrb.TimeSeriesView(name="policy loss", origin=f"/{POLICY_LOSS}"),
        rrb.TimeSeriesView(name="policy balanced accuracy", origin=f"/{POLICY_BALANCED_ACCURACY}"),
        grid_columns=4,
        name="training (timeline: step)",
    )
    evaluation = rrb.Horizontal(
        rrb.Spatial2DView(name="evaluation frame", origin=f"/{EVAL_FRAME}"),
        rrb.Vertical(
            rrb.TimeSeriesView(name="evaluation action", origin=f"/{EVAL_ACTION}"),
            rrb.TimeSeriesView(name="evaluation return", origin=f"/{EVAL_RETURN}"),
        ),
        column_shares=[2, 1],
        name="evaluation (timeline: eval_step or episode)",
    )
    everything = rrb.TimeSeriesView(name="all scalars", origin="/")
    return rrb.Blueprint(
        rrb.Tabs(video, training, evaluation, everything, active_tab=0),
        rrb.TimePanel(timeline="frame"),
        collapse_panels=False,
    )


# --------------------------------------------------------------------------------------------------------------
# The rerun viewer


class RerunViewer(Viewer):
    """Logs to an explicit `rr.RecordingStream` (never the global one), so tests and several runs in one process
    do not collide. Build it with `make_viewer`."""

    enabled = True

    def __init__(self, mode: str, run_dir: Path | None, url: str | None = None, *, name: str = "run",
                 config: ViewerConfig | None = None, recording_name: str | None = None):
        import rerun as rr

        self._rr = rr
        self.cfg = config or ViewerConfig()
        self.mode = mode
        self.url: str | None = None
        self.web_url: str | None = None
        self.rrd_path = (run_dir / f"{name}.rrd") if run_dir is not None else None
        self._viewer_proc: subprocess.Popen[bytes] | None = None
        self._closed = False
        self._video_offset: dict[int, int] = {}
        self._last_pos: dict[int, np.ndarray] = {}  # last detection per video, where a gap is drawn
        self._frame_end = 0  # first free index on the `frame` axis
        self._episode_offset: dict[int, int] = {}
        self._episode_last: dict[int, int] = {}
        self._eval_end = 0
        self._raw_image_bytes = 0
        self._ratio = 1.0  # file bytes per JPEG byte, measured by the encoder thread
        self._declared_frames = 0  # expert frames announced by video_start
        self._video_every = self.cfg.video_frame_every
        self._encoder: Any = None  # the JPEG thread, started with the first frame
        self._queue: Any = None
        self._encoder_failed = False
        self._last_kept: dict[tuple[str, int], int] = {}  # (stream, video / episode) -> index of the last frame kept
        self._streams = {VIDEO_FRAME: _FrameBudget(3.0), EXPLORER_FRAME: _FrameBudget(1.0),
                         EVAL_FRAME: _FrameBudget(1.0)}
        self.n_logged: dict[str, int] = {}  # temporal rows per entity path, for tests and the closing line

        self._rec = rr.RecordingStream(APP_ID, send_properties=True)
        sinks = self._open_sinks(mode, url)
        self._rec.set_sinks(*sinks, default_blueprint=default_blueprint())
        if recording_name:
            self._rec.send_recording_name(recording_name)
        self._styles = self._build_styles()
        atexit.register(self.close)  # a run that forgets close() still gets its queued frames and its footer

    # ---- sinks ---------------------------------------------------------------------------------------------
    def _open_sinks(self, mode: str, url: str | None) -> list[Any]:
        rr = self._rr
        files = [rr.FileSink(self.rrd_path)] if self.rrd_path is not None else []
        if mode == "save":
            return files
        if mode == "spawn":
            grpc = self._spawn_native()
            if grpc is None:
                self.mode = "save"
                return files
            self.url = grpc
            return [rr.GrpcSink(grpc), *files]
        if mode == "connect":
            full, host, port = parse_url(url or DEFAULT_URL)
            if not port_open(host, port):
                if not files:
                    raise InputError(f"no rerun viewer listening at {full} (start one with `rerun`), and no run "
                                     "folder to save to instead")
                _warn(f"no rerun viewer listening at {full}; saving to {self.rrd_path} instead "
                      f"(open it later with: vidimit inspect {self.rrd_path.parent})")
                self.mode = "save"
                return files
            self.url = full
            return [rr.GrpcSink(full), *files]
        if mode == "serve":
            grpc_port = free_port(9876)
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=grpc_port)
            web_port = free_port(9090)
            while web_port == grpc_port:  # the gRPC server binds only in set_sinks, so free_port may offer it
                web_port = free_port()
            try:
                rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=server.uri)
            except Exception as e:  # a viewer that cannot start must not cost the run
                if not files:
                    raise InputError(f"could not serve the web viewer ({e}) and there is no run folder to save "
                                     "to instead") from None
                _warn(f"could not serve the web viewer ({e}); saving to {self.rrd_path} instead")
                self.mode = "save"
                return files
            self.url = server.uri
            self.web_url = web_viewer_url(web_port, server.uri)
            where = f"; also saved to {self.rrd_path}" if self.rrd_path else ""
            _warn(f"web viewer at {self.web_url} (live while this command runs{where})")
            return [server, *files]
        raise InputError(f"unknown --rerun mode {mode!r}; choose one of {', '.join(MODES)}")

    def _spawn_native(self) -> str | None:
        """Start the native viewer (or reuse one already listening) and return its gRPC URL; None -> save."""
        target = self.rrd_path if self.rrd_path is not None else "nowhere"
        if not has_display():
            if self.rrd_path is None:
                raise InputError("--rerun spawn needs a display (no DISPLAY or WAYLAND_DISPLAY) and there is no "
                                 "run folder to save to instead")
            _warn(f"no display (DISPLAY/WAYLAND_DISPLAY unset), so no live viewer; saving to {target} instead "
                  f"(open it later with: vidimit inspect {target.parent})")
            return None
        url = f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"
        if port_open("127.0.0.1", SPAWN_PORT, 0.3):
            return url  # a viewer is already open: stream into it
        env = dict(os.environ, RERUN_APP_ONLY="true")
        try:
            self._viewer_proc = subprocess.Popen(
                [str(rerun_executable()), "--port", str(SPAWN_PORT), "--expect-data-soon", "--memory-limit", "75%"],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                env=env, start_new_session=True,
            )
        except (OSError, InputError) as e:
            _warn(f"could not start the rerun viewer ({e}); saving to {target} instead")
            return None
        deadline = time.monotonic() + SPAWN_WAIT_S
        while time.monotonic() < deadline:
            if port_open("127.0.0.1", SPAWN_PORT, 0.2):
                return url
            if self._viewer_proc.poll() is not None:
                break
            time.sleep(0.1)
        code = self._viewer_proc.poll()
        why = f"it exited with code {code}" if code is not None else f"it did not listen within {SPAWN_WAIT_S:.0f} s"
        _warn(f"the rerun viewer did not start ({why}); saving to {target} instead")
        if code is None:
            self._viewer_proc.terminate()
        self._viewer_proc = None
        return None

    def _build_styles(self) -> dict[str, Any]:
        """Static series names / colours / overlay styles, each logged once, with the entity's first row (so an
        entity that never gets data does not appear); static rows do not count as logged data."""
        rr = self._rr
        styles: dict[str, Any] = {}
        lines = {
            PREDICTOR_ERROR: ("prediction error (px)", ORANGE), REWARD_ESTIMATED: ("estimated reward", GREEN),
            EXPLORER_RETURN: ("explorer return", GREEN), EXPLORER_TD_LOSS: ("TD loss", RED),
            DYNAMICS_LOSS: ("dynamics loss", RED), INFERENCE_CONFIDENCE: ("confidence", ORANGE),
            POLICY_LOSS: ("policy loss", RED), POLICY_BALANCED_ACCURACY: ("balanced accuracy", GREEN),
            EVAL_RETURN: ("return", GREEN),
        }
        for path, (label, colour) in lines.items():
            styles[path] = rr.SeriesLines(names=label, colors=colour)
        points = {INFERENCE_ACTION: ("inferred action", (60, 120, 255)), INFERENCE_TRUE_ACTION: ("true action", GREEN),
                  INFERENCE_AGREEMENT: ("agrees (1) / not (0)", RED), EVAL_ACTION: ("action", (60, 120, 255))}
        for path, (label, colour) in points.items():
            styles[path] = rr.SeriesPoints(names=label, colors=colour, marker_sizes=2.0)
        # overlay styles: static, so each frame logs only positions and labels (a third of the cost)
        styles[VIDEO_PHI] = rr.Points2D.from_fields(radii=4.0, colors=[GREEN])
        styles[PREDICTOR_NEXT_PHI] = rr.Points2D.from_fields(radii=3.0, colors=[ORANGE])
        styles[VIDEO_GAP] = rr.Boxes2D.from_fields(colors=[RED])
        return styles

    # ---- time ----------------------------------------------------------------------------------------------
    # rerun's time is per thread: each log sets exactly the timelines it belongs to (reset, then set), so a
    # training scalar never inherits a stale `frame`. The times are plain tuples so the encoder thread can set
    # them on its side too.
    def _frame_times(self, video_idx: int, frame: int) -> tuple[tuple[str, int], ...]:
        vi, f = int(video_idx), int(frame)
        off = self._video_offset.get(vi)
        if off is None:
            off = self._video_offset[vi] = self._frame_end
        self._frame_end = max(self._frame_end, off + f + 1)
        return (("frame", off + f), ("video", vi))

    def _eval_index(self, episode: int, step: int) -> int:
        """Place (episode, step) on the one `eval_step` axis; episodes are laid end to end as first seen."""
        ep, s = int(episode), int(step)
        off = self._episode_offset.get(ep)
        if off is None:
            off = self._episode_offset[ep] = self._eval_end
        self._eval_end = max(self._eval_end, off + s + 1)
        self._episode_last[ep] = max(self._episode_last.get(ep, off), off + s)
        return off + s

    def _eval_times(self, episode: int, step: int) -> tuple[tuple[str, int], ...]:
        return (("eval_step", self._eval_index(episode, step)), ("episode", int(episode)))

    def _set(self, times: tuple[tuple[str, int], ...]) -> None:
        rec = self._rec
        rec.reset_time()
        for name, value in times:
            rec.set_time(name, sequence=value)

    # ---- logging primitives --------------------------------------------------------------------------------
    def _log(self, path: str, archetype: Any) -> None:
        if path not in self.n_logged and path in self._styles:
            self._rec.log(path, self._styles.pop(path), static=True)
        self._rec.log(path, archetype)
        self.n_logged[path] = self.n_logged.get(path, 0) + 1

    def _scalar(self, path: str, value: Any) -> None:
        self._log(path, self._rr.Scalars(_as_values(value)))

    def _admit(self, path: str, key: int, index: int, every: int) -> bool:
        """Keep frame `index` of stream `path` (per video / episode `key`)? Yes for the first, then once at least
        `every` (times the budget's thinning factor) indices have passed since the last one kept. A gap rule,
        not `index % every`, so a caller that already logs only every 50th step loses nothing more. The budget
        is charged here, on the calling thread, with the stream's mean JPEG size so far: charging it when the
        encoder thread catches up would let a slow encoder admit a queue-full of frames past every threshold."""
        k = (path, int(key))
        last = self._last_kept.get(k)
        i = int(index)
        stream = self._streams[path]
        if last is not None and 0 <= i - last < every * stream.thin:
            return False
        self._last_kept[k] = i
        if not stream.active:
            self._activate(path)
        est = (stream.encoded_bytes / stream.encoded_n if stream.encoded_n
               else self.cfg.expected_frame_kb * 1e3 / self._ratio)
        if stream.add(est, self._ratio) and not stream.warned:
            stream.warned = True
            _warn(f"{path}: frames have added ~{stream.used / 1e6:.1f} MB to the file, 70% of their "
                  f"{stream.budget / 1e6:.1f} MB share; from now on 1 in {stream.thin} of the frames due, "
                  "thinning further as the share fills (see --rerun-frame-every, ViewerConfig.image_budget_mb)")
        return True

    def _activate(self, path: str) -> None:
        self._streams[path].active = True
        _share_budget(self._streams, float(self.cfg.image_budget_mb) * 1e6)

    def _image(self, path: str, frame_rgb: np.ndarray, times: tuple[tuple[str, int], ...]) -> None:
        """Hand a frame to the encoder thread. JPEG encoding is most of the viewer's cost, and OpenCV releases
        the GIL while it encodes, so on a second core it overlaps the training instead of adding to it. The
        frame is copied (a renderer may reuse its buffer); the queue is bounded, so memory is too."""
        img = np.asarray(frame_rgb)
        if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3))):
            raise ValueError(f"{path}: frames must be RGB uint8 [H, W, 3] or grey [H, W], got {img.shape} {img.dtype}")
        if self._encoder is None:
            import queue
            import threading

            self._queue = queue.Queue(maxsize=32)
            self._encoder = threading.Thread(target=self._encode_loop, name="vidimit-viewer-jpeg", daemon=True)
            self._encoder.start()
        self._queue.put((path, np.array(img, copy=True), times))

    def _encode_loop(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                self._encode_and_log(*item)
            except Exception as e:  # a viewer failure must never cost the run: say so once, keep going
                if not self._encoder_failed:
                    self._encoder_failed = True
                    _warn(f"frame logging failed ({type(e).__name__}: {e}); further frame errors are silent")
            finally:
                self._queue.task_done()

    def _encode_and_log(self, path: str, img: np.ndarray, times: tuple[tuple[str, int], ...]) -> None:
        """JPEG with OpenCV (about 2.5x faster than rerun's PIL-based `Image.compress`). Runs on the encoder thread."""
        import cv2

        if img.ndim == 3 and img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(self.cfg.jpeg_quality)])
        if not ok:  # pragma: no cover - imencode of a valid uint8 array does not fail
            raise ValueError(f"{path}: JPEG encoding failed for a {img.shape} frame")
        data = buf.tobytes()
        self._set(times)  # this thread's time
        self._log(path, self._rr.EncodedImage(contents=data, media_type="image/jpeg"))
        stream = self._streams[path]
        stream.encoded_bytes += len(data)
        stream.encoded_n += 1
        self._ratio = self._file_ratio(len(data))

    def _file_ratio(self, n_bytes: int) -> float:
        """Bytes on disk per JPEG byte logged. rerun compresses its chunks, and similar frames share much of their
        JPEG stream (about 0.5 for Flapper frames), so the budget counts what the file actually grows by: the
        file's size (+1 MB for the batch not yet flushed) over the JPEG bytes logged so far; 1 until 8 MB are
        logged or without a file."""
        self._raw_image_bytes += n_bytes
        if self.rrd_path is None or self._raw_image_bytes < 8e6:
            return 1.0
        try:
            on_disk = self.rrd_path.stat().st_size + 1e6
        except OSError:
            return 1.0
        return float(min(1.0, max(0.25, on_disk / self._raw_image_bytes)))

    # ---- the entity paths ----------------------------------------------------------------------------------
    def video_start(self, video_idx: int, n_frames: int, name: str = "") -> None:
        vi = int(video_idx)
        if vi not in self._video_offset:
            self._video_offset[vi] = self._frame_end
            self._frame_end += int(n_frames)
            self._declared_frames += int(n_frames)
            # one stride for all the frames declared so far (never lowered): even over every video when all are
            # declared before the first frame, else at least coarser for the later ones
            if not self._streams[VIDEO_FRAME].active:
                self._activate(VIDEO_FRAME)
            need = self._declared_frames * self.cfg.expected_frame_kb * 1e3
            room = max(1, int(0.7 * self._streams[VIDEO_FRAME].budget))
            self._video_every = max(self._video_every, -(-int(need) // room))
        if name:
            self._set(self._frame_times(vi, 0))
            self._log(VIDEO_SOURCE, self._rr.TextLog(f"video {vi}: {name} ({int(n_frames)} frames)"))

    def video_frame(self, video_idx: int, frame: int, frame_rgb: np.ndarray) -> None:
        if not self._admit(VIDEO_FRAME, video_idx, frame, self._video_every):
            return
        self._image(VIDEO_FRAME, frame_rgb, self._frame_times(video_idx, frame))

    def video_phi(self, video_idx: int, frame: int, pos_px: Any, label: str = "agent") -> None:
        rr = self._rr
        self._set(self._frame_times(video_idx, frame))
        pos = _as_pos(pos_px)
        # every frame sets both entities, an empty batch where there is nothing to draw, so scrubbing never shows
        # a stale detection or gap (an empty batch, not rr.Clear, which "empties all the components of an entity",
        # the static styles too as far as its docs say)
        if pos is not None:
            self._log(VIDEO_PHI, rr.Points2D([pos], labels=[label]))
            self._log(VIDEO_GAP, rr.Boxes2D(centers=_NO_XY, half_sizes=_NO_XY))
            self._last_pos[int(video_idx)] = pos
        else:
            # a miss: mark where the agent was last seen (or the frame's corner)
            centre = self._last_pos.get(int(video_idx), np.array([20.0, 20.0], np.float32))
            self._log(VIDEO_PHI, rr.Points2D(_NO_XY))
            self._log(VIDEO_GAP, rr.Boxes2D(centers=[centre], half_sizes=[[18.0, 18.0]],
                                            labels=[f"{label}: not detected"]))

    def predictor_next_phi(self, video_idx: int, frame: int, pred_pos_px: Any, error_px: float) -> None:
        rr = self._rr
        self._set(self._frame_times(video_idx, frame))
        pos = _as_pos(pred_pos_px)
        self._log(PREDICTOR_NEXT_PHI, rr.Points2D([pos], labels=["predicted"]) if pos is not None
                  else rr.Points2D(_NO_XY))
        self._scalar(PREDICTOR_ERROR, error_px)

    def reward_estimated(self, step: int, r: float) -> None:
        self.scalar(REWARD_ESTIMATED, step, r)

    def explorer_frame(self, step: int, frame_rgb: np.ndarray) -> None:
        if not self._admit(EXPLORER_FRAME, 0, step, self.cfg.explorer_frame_every):
            return
        self._image(EXPLORER_FRAME, frame_rgb, (("step", int(step)),))

    def explorer_return(self, step: int, ret: float) -> None:
        self.scalar(EXPLORER_RETURN, step, ret)

    def explorer_td_loss(self, step: int, loss: float) -> None:
        self.scalar(EXPLORER_TD_LOSS, step, loss)

    def dynamics_loss(self, step: int, loss: float) -> None:
        self.scalar(DYNAMICS_LOSS, step, loss)

    def inference_action(self, video_idx: int, frame: int, action: Any, confidence: float,
                         true_action: Any = None) -> None:
        self._set(self._frame_times(video_idx, frame))
        a = _as_values(action)
        self._scalar(INFERENCE_ACTION, a)
        self._scalar(INFERENCE_CONFIDENCE, confidence)
        if true_action is not None:
            t = _as_values(true_action)
            self._scalar(INFERENCE_TRUE_ACTION, t)
            agree = float(np.array_equal(a, t)) if a.size == 1 else float(-np.linalg.norm(a - t))
            self._scalar(INFERENCE_AGREEMENT, agree)

    def policy_loss(self, step: int, loss: float) -> None:
        self.scalar(POLICY_LOSS, step, loss)

    def policy_balanced_accuracy(self, step: int, acc: float) -> None:
        self.scalar(POLICY_BALANCED_ACCURACY, step, acc)

    def eval_frame(self, episode: int, step: int, frame_rgb: np.ndarray) -> None:
        if not self._admit(EVAL_FRAME, episode, step, self.cfg.eval_frame_every):
            self._eval_index(episode, step)  # still extends the episode's span on the axis
            return
        self._image(EVAL_FRAME, frame_rgb, self._eval_times(episode, step))

    def eval_action(self, episode: int, step: int, action: Any) -> None:
        self._set(self._eval_times(episode, step))
        self._scalar(EVAL_ACTION, action)

    def eval_return(self, episode: int, ret: float) -> None:
        ep = int(episode)
        if ep not in self._episode_last:
            self._eval_index(ep, 0)
        rec = self._rec
        rec.reset_time()
        rec.set_time("episode", sequence=ep)
        rec.set_time("eval_step", sequence=self._episode_last[ep])
        self._scalar(EVAL_RETURN, ret)

    def scalar(self, metric: str, step: int, value: float) -> None:
        if "/" not in metric or metric.startswith("/"):
            raise ValueError(f"metric names are 'stage/metric', got {metric!r}")
        self._set((("step", int(step)),))
        self._scalar(metric, value)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        if self._encoder is not None:
            self._queue.put(None)  # after every frame already queued
            self._encoder.join(timeout=300)
        with contextlib.suppress(Exception):
            self._rec.flush(timeout_sec=30.0)
        self._rec.disconnect()  # finalises the file sink (footer) and stops a served gRPC server
        if self.mode == "serve":
            _warn(f"the web viewer stopped with the run; replay it with: vidimit inspect {self.rrd_path.parent}"
                  if self.rrd_path else "the web viewer stopped with the run")



# --------------------------------------------------------------------------------------------------------------
# Construction


def make_viewer(mode: str = "off", run_dir: str | os.PathLike[str] | None = None, url: str | None = None, *,
                name: str = "run", config: ViewerConfig | None = None, recording_name: str | None = None) -> Viewer:
    """The viewer for `--rerun MODE`.

    off -> NullViewer (rerun is not even imported). save -> RUN/<name>.rrd. spawn -> a native viewer plus the
    file (no display: one warning, save). connect -> stream to `url` (default DEFAULT_URL) plus the file (nothing
    listening: one warning, save). serve -> a web viewer on localhost (URL printed) plus the file.
    An unwritable RUN is an InputError. `name` is the file stem: `learn` uses "run", a standalone `evaluate`
    should use "eval" so it does not overwrite the learn recording.
    """
    mode = (mode or "off").strip().lower()
    if mode not in MODES:
        raise InputError(f"unknown --rerun mode {mode!r}; choose one of {', '.join(MODES)}")
    if mode == "off":
        return NullViewer()
    rd = Path(run_dir) if run_dir is not None else None
    if rd is None and mode == "save":
        raise InputError("--rerun save needs a run folder to write run.rrd into (or use --rerun off)")
    if rd is not None:
        _check_writable(rd)
    return RerunViewer(mode, rd, url, name=name, config=config, recording_name=recording_name)


def _rerun_mode(value: str) -> str:
    """argparse type for --rerun: a mode, or `connect=URL` (the issue's `--rerun connect URL` in one word)."""
    mode = value.strip().lower()
    if mode.startswith("connect=") and len(mode) > len("connect="):
        return value.strip()
    if mode not in MODES:
        raise argparse.ArgumentTypeError(f"invalid choice: {value!r} (choose from {', '.join(MODES)}, connect=URL)")
    return mode


def add_rerun_args(parser: argparse.ArgumentParser, default: str = "save") -> None:
    """Add `--rerun MODE`, `--rerun-url URL`, `--rerun-frame-every K` to a command's parser (learn, evaluate)."""
    g = parser.add_argument_group("viewer (rerun)")
    g.add_argument("--rerun", type=_rerun_mode, default=default, metavar="MODE",
                   help=f"{' | '.join(MODES)} (default {default}): save writes RUN/run.rrd; spawn opens the native "
                        "viewer, connect streams to --rerun-url (or write connect=URL), serve hosts a web viewer on "
                        "localhost; the live modes also write the file. Without a display spawn, and with nothing "
                        "listening connect, fall back to save")
    g.add_argument("--rerun-url", default=None, metavar="URL",
                   help=f"viewer address for --rerun connect (default {DEFAULT_URL}; host:port or a port also work)")
    g.add_argument("--rerun-frame-every", type=int, default=None, metavar="K",
                   help=f"keep one explorer / eval frame per K steps (default {ViewerConfig.explorer_frame_every} "
                        f"and {ViewerConfig.eval_frame_every}); expert video frames are all kept while the image "
                        f"budget ({ViewerConfig.image_budget_mb:g} MB) lasts, then thinned")


def make_viewer_from_args(args: argparse.Namespace, run_dir: str | os.PathLike[str] | None, *, name: str = "run",
                          recording_name: str | None = None) -> Viewer:
    """`make_viewer` from the flags `add_rerun_args` added."""
    mode = getattr(args, "rerun", "off") or "off"
    url = getattr(args, "rerun_url", None)
    if mode.lower().startswith("connect="):
        if url:
            raise InputError(f"--rerun {mode} and --rerun-url {url}: give the viewer address once")
        mode, url = "connect", mode.split("=", 1)[1]
    if url and mode != "connect":
        raise InputError(f"--rerun-url only applies to --rerun connect (got --rerun {mode})")
    every = getattr(args, "rerun_frame_every", None)
    cfg = ViewerConfig(explorer_frame_every=every, eval_frame_every=every) if every is not None else None
    return make_viewer(mode, run_dir, url, name=name, config=cfg, recording_name=recording_name)


# --------------------------------------------------------------------------------------------------------------
# Reading a recording back (`vidimit inspect --summary`, tests)


@dataclass
class EntitySummary:
    rows: int = 0  # temporal rows
    static_rows: int = 0
    timelines: dict[str, tuple[int, int]] | None = None  # sequence timeline -> (first, last)
    components: dict[str, int] | None = None  # component ("Points2D:positions") -> rows with >= 1 instance


@dataclass
class RrdSummary:
    path: Path
    n_bytes: int
    recording_ids: list[str]
    blueprint_views: list[str]  # display names of the views in the stored blueprint
    has_footer: bool
    entities: dict[str, EntitySummary]
    log_time_s: float  # wall-clock span over which the rows were logged

    def rows(self, entity: str) -> int:
        e = self.entities.get(entity if entity.startswith("/") else f"/{entity}")
        return e.rows if e else 0


def read_rrd_summary(path: str | os.PathLike[str]) -> RrdSummary:
    """What an .rrd holds: entities, temporal rows, time ranges, the stored blueprint. InputError when the file
    is missing, not an .rrd, or cut off mid-message (an interrupted run keeps what was flushed, but no footer)."""
    import warnings

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such recording (write one with `vidimit learn ... --rerun save`)")
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            reader = RrdReader(p)
            recordings = reader.recordings()
            blueprints = reader.blueprints()
        except (RuntimeError, ValueError, OSError) as e:
            why = str(e).splitlines()[0].replace(f"Failed to read RRD file at {p}: ", "")
            raise InputError(f"{p}: not a readable rerun recording ({why})") from None
    has_footer = not any("no footer" in str(w.message) for w in caught)
    if not recordings:
        raise InputError(f"{p}: holds no recording (only {len(blueprints)} blueprint(s))")

    entities: dict[str, EntitySummary] = {}
    t_lo, t_hi = None, None
    try:
        for chunk in reader.stream(store=recordings[0]):
            e = entities.setdefault(chunk.entity_path, EntitySummary(timelines={}, components={}))
            if chunk.is_static:
                e.static_rows += chunk.num_rows
                continue
            e.rows += chunk.num_rows
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if ":" in name and name not in chunk.timeline_names:
                    col = batch.column(name)
                    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
                        n = int(pc.sum(pc.greater(pc.list_value_length(col), 0)).as_py() or 0)
                    else:
                        n = len(col) - col.null_count
                    e.components[name] = e.components.get(name, 0) + n
            for tl in chunk.timeline_names:
                col = batch.column(tl)
                if tl == "log_time":
                    vals = col.cast("int64").to_numpy(zero_copy_only=False)
                    lo, hi = int(vals.min()), int(vals.max())
                    t_lo = lo if t_lo is None else min(t_lo, lo)
                    t_hi = hi if t_hi is None else max(t_hi, hi)
                    continue
                vals = col.to_numpy(zero_copy_only=False)
                lo, hi = int(vals.min()), int(vals.max())
                old = e.timelines.get(tl)
                e.timelines[tl] = (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))
        views: list[str] = []
        if blueprints:
            for chunk in reader.stream(store=blueprints[0]):
                batch = chunk.to_record_batch()
                for col in ("ViewBlueprint:display_name", "ContainerBlueprint:display_name"):
                    if col in batch.schema.names:
                        views += [str(v[0] if isinstance(v, list) else v)
                                  for v in batch.column(col).to_pylist() if v]
    except (RuntimeError, ValueError, OSError) as e:
        raise InputError(f"{p}: recording is corrupt or cut off ({str(e).splitlines()[0]})") from None
    return RrdSummary(
        path=p, n_bytes=p.stat().st_size, recording_ids=[r.recording_id for r in recordings],
        blueprint_views=sorted(views), has_footer=has_footer, entities=dict(sorted(entities.items())),
        log_time_s=((t_hi - t_lo) / 1e9) if t_lo is not None and t_hi is not None else 0.0,
    )
