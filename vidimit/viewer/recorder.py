"""`RerunViewer`: the Viewer that logs, to an explicit rerun RecordingStream (the file and/or a live viewer).

One method per entity path (vidimit.viewer's table), in the order of the data flow: expert video, predictor,
reward and explorer, dynamics, inference, policy, evaluation. Frames go through a JPEG thread and the image
budget (vidimit.viewer.frames); scalars and overlays are logged as they come.
"""

from __future__ import annotations

import atexit
import contextlib
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.viewer.base import (
    DYNAMICS_LOSS,
    EVAL_ACTION,
    EVAL_FRAME,
    EVAL_RETURN,
    EXPLORER_FRAME,
    EXPLORER_RETURN,
    EXPLORER_TD_LOSS,
    GREEN,
    INFERENCE_ACTION,
    INFERENCE_AGREEMENT,
    INFERENCE_CONFIDENCE,
    INFERENCE_TRUE_ACTION,
    NO_XY,
    ORANGE,
    POLICY_BALANCED_ACCURACY,
    POLICY_LOSS,
    PREDICTOR_ERROR,
    PREDICTOR_NEXT_PHI,
    RED,
    REWARD_ESTIMATED,
    VIDEO_FRAME,
    VIDEO_GAP,
    VIDEO_PHI,
    VIDEO_SOURCE,
    Viewer,
    ViewerConfig,
)
from vidimit.viewer.blueprint import default_blueprint
from vidimit.viewer.frames import FrameBudget, share_budget
from vidimit.viewer.sinks import APP_ID, open_sinks, warn


def as_pos(pos_px: Any) -> np.ndarray | None:
    """(x, y) as float32 [2], or None for a miss (None, NaN, wrong shape)."""
    if pos_px is None:
        return None
    p = np.asarray(pos_px, dtype=np.float64).reshape(-1)
    if p.size < 2 or not np.all(np.isfinite(p[:2])):
        return None
    return p[:2].astype(np.float32)


def as_values(x: Any) -> np.ndarray:
    """A discrete action (int) or a continuous one ([A] floats) as the float64 vector Scalars wants."""
    return np.atleast_1d(np.asarray(x, dtype=np.float64)).reshape(-1)


