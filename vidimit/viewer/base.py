"""What every stage may call: the entity paths, the `Viewer` API (one method per entity path) and `NullViewer`.

No rerun here: a stage that takes `viewer: Viewer = NullViewer()` imports only this.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.errors import InputError

# Entity paths (one logging method each; see the table in vidimit.viewer).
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
REFINE_MEAN_LENGTH = "refine/mean_length"  # and every other refine/... curve, on the refine_env_steps timeline

ENTITY_PATHS = (
    VIDEO_FRAME, VIDEO_PHI, VIDEO_GAP, PREDICTOR_NEXT_PHI, PREDICTOR_ERROR, REWARD_ESTIMATED, EXPLORER_RETURN,
    EXPLORER_TD_LOSS, EXPLORER_FRAME, DYNAMICS_LOSS, INFERENCE_ACTION, INFERENCE_CONFIDENCE, INFERENCE_TRUE_ACTION,
    INFERENCE_AGREEMENT, POLICY_LOSS, POLICY_BALANCED_ACCURACY, EVAL_FRAME, EVAL_ACTION, EVAL_RETURN,
    REFINE_MEAN_LENGTH,
)

NO_XY = np.zeros((0, 2), np.float32)  # an empty batch of positions: "nothing here at this time"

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

    def video_frames_wanted(self) -> tuple[int, int] | None:
        """(k, JPEG quality): a video decoded in another process (learn --workers) sends every k-th frame, encoded
        there, to `video_frame_jpeg`; None (the default): the viewer wants no expert frames. Call it after every
        `video_start`, which sets k."""
        return None

    def video_frame_jpeg(self, video_idx: int, frame: int, jpeg: bytes) -> None:
        """`video_frame` for a frame already JPEG-encoded (by a worker process), at the quality asked for."""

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

    def refine_signal(self, metric: str, env_steps: int, value: float) -> None:
        """A point of the refine curve (`refine/...`, e.g. the candidates' mean episode length) against refine's
        own env steps, on the `refine_env_steps` timeline."""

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
