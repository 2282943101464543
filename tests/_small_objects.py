"""Shared by tests/test_frames.py and bench/bench_small_objects.py: how visible a 2x4-px object stays at 80x80."""

from __future__ import annotations

from typing import Any

import numpy as np


def _frame(game: str) -> tuple[np.ndarray, int, int]:
    """A real env frame and the top-left of an empty block to place objects in."""
    from vidimit.envs import make_env

    if game == "catcher":
        env = make_env("catcher")
        frame, _ = env.reset(seed=0, options={"paddle_x": 0})
        return frame, 60, 60  # the sky, away from the stars' columns near there
    env = make_env("flapper")
    frame, _ = env.reset(seed=0)  # the pipes start off screen: the sky is empty above the bird's row
    return frame, 150, 40


def small_object_visibility(game: str) -> dict[str, Any]:
    """Peak |change| of the 80x80 input over every resize phase of a 2x4 object (grey levels)."""
    import cv2

    from vidimit.envs.catcher import OBJ_H, OBJ_W, OBJECT_COLOR
    from vidimit.frames import FRAME_SIZE, preprocess

    frame, x0, y0 = _frame(game)
    H, W = frame.shape[:2]
    grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(float)

    def area(f: np.ndarray) -> np.ndarray:
        g = cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)
        return cv2.resize(g, (FRAME_SIZE, FRAME_SIZE), interpolation=cv2.INTER_AREA).astype(int)

    base, base_area = preprocess(frame).astype(int), area(frame)
    obj_grey = float(cv2.cvtColor(np.array([[OBJECT_COLOR]], np.uint8), cv2.COLOR_RGB2GRAY)[0, 0])
    peaks, peaks_area, contrast = [], [], []
    for y in range(y0, y0 + int(np.ceil(2 * H / FRAME_SIZE)) + 1):
        for x in range(x0, x0 + int(np.ceil(2 * W / FRAME_SIZE)) + 1):
            f = frame.copy()
            f[y:y + OBJ_H, x:x + OBJ_W] = OBJECT_COLOR
            peaks.append(np.abs(preprocess(f).astype(int) - base).max())
            peaks_area.append(np.abs(area(f) - base_area).max())
            contrast.append(abs(obj_grey - grey[y:y + OBJ_H, x:x + OBJ_W].mean()))
    return {"size": f"{W}x{H}", "contrast": float(np.min(contrast)), "worst": float(np.min(peaks)),
            "median": float(np.median(peaks)), "area_worst": float(np.min(peaks_area)), "n": len(peaks)}
