"""The default layout of every vidimit recording (a blueprint in code, stored in the .rrd)."""

from __future__ import annotations

from typing import Any

from vidimit.viewer.base import (
    DYNAMICS_LOSS,
    EVAL_ACTION,
    EVAL_FRAME,
    EVAL_RETURN,
    EXPLORER_FRAME,
    EXPLORER_RETURN,
    EXPLORER_TD_LOSS,
    INFERENCE_ACTION,
    INFERENCE_AGREEMENT,
    INFERENCE_CONFIDENCE,
    INFERENCE_TRUE_ACTION,
    POLICY_BALANCED_ACCURACY,
    POLICY_LOSS,
    PREDICTOR_ERROR,
    PREDICTOR_NEXT_PHI,
    REFINE_MEAN_LENGTH,
    REWARD_ESTIMATED,
    VIDEO_FRAME,
    VIDEO_GAP,
    VIDEO_PHI,
    VIDEO_SOURCE,
)


def default_blueprint(evaluation: bool = False) -> Any:
    """Four tabs: the expert video with the detection and prediction overlaid; training curves; evaluation;
    every scalar. The time panel starts on `frame` (switch to `step` for the training tab, `eval_step` for eval);
    a recording of an evaluation (`evaluation`) opens on its own tab and timeline instead."""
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
        rrb.TimeSeriesView(name="refine: mean episode length (timeline: refine_env_steps)",
                           origin=f"/{REFINE_MEAN_LENGTH}"),
        grid_columns=4,
        name="training (timeline: step)",
    )
    evaluation_tab = rrb.Horizontal(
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
        rrb.Tabs(video, training, evaluation_tab, everything, active_tab=2 if evaluation else 0),
        rrb.TimePanel(timeline="eval_step" if evaluation else "frame"),
        collapse_panels=False,
    )
