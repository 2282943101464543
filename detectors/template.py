"""`template:PATH[,PATH...]`: find a sprite given only its images, in a game vidimit has never seen.

Why this design:
- The sprite's colours are known exactly (the PNG), the background is not (textured, scrolling,
  any palette). So we match only the sprite's own pixels: masked sum of squared differences over
  the fully opaque pixels, eroded by one more, so edge pixels (whose colour depends on the game's
  interpolation, the codec's ringing and the background) never count.
- Luma, not colour: video codecs keep luma at full resolution and halve chroma (a colour key on mp4v
  frames was tried for the default detector and lost pixels everywhere), and one channel is cheaper.
  Frame and templates are both blurred 3x3, which makes the match insensitive to how the game
  interpolates its rotation (pygame's nearest neighbour, bilinear).
- Rotation: templates are rotated about the sprite's centre on a 1-degree grid (bilinear on
  premultiplied alpha), built lazily, each on a canvas of pygame.transform.rotate's size so the
  matched top-left is the corner a classic game blits at. Animation frames: every PATH is one sprite.
- Motion prior, cheapest first (decode is ~0.2 ms/frame and detection must cost a fraction of it):
  1. fast path: 64 edge points per template, compared in one numpy gather at the predicted pose
     (constant acceleration; the angle and its two neighbours; the animation frame expected from the
     learned frame order first), then at poses the agent jumped to before (a flap lands at the same
     angle and speed each time), accepted only under a strict threshold;
  2. local: masked matching in a small window at the predicted angle, then an angle-window climb;
  3. wide: every sprite at coarse angles at half resolution in a large window, refined;
  4. global: the whole frame at half resolution (throttled while the agent stays lost).
- Sub-pixel: a parabola through the SSD minimum and its neighbours, in x and y (and in the angle).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from vidimit.detectors._kernels import fast_eval
from vidimit.detectors.base import NOT_FOUND, Detection, Detector, pygame_rotated_size
from vidimit.detectors.motion import StaticModel, static_cell
from vidimit.errors import InputError


@dataclass(frozen=True)
class TemplateConfig:
    """Search settings. Angles are counter-clockwise on screen (pygame's sign), in degrees."""

    angle_min_deg: float = -100.0  # the rotation range searched (the issue asks for at least -90..+45)
    angle_max_deg: float = 60.0
    angle_step_deg: float = 1.0  # template grid; hill-climbing moves one step at a time
    coarse_step_deg: float = 10.0  # wide / global search angle stride
    local_radius_px: int = 5  # window half-size around the predicted position
    wide_radius_px: int = 36  # window half-size when the local search fails (a flap's velocity jump)
    max_nrms: float = 0.6  # RMS luma difference over the sprite interior, relative to the sprite's own luma spread,
    #                        above which the agent is "not found" (a random placement scores ~1.4)
    erode_px: int = 1  # mask erosion beyond the fully opaque pixels (edge pixels never count)
    global_candidates: int = 3  # half-resolution hits refined at full resolution
    global_retry_max: int = 16  # while lost, the whole-frame search runs at most every this many frames
    render: str = "auto"  # how the game rotates its sprite: "smooth" (bilinear), "pygame" (transform.rotate), "auto"
    render_votes: int = 5  # "auto" decides on this many first detections
    fast: bool = True  # try a sparse-point match at the predicted pose first (see _fast)
    fast_points: int = 48  # sample points per template (edges, mostly)
    fast_radius_px: int = 2  # its window half-size
    fast_nrms: float = 0.12  # its strict acceptance: the exact pose scores ~0.05-0.08 after mp4v, 1 degree off ~0.08,
    #                          2 degrees off ~0.14; anything worse goes to the full search
    verify_every: int = 16  # while the track has not moved for this many frames and sits on never-changed scenery,
    #                         look for a candidate that is not static (see vidimit.detectors.motion) this often
    moved_px: float = 2.0  # a track that has moved this far from where it was found is verified: its first pose may be
    #                        remembered as the next video's start pose


class _Tpl(NamedTuple):
    gray: np.ndarray  # [h, w] uint8
    mask: np.ndarray  # [h, w] float32 0/1 (eroded)
    n: int  # mask pixels
    w: int
    h: int
    std: float  # luma spread inside the mask: the scale a mismatch is judged against
    bw: int  # the bounding box pygame.transform.rotate gives (the canvas may be a pixel larger, see _build)
    bh: int


class _Hit(NamedTuple):
    rms: float
    sprite: int
    ai: int  # angle index
    tlx: int  # integer top-left of the template in the frame
    tly: int
    dx: float  # sub-pixel offset of the top-left
    dy: float
    on_border: bool
    nrms: float  # rms / the template's luma spread


def _luma(rgb: np.ndarray) -> np.ndarray:
    """The frame's luma, blurred 3x3 exactly as the templates are."""
    import cv2

    return cv2.GaussianBlur(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY), (3, 3), 0)