class RerunViewer(Viewer):
    """Logs to an explicit `rr.RecordingStream` (never the global one), so tests and several runs in one process
    do not collide. Build it with `make_viewer`."""

    enabled = True

    def __init__(self, mode: str, run_dir: Path | None, url: str | None = None, *, name: str = "run",
                 config: ViewerConfig | None = None, recording_name: str | None = None):
        import rerun as rr

        self._rr = rr
        self.cfg = config or ViewerConfig()
        self.rrd_path = (run_dir / f"{name}.rrd") if run_dir is not None else None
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
        self._streams = {VIDEO_FRAME: FrameBudget(3.0), EXPLORER_FRAME: FrameBudget(1.0),
                         EVAL_FRAME: FrameBudget(1.0)}
        self.n_logged: dict[str, int] = {}  # temporal rows per entity path, for tests and the closing line

        self._rec = rr.RecordingStream(APP_ID, send_properties=True)
        opened = open_sinks(rr, mode, self.rrd_path, url)
        self.mode, self.url, self.web_url = opened.mode, opened.url, opened.web_url
        self._rec.set_sinks(*opened.sinks, default_blueprint=default_blueprint(evaluation=name.startswith("eval")))
        if recording_name:
            self._rec.send_recording_name(recording_name)
        self._styles = self._build_styles()
        atexit.register(self.close)  # a run that forgets close() still gets its queued frames and its footer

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
        self._log(path, self._rr.Scalars(as_values(value)))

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
            warn(f"{path}: frames have added ~{stream.used / 1e6:.1f} MB to the file, 70% of their "
                  f"{stream.budget / 1e6:.1f} MB share; from now on 1 in {stream.thin} of the frames due, "
                  "thinning further as the share fills (see --rerun-frame-every, ViewerConfig.image_budget_mb)")
        return True

    def _activate(self, path: str) -> None:
        self._streams[path].active = True
        share_budget(self._streams, float(self.cfg.image_budget_mb) * 1e6)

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
                    warn(f"frame logging failed ({type(e).__name__}: {e}); further frame errors are silent")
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

    # ---- expert video: video/* (timelines frame, video) ------------------------------------------------------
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

    def video_frames_wanted(self) -> tuple[int, int] | None:
        return max(1, int(self._video_every)), int(self.cfg.jpeg_quality)

    def video_frame_jpeg(self, video_idx: int, frame: int, jpeg: bytes) -> None:
        if not self._admit(VIDEO_FRAME, video_idx, frame, self._video_every):
            return
        self._set(self._frame_times(video_idx, frame))
        self._log(VIDEO_FRAME, self._rr.EncodedImage(contents=bytes(jpeg), media_type="image/jpeg"))
        stream = self._streams[VIDEO_FRAME]
        stream.encoded_bytes += len(jpeg)
        stream.encoded_n += 1
        self._ratio = self._file_ratio(len(jpeg))

    def video_phi(self, video_idx: int, frame: int, pos_px: Any, label: str = "agent") -> None:
        rr = self._rr
        self._set(self._frame_times(video_idx, frame))
        pos = as_pos(pos_px)
        # every frame sets both entities, an empty batch where there is nothing to draw, so scrubbing never shows
        # a stale detection or gap (an empty batch, not rr.Clear, which "empties all the components of an entity",
        # the static styles too as far as its docs say)
        if pos is not None:
            self._log(VIDEO_PHI, rr.Points2D([pos], labels=[label]))
            self._log(VIDEO_GAP, rr.Boxes2D(centers=NO_XY, half_sizes=NO_XY))
            self._last_pos[int(video_idx)] = pos
        else:
            # a miss: mark where the agent was last seen (or the frame's corner)
            centre = self._last_pos.get(int(video_idx), np.array([20.0, 20.0], np.float32))
            self._log(VIDEO_PHI, rr.Points2D(NO_XY))
            self._log(VIDEO_GAP, rr.Boxes2D(centers=[centre], half_sizes=[[18.0, 18.0]],
                                            labels=[f"{label}: not detected"]))

    # ---- predictor: predictor/next_phi, predictor/error (on the expert video) --------------------------------
    def predictor_next_phi(self, video_idx: int, frame: int, pred_pos_px: Any, error_px: float) -> None:
        rr = self._rr
        self._set(self._frame_times(video_idx, frame))
        pos = as_pos(pred_pos_px)
        self._log(PREDICTOR_NEXT_PHI, rr.Points2D([pos], labels=["predicted"]) if pos is not None
                  else rr.Points2D(NO_XY))
        self._scalar(PREDICTOR_ERROR, error_px)

    # ---- reward and explorer: reward/estimated, explorer/* (timeline step) -----------------------------------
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

    # ---- dynamics: dynamics/loss (step) ---------------------------------------------------------------------
    def dynamics_loss(self, step: int, loss: float) -> None:
        self.scalar(DYNAMICS_LOSS, step, loss)

    # ---- inference: inference/* (on the expert video) ---------------------------------------------------------
    def inference_action(self, video_idx: int, frame: int, action: Any, confidence: float,
                         true_action: Any = None) -> None:
        self._set(self._frame_times(video_idx, frame))
        a = as_values(action)
        self._scalar(INFERENCE_ACTION, a)
        self._scalar(INFERENCE_CONFIDENCE, confidence)
        if true_action is not None:
            t = as_values(true_action)
            self._scalar(INFERENCE_TRUE_ACTION, t)
            agree = float(np.array_equal(a, t)) if a.size == 1 else float(-np.linalg.norm(a - t))
            self._scalar(INFERENCE_AGREEMENT, agree)

    # ---- policy: policy/* (step) ----------------------------------------------------------------------------
    def policy_loss(self, step: int, loss: float) -> None:
        self.scalar(POLICY_LOSS, step, loss)

    def policy_balanced_accuracy(self, step: int, acc: float) -> None:
        self.scalar(POLICY_BALANCED_ACCURACY, step, acc)

    # ---- evaluation: eval/* (timelines eval_step, episode) ---------------------------------------------------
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

    # ---- refine's curve (refine_env_steps) --------------------------------------------------------------------
    def refine_signal(self, metric: str, env_steps: int, value: float) -> None:
        if not metric.startswith("refine/"):
            raise ValueError(f"refine curves are 'refine/...', got {metric!r}")
        self._set((("refine_env_steps", int(env_steps)),))
        self._scalar(metric, value)

    # ---- any other stage/metric (step) -----------------------------------------------------------------------
    def scalar(self, metric: str, step: int, value: float) -> None:
        if "/" not in metric or metric.startswith("/"):
            raise ValueError(f"metric names are 'stage/metric', got {metric!r}")
        self._set((("step", int(step)),))
        self._scalar(metric, value)

    # ---- the end ----------------------------------------------------------------------------------------------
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
            warn(f"the web viewer stopped with the run; replay it with: vidimit inspect {self.rrd_path.parent}"
                  if self.rrd_path else "the web viewer stopped with the run")
