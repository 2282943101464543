"""The rerun side channel: what vidimit saw and decided, frame by frame. The only package that imports rerun.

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

The package, by concern: `base` (the entity paths, `Viewer`, `NullViewer`, `ViewerConfig`: what stages call; no
rerun), `sinks` (where a recording goes: the file, a spawned or running viewer, a served web viewer; display and
port probes), `blueprint` (the default layout), `frames` (the image budget), `recorder` (`RerunViewer`: one
logging method per entity path, grouped by stage), `rrd` (reading a recording back for `inspect --summary` and
tests), `replay` (`vidimit inspect`: a run's recordings in a private viewer), and here the construction from
`--rerun` flags.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from vidimit.errors import InputError
from vidimit.viewer.base import (
    DYNAMICS_LOSS,
    ENTITY_PATHS,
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
    NullViewer,
    Viewer,
    ViewerConfig,
)
from vidimit.viewer.blueprint import default_blueprint
from vidimit.viewer.recorder import RerunViewer
from vidimit.viewer.rrd import EntitySummary, RrdSummary, read_rrd_summary
from vidimit.viewer.sinks import (
    APP_ID,
    DEFAULT_URL,
    MODES,
    SPAWN_PORT,
    check_writable,
    free_port,
    has_display,
    parse_url,
    port_open,
    rerun_executable,
    web_viewer_url,
)

__all__ = [
    "APP_ID",
    "DEFAULT_URL",
    "DYNAMICS_LOSS",
    "ENTITY_PATHS",
    "EVAL_ACTION",
    "EVAL_FRAME",
    "EVAL_RETURN",
    "EXPLORER_FRAME",
    "EXPLORER_RETURN",
    "EXPLORER_TD_LOSS",
    "INFERENCE_ACTION",
    "INFERENCE_AGREEMENT",
    "INFERENCE_CONFIDENCE",
    "INFERENCE_TRUE_ACTION",
    "MODES",
    "POLICY_BALANCED_ACCURACY",
    "POLICY_LOSS",
    "PREDICTOR_ERROR",
    "PREDICTOR_NEXT_PHI",
    "REFINE_MEAN_LENGTH",
    "REWARD_ESTIMATED",
    "SPAWN_PORT",
    "VIDEO_FRAME",
    "VIDEO_GAP",
    "VIDEO_PHI",
    "VIDEO_SOURCE",
    "EntitySummary",
    "NullViewer",
    "RerunViewer",
    "RrdSummary",
    "Viewer",
    "ViewerConfig",
    "add_rerun_args",
    "default_blueprint",
    "free_port",
    "has_display",
    "make_viewer",
    "make_viewer_from_args",
    "parse_url",
    "port_open",
    "read_rrd_summary",
    "rerun_executable",
    "web_viewer_url",
]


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
        check_writable(rd)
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