def load_sprite(path: str | os.PathLike[str]) -> np.ndarray:
    """A sprite image -> RGBA uint8 [h, w, 4] (alpha = mask; an image without alpha is fully opaque)."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise InputError(f"template {p}: no such file")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim not in (2, 3):
        raise InputError(f"template {p}: not an image OpenCV can read (give a PNG whose alpha is the sprite mask)")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGRA)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
    rgba = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    if int((rgba[..., 3] >= 128).sum()) < 9:
        raise InputError(f"template {p}: fewer than 9 opaque pixels; the alpha channel must mark the sprite")
    return rgba


class TemplateDetector:
    """Masked template matching over rotations and animation frames, with a motion prior.

    sprites_rgba: the animation frames, RGBA uint8 [h, w, 4] each (alpha = mask). They should share one
    rotation centre: the centre of each image, as pygame rotates it.
    """

    def __init__(self, sprites_rgba: list[np.ndarray], cfg: TemplateConfig | None = None, name: str = "template"):
        if not sprites_rgba:
            raise InputError("template detector: no sprite image given")
        self.cfg = cfg or TemplateConfig()
        self.name = name
        self.sprites = [np.ascontiguousarray(s) for s in sprites_rgba]
        for s in self.sprites:
            if s.ndim != 3 or s.shape[2] != 4 or s.dtype != np.uint8:
                raise ValueError(f"sprites must be RGBA uint8 [h, w, 4], got {s.shape} {s.dtype}")
        c = self.cfg
        n = round((c.angle_max_deg - c.angle_min_deg) / c.angle_step_deg) + 1
        self.angles_deg = c.angle_min_deg + c.angle_step_deg * np.arange(n)
        self._ai0 = int(np.argmin(np.abs(self.angles_deg)))  # start the search upright
        self._coarse = max(1, round(c.coarse_step_deg / c.angle_step_deg))
        # how the game rotates its sprite: "auto" starts smooth and switches to pygame's nearest neighbour when
        # that matches the first detections clearly better (see _vote_render)
        self._render = "pygame" if self.cfg.render == "pygame" else "smooth"
        self._render_votes: list[float] = [] if self.cfg.render == "auto" else [math.nan]
        self._cache: dict[tuple[int, int], _Tpl] = {}
        self._cache_half: dict[tuple[int, int], _Tpl | None] = {}
        diag = max(math.hypot(s.shape[0], s.shape[1]) for s in self.sprites)
        self._half_ext = math.ceil(diag / 2) + 2  # half-size of any rotated template, with margin
        r = self.cfg.fast_radius_px
        # the fast path's window: a square of side _fast_rw around the pose, just large enough for every rotated
        # canvas (its parity-padded pygame size) shifted by +-r
        big = max(max(bw + (bw - s.shape[1]) % 2, bh + (bh - s.shape[0]) % 2)
                  for s in self.sprites for bw, bh in (pygame_rotated_size(s.shape[1], s.shape[0], a)
                                                       for a in self.angles_deg))
        self._fast_e = big - (big - 1) // 2 + r
        self._fast_rw = 2 * self._fast_e + 1
        gy, gx = np.mgrid[-r:r + 1, -r:r + 1]
        self._fast_grid = (gy * self._fast_rw + gx).ravel().astype(np.int64)
        self._cache_sparse: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, float]] = {}
        # poses the agent jumped to (angle index, velocity after the jump) -> count: a flap in Flappy always
        # lands at the same angle and speed, so the fast path can try it before the expensive searches. Kept
        # across reset(): it describes the game's motion, not one video's positions (it changes speed only).
        self._jumps: dict[tuple[int, int, int], int] = {}
        self._runs: dict[int, int] = {}  # how long an animation frame lasted -> count
        self._dwell_cache: int | None = None
        self._sets_cache: dict[tuple[int, int], tuple[tuple[int, ...], ...]] = {}
        self._succ: dict[tuple[int, int], dict[int, int]] = {}  # (previous frame, frame) -> {next frame: count}
        self._all_sprites = tuple(range(len(self.sprites)))
        self._cache_batch: dict[tuple[int, tuple[int, ...]], tuple[np.ndarray, np.ndarray, np.ndarray, list]] = {}
        # the four template caches above, per rotation mode: pure functions of (sprite, angle, mode), so the copies
        # `fresh_copy` makes share them (a video that starts afresh does not rebuild every template)
        self._render_caches = {self._render: (self._cache, self._cache_half, self._cache_sparse, self._cache_batch)}
        # where the agent was in the first frame of the last video / episode: games start the agent at one pose,
        # so the next first frame tries the strict fast match there before a whole-frame search (kept by reset)
        self._start_pose: tuple[float, float, int] | None = None
        # which parts of the scene never changed (kept by reset: the scenery is the game's, see motion.py)
        self.static = StaticModel(cell=static_cell(self.sprites))
        self._frame = np.zeros((1, 1, 3), np.uint8)  # the frame being searched (the static model compares it)
        # the full frame's luma is padded by this, so a sprite may reach past the edge; even, so the half-resolution
        # search samples the frame at the same phase as unpadded
        self._pad = 2 * ((self._half_ext + 1) // 2)
        self.reset()

    def fresh_copy(self) -> TemplateDetector:
        """A copy of this detector with all of its state (the motion it learned, the start pose, the render votes)
        its own, but the template caches shared: what `vidimit detect` and learn start each video from, so a
        video's track depends on no other video and no video rebuilds the templates (they depend only on the
        sprite, the angle and the rotation mode)."""
        import copy

        memo: dict[int, Any] = {id(self._render_caches): self._render_caches}
        for group in self._render_caches.values():
            memo[id(group)] = group
            memo.update({id(d): d for d in group})
        return copy.deepcopy(self, memo)

    def prime(self, frames_rgb: list[np.ndarray]) -> None:
        """Show the model of what changes the first frames of a video before detecting in them (detect_video
        does), so the very first detection can already tell a moving agent from static scenery."""
        self.static.prime(frames_rgb)

    # -- state --------------------------------------------------------------------------------------------
    def reset(self) -> None:
        self._last: tuple[float, float] | None = None  # centre, frame px
        self._prev: tuple[float, float] | None = None
        self._ai = self._ai0
        self._dai = 0  # last change of the angle index (the sprite turns steadily between flaps)
        self._sprite = 0
        self._acc = (0.0, 0.0)  # the last change of velocity, when it was small (gravity)
        self._sprite_prev = -1  # the animation frame before the current run
        self._run = 0  # frames the current animation frame has lasted
        self._lost = 0  # frames since the last detection (while a track exists)
        self._global_wait = 0  # frames to wait before the next whole-frame search
        self._global_backoff = 1
        self._fresh = True  # no detection since reset
        self._first: tuple[float, float, int] | None = None  # the first detection's pose, until the track moves
        self._still_at: tuple[float, float] | None = None  # where the track was when it last moved
        self._still = 0  # frames it has stayed within moved_px of there

    # -- templates ------------------------------------------------------------------------------------
    def _tpl(self, s: int, ai: int) -> _Tpl:
        key = (s, ai)
        t = self._cache.get(key)
        if t is None:
            t = self._build(s, float(self.angles_deg[ai]))
            self._cache[key] = t
        return t

    def _build(self, s: int, angle: float, render: str | None = None) -> _Tpl:
        """Rotate sprite `s` about its centre onto a canvas of pygame's rotated size; blurred luma + eroded mask.

        render "smooth": bilinear on premultiplied alpha (what a smooth renderer draws); "pygame":
        `pygame.transform.rotate` itself (nearest neighbour, what a classic pygame game blits, pixel for
        pixel). The 3x3 blur and the eroded mask make either tolerant of the other.
        """
        import cv2

        render = render or self._render
        rgba = self.sprites[s]
        h, w = rgba.shape[:2]
        bw, bh = pygame_rotated_size(w, h, angle)
        if render == "pygame":
            import pygame

            surf = pygame.image.frombuffer(rgba.tobytes(), (w, h), "RGBA")
            rot = pygame.transform.rotate(surf, float(angle))
            nw, nh = rot.get_size()
            arr = np.frombuffer(pygame.image.tobytes(rot, "RGBA"), np.uint8).reshape(nh, nw, 4)
            a_r = arr[..., 3].astype(np.float32) / 255.0
            pm_r = cv2.cvtColor(np.ascontiguousarray(arr[..., :3]), cv2.COLOR_RGB2GRAY).astype(np.float32) * a_r
            return self._finish(pm_r, a_r, nw, nh, bw, bh)
        # the canvas keeps the sprite's parity so the rotation centre lands on the same sub-pixel phase as in
        # the sprite (a whole pixel for odd sizes): a half-pixel phase shift alone costs a bilinear render ~0.3 nrms
        nw, nh = bw + (bw - w) % 2, bh + (bh - h) % 2
        a = rgba[..., 3].astype(np.float32) / 255.0
        pm = cv2.cvtColor(np.ascontiguousarray(rgba[..., :3]), cv2.COLOR_RGB2GRAY).astype(np.float32) * a
        M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), float(angle), 1.0)
        M[0, 2] += (nw - 1) / 2 - (w - 1) / 2
        M[1, 2] += (nh - 1) / 2 - (h - 1) / 2
        warp = {"dsize": (nw, nh), "flags": cv2.INTER_LINEAR, "borderMode": cv2.BORDER_CONSTANT, "borderValue": 0}
        pm_r = cv2.warpAffine(pm, M, **warp)
        a_r = cv2.warpAffine(a, M, **warp)
        return self._finish(pm_r, a_r, nw, nh, bw, bh)

    def _finish(self, pm_r: np.ndarray, a_r: np.ndarray, nw: int, nh: int, bw: int, bh: int) -> _Tpl:
        """Premultiplied luma + alpha of a rotated sprite -> blurred luma (normalised convolution), eroded mask."""
        import cv2

        gray = cv2.GaussianBlur(pm_r, (3, 3), 0) / np.maximum(cv2.GaussianBlur(a_r, (3, 3), 0), 1e-3)
        mask = (a_r >= 0.99).astype(np.uint8)
        if self.cfg.erode_px > 0:
            k = 2 * self.cfg.erode_px + 1
            eroded = cv2.erode(mask, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
            if eroded.sum() >= max(9, mask.sum() // 4):
                mask = eroded
        g8 = np.clip(gray + 0.5, 0, 255).astype(np.uint8)
        std = float(g8[mask > 0].std()) if mask.any() else 0.0
        return _Tpl(gray=g8, mask=mask.astype(np.float32), n=int(mask.sum()), w=nw, h=nh, std=max(std, 8.0),
                    bw=bw, bh=bh)

    def _tpl_half(self, s: int, ai: int) -> _Tpl | None:
        key = (s, ai)
        if key not in self._cache_half:
            import cv2

            t = self._tpl(s, ai)
            w2, h2 = t.w // 2, t.h // 2
            if w2 < 4 or h2 < 4:
                self._cache_half[key] = None
            else:
                g = cv2.resize(t.gray, (w2, h2), interpolation=cv2.INTER_AREA)
                m = (cv2.resize(t.mask, (w2, h2), interpolation=cv2.INTER_AREA) > 0.99).astype(np.float32)
                n = int(m.sum())
                self._cache_half[key] = _Tpl(g, m, n, w2, h2, t.std, w2, h2) if n >= 6 else None
        return self._cache_half[key]

    # -- matching -------------------------------------------------------------------------------------
    def _match(self, gray: np.ndarray, ox: int, oy: int, s: int, ai: int, cx: float, cy: float,
               radius: int, tpl: _Tpl | None = None) -> _Hit | None:
        """Best placement of template (s, ai) with its centre within `radius` of (cx, cy).

        `gray` is a region of the frame's luma whose top-left is frame pixel (ox, oy); it may reach past the
        frame (padded, `_gray_full`). Placements inside the frame come first; only when none of them fits are
        placements that reach past the edge tried (a sprite with a transparent margin touching the edge): the
        padding's repeated pixels would otherwise pull a sprite that rests on the edge off it.
        """
        t = tpl if tpl is not None else self._tpl(s, ai)
        FH, FW = self._frame.shape[:2]
        inside = self._match_in(gray, ox, oy, s, ai, cx, cy, radius, t, (0, 0, FW - t.w, FH - t.h))
        if (inside is not None and self._ok(inside)) or (ox >= 0 and oy >= 0 and ox + gray.shape[1] <= FW
                                                         and oy + gray.shape[0] <= FH):
            return inside
        past = self._match_in(gray, ox, oy, s, ai, cx, cy, radius, t, None)
        return past if inside is None or (past is not None and past.rms < inside.rms) else inside

    def _match_in(self, gray: np.ndarray, ox: int, oy: int, s: int, ai: int, cx: float, cy: float, radius: int,
                  t: _Tpl, bounds: tuple[int, int, int, int] | None) -> _Hit | None:
        """`_match` over top-left placements within `bounds` (x0, y0, x1, y1, inclusive) or all of `gray`."""
        import cv2

        gh, gw = gray.shape
        tlx_c = round(cx - (t.w - 1) / 2)
        tly_c = round(cy - (t.h - 1) / 2)
        lo_x, lo_y, hi_x, hi_y = (ox, oy, ox + gw - t.w, oy + gh - t.h)
        if bounds is not None:
            lo_x, lo_y = max(lo_x, bounds[0]), max(lo_y, bounds[1])
            hi_x, hi_y = min(hi_x, bounds[2]), min(hi_y, bounds[3])
        x0 = max(tlx_c - radius, lo_x)
        y0 = max(tly_c - radius, lo_y)
        x1 = min(tlx_c + radius, hi_x)
        y1 = min(tly_c + radius, hi_y)
        if x1 < x0 or y1 < y0:
            return None
        roi = gray[y0 - oy:y1 - oy + t.h, x0 - ox:x1 - ox + t.w]
        ssd = cv2.matchTemplate(roi, t.gray, cv2.TM_SQDIFF, mask=t.mask)
        _, _, (i, j), _ = cv2.minMaxLoc(ssd)
        best = float(ssd[j, i])
        dx = dy = 0.0
        rh, rw = ssd.shape
        if 0 < i < rw - 1:
            a, c = float(ssd[j, i - 1]), float(ssd[j, i + 1])
            den = a - 2 * best + c
            if den > 1e-9:
                dx = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
        if 0 < j < rh - 1:
            a, c = float(ssd[j - 1, i]), float(ssd[j + 1, i])
            den = a - 2 * best + c
            if den > 1e-9:
                dy = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
        # a minimum on the window's edge (that is not the search's limit) means the agent may lie beyond it
        on_border = (i == 0 and x0 > lo_x) or (i == rw - 1 and x1 < hi_x) or \
                    (j == 0 and y0 > lo_y) or (j == rh - 1 and y1 < hi_y)
        rms = math.sqrt(max(best, 0.0) / t.n)
        return _Hit(rms, s, ai, x0 + i, y0 + j, dx, dy, bool(on_border and radius > 1), rms / t.std)

    def _nrms(self, h: _Hit) -> float:
        return h.nrms

    def _ok(self, h: _Hit) -> bool:
        return self._nrms(h) <= self.cfg.max_nrms

    def _centre(self, h: _Hit) -> tuple[float, float]:
        t = self._tpl(h.sprite, h.ai)
        return h.tlx + h.dx + (t.w - 1) / 2, h.tly + h.dy + (t.h - 1) / 2

    def _climb(self, gray: np.ndarray, ox: int, oy: int, hit: _Hit, radius: int = 2,
               half_window: int = 2) -> tuple[_Hit, float]:
        """Refine the angle from `hit`: scan a window of angles around it, re-centre on the best, repeat.

        A window and not a one-step hill climb: the error as a function of angle is bumpy (an exact
        rotation matches far better than its neighbours), so single steps stop at false minima.
        """
        evals: dict[int, _Hit] = {hit.ai: hit}
        best = hit
        centre = -1
        for _ in range(len(self.angles_deg)):
            if best.ai == centre:
                break
            centre = best.ai
            cx, cy = self._centre(best)
            for ai in range(max(0, centre - half_window), min(len(self.angles_deg), centre + half_window + 1)):
                if ai not in evals:
                    h = self._match(gray, ox, oy, best.sprite, ai, cx, cy, radius)
                    if h is not None:
                        evals[ai] = h
            best = min(evals.values(), key=lambda h: h.rms)
        angle = float(self.angles_deg[best.ai])
        lo, hi = evals.get(best.ai - 1), evals.get(best.ai + 1)
        if lo is not None and hi is not None:
            a, b, c = lo.rms ** 2, best.rms ** 2, hi.rms ** 2
            den = a - 2 * b + c
            if den > 1e-9:
                angle += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) * self.cfg.angle_step_deg
        return best, angle

    def _sprites_near(self, s: int) -> list[int]:
        n = len(self.sprites)
        if n <= 4:
            return list(range(n))
        return sorted({(s - 1) % n, s, (s + 1) % n})

    def _gray_full(self, frame: np.ndarray) -> np.ndarray:
        """The frame's luma padded by `_pad` on every side (edge pixels repeated): frame pixel (x, y) is at
        [y + pad, x + pad], so a template with a transparent margin can be placed where the sprite touches the
        frame's edge. Matching calls take the origin (-pad, -pad) for it."""
        if self._gray is None:
            import cv2

            P = self._pad
            self._gray = cv2.copyMakeBorder(_luma(frame), P, P, P, P, cv2.BORDER_REPLICATE)
        return self._gray

    def _luma_window(self, frame: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray | None:
        """Luma of frame[y0:y1, x0:x1], a window that may reach up to `_pad` past the frame (padded as
        `_gray_full` is)."""
        import cv2

        H, W = frame.shape[:2]
        cx0, cy0, cx1, cy1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
        if cx1 - cx0 < 3 or cy1 - cy0 < 3:
            return None
        g = _luma(frame[cy0:cy1, cx0:cx1])
        if (cx0, cy0, cx1, cy1) == (x0, y0, x1, y1):
            return g
        return cv2.copyMakeBorder(g, cy0 - y0, y1 - cy1, cx0 - x0, x1 - cx1, cv2.BORDER_REPLICATE)

    # -- the fast path: one small unmasked match of an interior patch at the predicted pose ------------
    def _sparse(self, s: int, ai: int) -> tuple[np.ndarray, np.ndarray, float]:
        """Template (s, ai) as K sample points for the fast path: (flat offsets in a row of width `_fast_rw`
        from the template's top-left [K] int64, blurred luma there [K] float32, their spread)."""
        key = (s, ai)
        sp = self._cache_sparse.get(key)
        if sp is None:
            import cv2

            t = self._tpl(s, ai)
            g = t.gray.astype(np.float32)
            grad = np.abs(cv2.Sobel(g, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(g, cv2.CV_32F, 0, 1))
            ys, xs = np.nonzero(t.mask > 0)
            # edges carry the position and the angle; a few flat pixels keep the overall brightness honest
            order = np.argsort(-grad[ys, xs], kind="stable")
            k = min(self.cfg.fast_points, len(order))
            pick = np.concatenate([order[:k - k // 4], order[k - k // 4:][:: max(1, (len(order) - k) // (k // 4 + 1))]])
            pick = np.unique(pick)[:k]
            vals = g[ys[pick], xs[pick]]
            sp = ((ys[pick] * self._fast_rw + xs[pick]).astype(np.int64), vals.astype(np.float32),
                  max(float(vals.std()), 8.0))
            self._cache_sparse[key] = sp
        return sp

    def _fast_batch(self, ai0: int, sprites: tuple[int, ...]) -> tuple:
        """`sprites` at angles ai0-1, ai0, ai0+1 as one gather: (flat offsets [C, K] of their sample points in the
        fast window, luma values [C, K], spreads [C], the (sprite, angle index) of each row, the rows one angle
        step down / up or -1). Cached."""
        key = (ai0, sprites)
        b = self._cache_batch.get(key)
        if b is None:
            rows, vals, stds, meta = [], [], [], []
            k = self.cfg.fast_points
            for s in sprites:
                for ai in (ai0 - 1, ai0, ai0 + 1):
                    if not 0 <= ai < len(self.angles_deg):
                        continue
                    t = self._tpl(s, ai)
                    base, v, sd = self._sparse(s, ai)
                    if len(base) < k:  # tiny sprites: repeat points so every row has K
                        reps = -(-k // len(base))
                        base, v = np.tile(base, reps)[:k], np.tile(v, reps)[:k]
                    # the template's top-left when its centre sits on the window's centre pixel (E, E)
                    tlx, tly = self._fast_e - (t.w - 1) // 2, self._fast_e - (t.h - 1) // 2
                    rows.append(base + tly * self._fast_rw + tlx)
                    vals.append(v)
                    stds.append(sd)
                    meta.append((s, ai))
            lo = np.array([meta.index((s, ai - 1)) if (s, ai - 1) in meta else -1 for s, ai in meta], np.int64)
            hi = np.array([meta.index((s, ai + 1)) if (s, ai + 1) in meta else -1 for s, ai in meta], np.int64)
            b = (np.ascontiguousarray(np.stack(rows), np.int64), np.ascontiguousarray(np.stack(vals), np.float32),
                 np.array(stds, np.float64), meta, lo, hi)
            self._cache_batch[key] = b
        return b

    def _fast_try(self, frame: np.ndarray, px: float, py: float, ai0: int,
                  all_at_once: bool = False) -> tuple[_Hit, float] | None:
        H, W = frame.shape[:2]
        E, rw, r = self._fast_e, self._fast_rw, self.cfg.fast_radius_px
        X0, Y0 = round(px) - E, round(py) - E
        if X0 < 1 or Y0 < 1 or X0 + rw > W - 1 or Y0 + rw > H - 1:
            return None  # near the frame's edge: the full path handles clipping
        # the animation frame expected now first; the others only when it does not fit (the wing moved)
        sets = (self._all_sprites,) if all_at_once else self._fast_sprite_sets()
        n = 2 * r + 1
        for sprites in sets:
            rows, vals, stds, meta, lo, hi = self._fast_batch(ai0, sprites)
            c, o, nrms, rms, dx, dy, edge, dang = fast_eval(frame, X0, Y0, rw, rows, vals, self._fast_grid, stds, n,
                                                            lo, hi)
            if nrms <= self.cfg.fast_nrms:
                break
            if nrms > 4 * self.cfg.fast_nrms:  # nowhere near: another animation frame would not fit either
                return None
        else:
            return None
        if edge:
            return None  # the minimum is on the window's edge: the agent may lie beyond it
        j, i = divmod(o, n)
        s, ai = meta[c]
        t = self._tpl(s, ai)
        hit = _Hit(float(rms), s, ai, X0 + E - (t.w - 1) // 2 + i - r, Y0 + E - (t.h - 1) // 2 + j - r, float(dx),
                   float(dy), False, float(nrms))
        return hit, float(self.angles_deg[ai]) + float(dang) * self.cfg.angle_step_deg

    def _fast_sprite_sets(self) -> tuple[tuple[int, ...], ...]:
        """The animation frame expected now first (learned: how long a frame lasts and which follows which),
        then the rest."""
        first = self._sprite
        if self._run >= self._dwell():
            succ = self._succ.get((self._sprite_prev, self._sprite))
            if succ:
                first = max(succ, key=succ.get)
        key = (first, self._sprite)
        sets = self._sets_cache.get(key)
        if sets is None:
            rest = tuple(s for s in self._sprites_near(self._sprite) if s != first)
            sets = self._sets_cache[key] = ((first,), rest) if rest else ((first,),)
        return sets

    def _dwell(self) -> int:
        if self._dwell_cache is None:
            self._dwell_cache = max(self._runs, key=self._runs.get) if self._runs else 1 << 30
        return self._dwell_cache

    def _fast(self, frame: np.ndarray) -> tuple[_Hit, float] | None:
        """Sparse-point matches of every sprite at the predicted angle and its two neighbours (the error's minimum
        over angle is too flat to trust one), at the predicted position; then at the poses the agent jumped to
        before (a flap lands at the same angle and speed each time). None unless one is confidently right."""
        lx, ly = self._last  # type: ignore[misc]
        vx, vy = (lx - self._prev[0], ly - self._prev[1]) if self._prev is not None else (0.0, 0.0)
        ax, ay = self._acc  # constant acceleration (gravity) between jumps
        n_ai = len(self.angles_deg)
        ai_pred = max(0, min(n_ai - 1, self._ai + self._dai))
        tries = [(lx + vx + ax, ly + vy + ay, ai_pred, False)]
        if self._dai != 0:  # the turn stopped (a clipped angle)
            tries.append((lx + vx, ly + vy, self._ai, True))
        res, centre = None, ai_pred
        for i, (px, py, a0, every) in enumerate(tries):
            res = self._fast_try(frame, px, py, a0, all_at_once=every)
            if res is not None:
                centre = a0
                break
            if i == len(tries) - 1 and len(tries) < 8:  # then the poses the agent jumped to before, most common first
                for (jai, jvx, jvy), _ in sorted(self._jumps.items(), key=lambda kv: -kv[1])[:3]:
                    tries.append((lx + jvx, ly + jvy, jai, True))
        if res is not None and res[0].ai != centre and 0 < res[0].ai < n_ai - 1:
            # the best angle is the window's edge, so not bracketed: look one window further along
            more = self._fast_try(frame, *self._centre(res[0]), res[0].ai)
            if more is not None and more[0].rms < res[0].rms:
                res = more
        return res

    # -- the three searches ---------------------------------------------------------------------------
    def _track(self, frame: np.ndarray) -> tuple[_Hit, float] | None:

        c = self.cfg
        H, W = frame.shape[:2]
        lx, ly = self._last  # type: ignore[misc]
        if self._prev is not None and self._lost == 0:
            vx, vy = lx - self._prev[0], ly - self._prev[1]
        else:
            vx = vy = 0.0
        px, py = lx + vx, ly + vy
        radius = c.local_radius_px + 2 * self._lost
        e = self._half_ext + radius + 1
        P = self._pad
        x0, y0 = max(-P, int(px) - e), max(-P, int(py) - e)
        x1, y1 = min(W + P, int(px) + e + 1), min(H + P, int(py) + e + 1)
        best: _Hit | None = None
        gray = self._luma_window(frame, x0, y0, x1, y1) if x1 - x0 > 4 and y1 - y0 > 4 else None
        if gray is not None:
            ai_pred = int(np.clip(self._ai + self._dai, 0, len(self.angles_deg) - 1))
            for s in self._sprites_near(self._sprite):
                h = self._match(gray, x0, y0, s, ai_pred, px, py, radius)
                if h is not None and (best is None or h.rms < best.rms):
                    best = h
            if best is not None and not best.on_border:
                best, angle = self._climb(gray, x0, y0, best)
                if self._ok(best):
                    return best, angle
        # wide: a velocity jump or a sudden turn; every sprite at coarse angles over a large window, then refine
        r = c.wide_radius_px + 2 * self._lost + self._half_ext
        return self._coarse_search(frame, (int(px) - r, int(py) - r, int(px) + r + 1, int(py) + r + 1), 2)

    def _refine(self, gray: np.ndarray, hit: _Hit) -> tuple[_Hit, float] | None:
        """Full-resolution refinement of a coarse hit: every sprite, angles within one coarse stride (every 2nd
        grid step: at half resolution the right angle may rank below a neighbour), then the angle window climb."""
        cx, cy = self._centre(hit)
        best = hit
        n_ai = len(self.angles_deg)
        o = -self._pad
        for s in self._sprites_near(hit.sprite):
            for ai in range(max(0, hit.ai - self._coarse), min(n_ai, hit.ai + self._coarse + 1), 3):
                h = self._match(gray, o, o, s, ai, cx, cy, 3)
                if h is not None and h.rms < best.rms:
                    best = h
        best, angle = self._climb(gray, o, o, best)
        return (best, angle) if self._ok(best) else None

    def _coarse_search(self, frame: np.ndarray, window: tuple[int, int, int, int] | None,
                       n_cands: int, moving_only: bool = False) -> tuple[_Hit, float] | None:
        """Half-resolution search of every sprite at coarse angles in `window` (x0, y0, x1, y1) or the whole
        frame; the best `n_cands` distinct places are refined at full resolution.

        The whole-frame search is where scenery can win: there, places on never-changed scenery (the static
        model, see motion.py) are refined only when no other place gives a detection; `moving_only` never
        refines them."""
        import cv2

        gray = self._gray_full(frame)
        P = self._pad
        H, W = gray.shape[0] - 2 * P, gray.shape[1] - 2 * P
        x0, y0, x1, y1 = window if window is not None else (-P, -P, W + P, H + P)
        x0, y0, x1, y1 = max(-P, x0), max(-P, y0), min(W + P, x1), min(H + P, y1)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        region = gray[y0 + P:y1 + P, x0 + P:x1 + P]
        half = cv2.resize(region, ((x1 - x0) // 2, (y1 - y0) // 2), interpolation=cv2.INTER_AREA)
        half_f = half.astype(np.float32)
        half2 = half_f * half_f
        cands: list[tuple[float, int, int, float, float]] = []  # (mse, sprite, ai, cx, cy) full-res centre
        still: list[tuple[float, int, int, float, float]] = []  # the same, for places on never-changed scenery
        changed_half = None  # the fraction of each half-res pixel that changed lately, for the whole-frame search
        full = None  # (luma, luma^2, changed) at full resolution, made only for a tiny sprite
        if window is None and self.static.ready:
            cm = self.static.changed_mask(frame)
            cm = cv2.copyMakeBorder(cm.astype(np.uint8), P, P, P, P, cv2.BORDER_CONSTANT, value=0)[
                y0 + P:y1 + P, x0 + P:x1 + P]
            changed_half = cv2.resize(cm.astype(np.float32), (half.shape[1], half.shape[0]),
                                      interpolation=cv2.INTER_AREA)
        # the whole frame: the first sprite at a coarser angle stride (the refinement tries every sprite);
        # a window: every sprite at the coarse stride
        sprites = range(len(self.sprites)) if window is not None else range(1)
        stride = self._coarse if window is not None else 3 * self._coarse // 2
        for s in sprites:
            for ai in range(self._ai0 % stride, len(self.angles_deg), stride):
                t, img, img2, chg_map, scale = self._tpl_half(s, ai), half_f, half2, changed_half, 2
                if t is None:  # a sprite too small to survive half resolution (a few pixels tall): full resolution
                    t, scale = self._tpl(s, ai), 1
                    if full is None:
                        full = (region.astype(np.float32), region.astype(np.float32) ** 2,
                                cm.astype(np.float32) if changed_half is not None else None)
                    img, img2, chg_map = full
                if t.w > img.shape[1] or t.h > img.shape[0]:
                    continue
                # masked SSD as sum(m I^2) - 2 sum(m T I) + sum(m T^2): two unmasked correlations are ~3x
                # cheaper than OpenCV's masked matching on a whole frame
                tm = t.gray.astype(np.float32) * t.mask
                ssd = cv2.matchTemplate(img2, t.mask, cv2.TM_CCORR) - 2 * cv2.matchTemplate(img, tm, cv2.TM_CCORR)
                ssd += float((tm * t.gray).sum())
                # a few best placements per template, not only the best one: the right one may be 2nd
                flat = ssd.ravel()
                static = None
                if chg_map is not None:  # placements with no changed pixel under the sprite's mask are scenery
                    chg = cv2.matchTemplate(chg_map, t.mask, cv2.TM_CCORR)
                    static = (chg < (1.0 - self.static.static_share) * t.n).ravel()
                    if not moving_only:
                        self._top(np.where(static, flat, np.inf), t, s, ai, x0, y0, ssd.shape[1], still, scale)
                    flat = np.where(static, np.inf, flat)
                self._top(flat, t, s, ai, x0, y0, ssd.shape[1], cands, scale)
        best = self._refine_candidates(frame, gray, self._distinct(cands, n_cands), moving=changed_half is not None)
        if best is None and still:  # nothing that moves fits: an agent that has not moved yet is static too
            best = self._refine_candidates(frame, gray, self._distinct(still, n_cands))
        return best

    def _on_static(self, s: int, ai: int, cx: float, cy: float) -> bool:
        """Whether the sprite's pixels of template (s, ai) centred at (cx, cy) lie on scenery that has not changed
        lately (its transparent corners may show a moving background)."""
        t = self._tpl(s, ai)
        return self.static.is_static_under(self._frame, t.mask, round(cx - (t.w - 1) / 2),
                                           round(cy - (t.h - 1) / 2))

    @staticmethod
    def _top(flat: np.ndarray, t: _Tpl, s: int, ai: int, x0: int, y0: int, width: int,
             out: list[tuple[float, int, int, float, float]], scale: int = 2, k: int = 3) -> None:
        """The k best finite placements of an SSD map at 1/`scale` resolution, as (mse, sprite, ai, full-res
        centre)."""
        k = min(k, flat.size)
        for idx in np.argpartition(flat, k - 1)[:k]:
            if np.isfinite(flat[idx]):
                j, i = divmod(int(idx), width)
                if scale == 2:
                    cx, cy = x0 + 2 * (i + t.w / 2) - 0.5, y0 + 2 * (j + t.h / 2) - 0.5
                else:
                    cx, cy = x0 + i + (t.w - 1) / 2, y0 + j + (t.h - 1) / 2
                out.append((float(flat[idx]) / t.n, s, ai, cx, cy))

    @staticmethod
    def _distinct(cands: list[tuple[float, int, int, float, float]],
                  n: int) -> list[tuple[float, int, int, float, float]]:
        """The n best candidates at least 8 px apart."""
        picked: list[tuple[float, int, int, float, float]] = []
        for cand in sorted(cands, key=lambda z: z[0]):
            if all(math.hypot(cand[3] - p[3], cand[4] - p[4]) > 8 for p in picked):
                picked.append(cand)
            if len(picked) >= n:
                break
        return picked

    def _refine_candidates(self, frame: np.ndarray, gray: np.ndarray,
                           picked: list[tuple[float, int, int, float, float]],
                           moving: bool = False) -> tuple[_Hit, float] | None:
        """The best full-resolution detection among coarse candidates (sparse fast match first, then masked).
        moving: refinements that slid onto static scenery do not count."""
        best: tuple[_Hit, float] | None = None
        n_ai = len(self.angles_deg)

        def fits(r: tuple[_Hit, float] | None) -> bool:
            return r is not None and (best is None or r[0].nrms < best[0].nrms) and \
                not (moving and self._on_static(r[0].sprite, r[0].ai, *self._centre(r[0])))

        if self.cfg.fast:  # the compiled sparse match covers 3 angles x every sprite per call: scan the stride
            for _, _s, ai, cx, cy in picked:
                for a0 in range(max(1, ai - self._coarse + 1), min(n_ai - 1, ai + self._coarse), 3):
                    f = self._fast_try(frame, cx, cy, a0, all_at_once=True)
                    if fits(f):
                        best = f
            if best is not None:
                return best  # confident (its strict threshold): the other candidates are elsewhere
        for _, s, ai, cx, cy in picked:  # not confident (another renderer, the frame's edge): masked matching
            h0 = self._match(gray, -self._pad, -self._pad, s, ai, cx, cy, 3)
            if h0 is None:
                continue
            r = self._refine(gray, h0)
            if fits(r):
                best = r
        return best

    def _vote_render(self, frame: np.ndarray, hit: _Hit) -> None:
        """Compare both ways of rotating the sprite at this detection; after `render_votes` detections keep the one
        that matches clearly better. A classic pygame game's frames are then reproduced pixel for pixel, which
        makes its corner anchor exact and lets the fast path accept."""
        gray = self._gray_full(frame)
        cx, cy = self._centre(hit)
        other = "pygame" if self._render == "smooth" else "smooth"
        o = -self._pad
        mine = self._match(gray, o, o, hit.sprite, hit.ai, cx, cy, 2)
        theirs = self._match(gray, o, o, hit.sprite, hit.ai, cx, cy, 2,
                             tpl=self._build(hit.sprite, float(self.angles_deg[hit.ai]), other))
        if mine is None or theirs is None:
            return
        self._render_votes.append(theirs.rms / max(mine.rms, 1e-6))
        if len(self._render_votes) == self.cfg.render_votes and float(np.median(self._render_votes)) < 0.7:
            self._render = other  # and the other mode's templates from now on
            caches = self._render_caches.setdefault(other, ({}, {}, {}, {}))
            self._cache, self._cache_half, self._cache_sparse, self._cache_batch = caches

    # -- the protocol ---------------------------------------------------------------------------------
    def detect(self, frame_rgb: np.ndarray) -> Detection:
        if frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 frame [H, W, 3], got {frame_rgb.shape} {frame_rgb.dtype}")
        self._gray = None
        self._frame = frame_rgb
        self.static.observe(frame_rgb, force=self._fresh)  # a new video / episode's first frame always: the agent
        #                                                    appearing at its start pose is a change
        res = None
        if self._last is not None and self.cfg.fast and self._lost == 0:
            res = self._fast(frame_rgb)
        if res is None and self._last is not None:
            res = self._track(frame_rgb)
        if res is None and self._fresh and self._start_pose is not None and self.cfg.fast:
            res = self._fast_try(frame_rgb, *self._start_pose, all_at_once=True)
        if res is None:
            if self._global_wait > 0:
                self._global_wait -= 1
            else:
                res = self._coarse_search(frame_rgb, None, self.cfg.global_candidates)
                if res is None:
                    self._global_wait = self._global_backoff
                    self._global_backoff = min(2 * self._global_backoff, self.cfg.global_retry_max)
        if res is None:
            if self._last is not None:
                self._lost += 1
                if self._lost > 30:  # the track is stale: forget it, search the whole frame from now on
                    self._last = self._prev = None
                    self._lost = 0
            return NOT_FOUND
        hit, angle = res
        if self._still and self._still % self.cfg.verify_every == 0 and self._on_static(hit.sprite, hit.ai,
                                                                                        *self._centre(hit)):
            # the track has not moved and sits on never-changed scenery: a look-alike may have won. Anything that
            # fits and moves takes over (and the track starts afresh there).
            other = self._coarse_search(frame_rgb, None, self.cfg.global_candidates, moving_only=True)
            if other is not None:
                hit, angle = other
                self._last = self._prev = None
                self._still_at, self._still, self._first = None, 0, None
        if len(self._render_votes) < self.cfg.render_votes:
            self._vote_render(frame_rgb, hit)
        t = self._tpl(hit.sprite, hit.ai)
        cx, cy = hit.tlx + hit.dx + (t.w - 1) / 2, hit.tly + hit.dy + (t.h - 1) / 2
        if self._fresh:
            self._first, self._fresh = (cx, cy, hit.ai), False
        self._verify(cx, cy)
        self._learn_motion(hit, cx, cy)
        score = max(0.0, 1.0 - hit.nrms / (2 * self.cfg.max_nrms))
        return Detection(x=cx, y=cy, found=True, angle_deg=angle, sprite=hit.sprite, score=score,
                         x_tl=cx - (t.bw - 1) / 2, y_tl=cy - (t.bh - 1) / 2)  # the corner of pygame's rotated box

    def _verify(self, cx: float, cy: float) -> None:
        """Count the frames the track has stayed put; once it has moved, its first pose is a verified start pose
        (remembered for the next video: scenery never moves, so a start pose on it is never carried on)."""
        if self._still_at is None or math.hypot(cx - self._still_at[0], cy - self._still_at[1]) > self.cfg.moved_px:
            if self._still_at is not None and self._first is not None:
                self._start_pose, self._first = self._first, None
            self._still_at, self._still = (cx, cy), 0
        else:
            self._still += 1

    def _learn_motion(self, hit: _Hit, cx: float, cy: float) -> None:
        """Update the prior from a detection: velocity, acceleration, turning rate, jump poses, animation order."""
        consecutive = self._prev is not None and self._lost == 0
        miss = abs(hit.ai - (self._ai + self._dai))  # how far the angle is from the turning-rate prediction
        self._acc = (0.0, 0.0)
        if consecutive:
            pvx, pvy = self._last[0] - self._prev[0], self._last[1] - self._prev[1]  # type: ignore[index]
            nvx, nvy = cx - self._last[0], cy - self._last[1]  # type: ignore[index]
            dv = math.hypot(nvx - pvx, nvy - pvy)
            if (miss > 1 or dv > 2) and hit.ai != self._ai:  # a jump (an angle that merely stopped turning is none)
                key = (hit.ai, round(nvx), round(nvy))
                self._jumps[key] = self._jumps.get(key, 0) + 1
            if dv <= 2:
                self._acc = (nvx - pvx, nvy - pvy)  # gravity, not a flap
            if hit.sprite != self._sprite:  # an animation frame ended: learn how long it lasted, what came next
                self._runs[self._run] = self._runs.get(self._run, 0) + 1
                self._dwell_cache = None
                nxt = self._succ.setdefault((self._sprite_prev, self._sprite), {})
                nxt[hit.sprite] = nxt.get(hit.sprite, 0) + 1
                self._sprite_prev, self._run = self._sprite, 0
        # a turning rate only from a continued turn: a flap's 100-degree jump is no rate
        self._dai = max(-5, min(5, hit.ai - self._ai)) if consecutive and miss <= 4 else 0
        self._run += 1
        self._prev = self._last if self._lost == 0 else None
        self._last = (cx, cy)
        self._lost = 0
        self._ai, self._sprite = hit.ai, hit.sprite
        self._global_wait, self._global_backoff = 0, 1


def sprite_detector(sprites_rgba: list[np.ndarray], name: str, cfg: TemplateConfig | None = None) -> Detector:
    """The detector for these sprites: `TemplateDetector`, or `shape.ShapeDetector` when every sprite is one colour
    (a flat sprite has no contrast of its own to match by; see detectors/shape.py)."""
    from vidimit.detectors.shape import ShapeDetector, is_flat

    if sprites_rgba and all(is_flat(s) for s in sprites_rgba):
        return ShapeDetector(sprites_rgba, name=name)
    return TemplateDetector(sprites_rgba, cfg, name=name)


def make_template_detector(arg: str, cfg: TemplateConfig | None = None) -> Detector:
    """`PATH[,PATH...]` (or a folder: its *.png, sorted) -> the detector for those sprites (`sprite_detector`);
    InputError names a bad file."""
    parts = [p.strip() for p in arg.split(",") if p.strip()]
    if not parts:
        raise InputError("bad detector spec 'template:': give the sprite image(s), e.g. template:bird0.png,bird1.png")
    paths: list[Path] = []
    for part in parts:
        p = Path(part).expanduser()
        if p.is_dir():
            pngs = sorted(q for q in p.iterdir() if q.suffix.lower() == ".png")
            if not pngs:
                raise InputError(f"template {p}: folder holds no .png sprite")
            paths.extend(pngs)
        else:
            paths.append(p)
    # not cropped to the alpha: the game rotates the whole image about its centre, padding included
    sprites = [load_sprite(p) for p in paths]
    return sprite_detector(sprites, "template:" + ",".join(str(p) for p in paths), cfg)
