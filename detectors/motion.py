"""The motion prior every detector shares: the agent is the thing that moves.

A game's scenery can look exactly like its agent (a paddle whose colour also fills a floor band: the
band matches a flat paddle sprite *better* than the blurred, codec-ringed paddle itself). Appearance
alone cannot tell them apart; motion can. `StaticModel` remembers, on a coarse grid, which parts of the
scene have never changed while it watched; a candidate lying entirely on never-changed cells is
scenery, and a detector prefers any candidate that is not (and only falls back on a static one when
nothing else fits: an agent that has not moved yet is static too).

Why "changed lately" and not a temporal median: a detector sees one frame at a time (the explorer's env
frames come that way), scrolling backgrounds make a median meaningless, and the question asked is only
"has anything moved here lately?" (not "ever": a pipe scrolling over a look-alike once must not make it
the agent for the rest of the video). Cheap: the luma of a strided sample of the frame every `every`
frames into a short ring; the comparison runs only when a detector asks (a whole-frame
search, a verification). The model is kept across `reset()` while the frame size stays the same: the
scenery belongs to the game, not to one video, and the first frame after a reset is always sampled, so
an agent that appears at its start pose is a change.

`track_warnings` is the after-the-fact check: a track that never moves, or jumps further between two
frames than the agent ever moves, gets a one-line warning naming the video and what to check.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vidimit.types import Track


class StaticModel:
    """Which cells of the scene have not changed lately. Cell (i, j) samples frame pixel (c*j + c//2, c*i + c//2).

    A cell is static when it kept its value (within `threshold`) over the last `window` samples, one every `every`
    frames: scenery is, even where a pipe or a cloud passes over it now and then; the agent's cells are not,
    unless it rests. The per-frame cost is one strided copy every `every` frames (a few microseconds: this runs on
    the default detector's hot path); the comparison happens only when a detector asks.
    """

    def __init__(self, cell: int = 2, every: int = 8, threshold: int = 24, window: int = 6,
                 static_share: float = 0.8):
        self.cell, self.every, self.threshold = int(cell), int(every), int(threshold)
        self.window = int(window)
        self.static_share = float(static_share)  # a sprite-shaped place is static when this share of it is
        self.clear()

    def clear(self) -> None:
        from collections import deque

        self._ring: deque[np.ndarray] = deque(maxlen=self.window)
        self._tick = 0
        self._cells: np.ndarray | None = None  # cached answer for the current ring
        self._cells_tick = (-1, -1)
        self._n = 0  # samples taken

    @property
    def ready(self) -> bool:
        """Enough evidence to call something static: a full window of samples."""
        return len(self._ring) == self.window

    def observe(self, frame_rgb: np.ndarray, force: bool = False) -> None:
        """Feed one frame (every frame: only every `every`-th is sampled, unless `force`). A frame of another size
        starts the model afresh."""
        self._tick += 1
        if not force and (self._tick - 1) % self.every:
            return
        g = self._sample(frame_rgb)
        if self._ring and self._ring[-1].shape != g.shape:
            self._ring.clear()
        self._ring.append(g)
        self._n += 1

    def _sample(self, frame_rgb: np.ndarray) -> np.ndarray:
        import cv2

        c = self.cell
        if c > 1:  # green, the luma's largest part: one strided copy, cheap enough for the default detector
            return np.ascontiguousarray(frame_rgb[c // 2::c, c // 2::c, 1])
        # every pixel (thin sprites): luma, since codecs keep it at full resolution while a thin stroke's colour
        # bleeds (chroma is subsampled) with whatever moves beside it, so a static 1-px line would seem to change
        return cv2.cvtColor(np.ascontiguousarray(frame_rgb), cv2.COLOR_RGB2GRAY)

    def prime(self, frames_rgb: list[np.ndarray]) -> None:
        """Sample a video's first frames (every `every`-th) before detecting in them."""
        for f in frames_rgb[::self.every]:
            self.observe(f, force=True)

    def _static_cells(self, frame_rgb: np.ndarray) -> np.ndarray | None:
        """[h, w] bool: the cell kept its value over the ring's samples AND has it in `frame_rgb` (the frame being
        searched: between samples the agent may have moved onto cells that were constant in every sample)."""
        if not self.ready:
            return None
        if self._cells_tick != (self._n, self._tick):
            import cv2

            mx = mn = self._sample(frame_rgb)
            if mx.shape != self._ring[0].shape:
                return None
            for g in self._ring:
                mx, mn = cv2.max(mx, g), cv2.min(mn, g)
            self._cells = cv2.subtract(mx, mn) <= self.threshold
            self._cells_tick = (self._n, self._tick)
        return self._cells

    def is_static_under(self, frame_rgb: np.ndarray, mask: np.ndarray, x0: int, y0: int) -> bool:
        """Whether (nearly: `static_share`, codec noise flickers) no pixel under `mask` [h, w] (nonzero = the
        sprite) placed with its top-left at frame pixel (x0, y0) changed lately; pixels outside the frame do not
        count. False when the model is not ready."""
        st = self._static_cells(frame_rgb)
        if st is None:
            return False
        c = self.cell
        ys, xs = np.nonzero(mask)
        i, j = (ys + y0) // c, (xs + x0) // c
        ok = (i >= 0) & (j >= 0) & (i < st.shape[0]) & (j < st.shape[1])
        return bool(ok.any()) and float(st[i[ok], j[ok]].mean()) >= self.static_share

    def changed_mask(self, frame_rgb: np.ndarray) -> np.ndarray | None:
        """[H, W] bool at the frame's resolution: pixels whose cell changed lately (None when not ready)."""
        shape = frame_rgb.shape[:2]
        st = self._static_cells(frame_rgb)
        if st is None:
            return None
        c = self.cell
        m = np.repeat(np.repeat(~st, c, 0), c, 1)
        out = np.zeros(shape, bool)
        h, w = min(shape[0], m.shape[0]), min(shape[1], m.shape[1])
        out[:h, :w] = m[:h, :w]
        return out


def static_cell(sprites_rgba: list[np.ndarray]) -> int:
    """The static model's grid for these sprites: a quarter of their thickness (twice the largest distance from a
    pixel of the opaque mask to its edge), 1..4 px. A cell samples one pixel, so a 1-px stroke or a 4-px-tall
    paddle needs every pixel, while a bird's body is seen at a sixteenth of the cost."""
    import cv2

    thick = []
    for s in sprites_rgba:
        m = np.pad((s[..., 3] >= 128).astype(np.uint8), 1)
        thick.append(2.0 * float(cv2.distanceTransform(m, cv2.DIST_L2, 3).max()))
    return int(np.clip(min(thick) // 4, 1, 4)) if thick else 1


def track_warnings(track: Track, name: str | None = None, still_px: float = 1.0, min_frames: int = 10) -> list[str]:
    """One-line warnings for a track that cannot be the agent: it never moves, or it jumps impossibly.

    never moves: every found position lies within `still_px` of the others (in x and y) over >= `min_frames`
      found frames. An agent that never moves gives no evidence to learn from, and a detector locked onto
      scenery that looks like the sprite gives exactly this.
    jumps: a step between two detections at most 3 frames apart longer than max(8 px, 6 x the 90th percentile of
      the steps between consecutive frames): the agent does not teleport, a detector switching between it and a
      look-alike does. Up to 3 frames apart: a detector that starts each video afresh may lose the agent for a frame
      or two where it jumps, then find it again far away.
    """
    src = name or track.source or "track"
    f = track.found
    out: list[str] = []
    if int(f.sum()) < min_frames:
        return out
    p = track.pos_px[f].astype(np.float64)
    span = p.max(axis=0) - p.min(axis=0)
    if float(span.max()) <= still_px:
        out.append(f"warning: {Path(src).name}: the detected agent never moves (it stays within {span.max():.1f} px "
                   f"over {int(f.sum())} frames): the detector may be locked on scenery that looks like the sprite; "
                   f"look at `vidimit detect {src} --out t.npz --preview preview.mp4` and check --detector")
        return out
    both = f[1:] & f[:-1]
    if both.sum() >= min_frames:
        step = np.linalg.norm(np.diff(track.pos_px.astype(np.float64), axis=0), axis=1)[both]
        limit = max(8.0, 6.0 * float(np.percentile(step, 90)))
        idx = np.flatnonzero(f)
        near = np.diff(idx) <= 3  # detections at most 3 frames apart (2 missed between them)
        hop = np.linalg.norm(np.diff(p, axis=0), axis=1)[near]
        big = hop > limit
        if big.any():
            t = int(idx[1:][near][np.argmax(hop)])
            out.append(f"warning: {Path(src).name}: the detected agent jumps {int(big.sum())} time(s) further than "
                       f"{limit:.0f} px between nearby frames (largest {hop.max():.0f} px, at frame {t}): the "
                       f"detector may switch between the agent and a look-alike; look at `vidimit detect {src} "
                       f"--out t.npz --preview preview.mp4` and check --detector")
    return out
