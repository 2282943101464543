"""`template:PATH[,PATH...]`: find a sprite given only its images, in a game vidimit has never seen.

Why this design:
- The sprite's colours are known exactly (the PNG), the background is not (textured, scrolling,
  any palette). So we match only the sprite's own pixels: masked sum of squared differences, with
  the alpha mask eroded by a pixel so that edge pixels (whose colour depends on the game's
  interpolation, the codec's ringing and the background) never count.
- Luma, not colour: video codecs keep luma at full resolution and halve chroma, and one channel is
  three times cheaper to match.
- Rotation: templates are pre-rotated with `pygame.transform.rotate` (what a pygame game draws, with
  pygame's own bounding-box size) on a 1-degree grid, built lazily. Animation frames: every PATH is
  one more sprite.
- Motion prior: the agent moves a few pixels and turns a few degrees per frame, so each frame
  searches a small window around the constant-velocity prediction, at the last angle, then climbs
  the angle one degree at a time. Only when that fails (a flap that turns the sprite 100 degrees at
  once, an occlusion) does it search a wide window at coarse angles, and only when that fails does it
  search the whole frame at half resolution (throttled while the agent stays lost).
- Sub-pixel: a parabola through the SSD minimum and its neighbours, in x and y (and in the angle).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from vidimit.detectors.base import NOT_FOUND, Detection, pygame_rotated_size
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
    global_candidates: int = 4  # half-resolution hits refined at full resolution
    global_retry_max: int = 16  # while lost, the whole-frame search runs at most every this many frames


class _Tpl(NamedTuple):
    gray: np.ndarray  # [h, w] uint8
    mask: np.ndarray  # [h, w] float32 0/1 (eroded)
    n: int  # mask pixels
    w: int
    h: int
    std: float  # luma spread inside the mask: the scale a mismatch is judged against


class _Hit(NamedTuple):
    rms: float
    sprite: int
    ai: int  # angle index
    tlx: int  # integer top-left of the template in the frame
    tly: int
    dx: float  # sub-pixel offset of the top-left
    dy: float
    on_border: bool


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
        self._cache: dict[tuple[int, int], _Tpl] = {}
        self._cache_half: dict[tuple[int, int], _Tpl | None] = {}
        diag = max(math.hypot(s.shape[0], s.shape[1]) for s in self.sprites)
        self._half_ext = math.ceil(diag / 2) + 2  # half-size of any rotated template, with margin
        self.reset()

    # -- state --------------------------------------------------------------------------------------------
    def reset(self) -> None:
        self._last: tuple[float, float] | None = None  # centre, frame px
        self._prev: tuple[float, float] | None = None
        self._ai = self._ai0
        self._dai = 0  # last change of the angle index (the sprite turns steadily between flaps)
        self._sprite = 0
        self._lost = 0  # frames since the last detection (while a track exists)
        self._global_wait = 0  # frames to wait before the next whole-frame search
        self._global_backoff = 1

    def prime(self, x: float, y: float, angle_deg: float, prev_xy: tuple[float, float] | None = None) -> None:
        """Set the motion prior from another detector's answer (a faster one that hands over when unsure)."""
        self._prev, self._last = prev_xy, (float(x), float(y))
        ai = int(np.argmin(np.abs(self.angles_deg - angle_deg)))
        self._dai = 0
        self._ai = ai
        self._lost = 0
        self._global_wait, self._global_backoff = 0, 1

    # -- templates ------------------------------------------------------------------------------------
    def _tpl(self, s: int, ai: int) -> _Tpl:
        key = (s, ai)
        t = self._cache.get(key)
        if t is None:
            t = self._build(s, float(self.angles_deg[ai]))
            self._cache[key] = t
        return t

    def _build(self, s: int, angle: float) -> _Tpl:
        """Rotate sprite `s` about its centre onto a canvas of pygame's rotated size; blurred luma + eroded mask.

        Bilinear on premultiplied alpha (what a smooth renderer draws); the 3x3 blur and the eroded mask
        make the match insensitive to how a game interpolates (pygame's nearest neighbour, bilinear).
        """
        import cv2

        rgba = self.sprites[s]
        h, w = rgba.shape[:2]
        nw, nh = pygame_rotated_size(w, h, angle)
        a = rgba[..., 3].astype(np.float32) / 255.0
        pm = cv2.cvtColor(np.ascontiguousarray(rgba[..., :3]), cv2.COLOR_RGB2GRAY).astype(np.float32) * a
        M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), float(angle), 1.0)
        M[0, 2] += (nw - 1) / 2 - (w - 1) / 2
        M[1, 2] += (nh - 1) / 2 - (h - 1) / 2
        warp = {"dsize": (nw, nh), "flags": cv2.INTER_LINEAR, "borderMode": cv2.BORDER_CONSTANT, "borderValue": 0}
        pm_r = cv2.warpAffine(pm, M, **warp)
        a_r = cv2.warpAffine(a, M, **warp)
        gray = cv2.GaussianBlur(pm_r, (3, 3), 0) / np.maximum(cv2.GaussianBlur(a_r, (3, 3), 0), 1e-3)
        mask = (a_r >= 0.99).astype(np.uint8)
        if self.cfg.erode_px > 0:
            k = 2 * self.cfg.erode_px + 1
            eroded = cv2.erode(mask, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
            if eroded.sum() >= max(9, mask.sum() // 4):
                mask = eroded
        g8 = np.clip(gray + 0.5, 0, 255).astype(np.uint8)
        std = float(g8[mask > 0].std()) if mask.any() else 0.0
        return _Tpl(gray=g8, mask=mask.astype(np.float32), n=int(mask.sum()), w=nw, h=nh, std=max(std, 8.0))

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
                self._cache_half[key] = _Tpl(g, m, n, w2, h2, t.std) if n >= 6 else None
        return self._cache_half[key]

    # -- matching -------------------------------------------------------------------------------------
    def _match(self, gray: np.ndarray, ox: int, oy: int, s: int, ai: int, cx: float, cy: float,
               radius: int) -> _Hit | None:
        """Best placement of template (s, ai) with its centre within `radius` of (cx, cy).

        `gray` is a region of the frame's luma whose top-left is frame pixel (ox, oy).
        """
        import cv2

        t = self._tpl(s, ai)
        gh, gw = gray.shape
        tlx_c = round(cx - (t.w - 1) / 2)
        tly_c = round(cy - (t.h - 1) / 2)
        x0 = max(tlx_c - radius, ox)
        y0 = max(tly_c - radius, oy)
        x1 = min(tlx_c + radius, ox + gw - t.w)
        y1 = min(tly_c + radius, oy + gh - t.h)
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
        # a minimum on the window's edge (that is not the frame's edge) means the agent may lie beyond it
        on_border = (i == 0 and x0 > ox) or (i == rw - 1 and x1 < ox + gw - t.w) or \
                    (j == 0 and y0 > oy) or (j == rh - 1 and y1 < oy + gh - t.h)
        rms = math.sqrt(max(best, 0.0) / t.n)
        return _Hit(rms, s, ai, x0 + i, y0 + j, dx, dy, bool(on_border and radius > 1))

    def _nrms(self, h: _Hit) -> float:
        return h.rms / self._tpl(h.sprite, h.ai).std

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
        if self._gray is None:
            self._gray = _luma(frame)
        return self._gray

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
        x0, y0 = max(0, int(px) - e), max(0, int(py) - e)
        x1, y1 = min(W, int(px) + e + 1), min(H, int(py) + e + 1)
        best: _Hit | None = None
        if x1 - x0 > 4 and y1 - y0 > 4:
            gray = _luma(frame[y0:y1, x0:x1])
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
        cx, cy = self._centre(hit)
        best = hit
        for s in self._sprites_near(hit.sprite):
            h = self._match(gray, 0, 0, s, hit.ai, cx, cy, 3)
            if h is not None and h.rms < best.rms:
                best = h
        # the coarse grid may have landed up to half a stride off: climb from there
        best, angle = self._climb(gray, 0, 0, best, half_window=max(2, self._coarse // 2 + 1))
        return (best, angle) if self._ok(best) else None

    def _coarse_search(self, frame: np.ndarray, window: tuple[int, int, int, int] | None,
                       n_cands: int) -> tuple[_Hit, float] | None:
        """Half-resolution search of every sprite at coarse angles in `window` (x0, y0, x1, y1) or the whole
        frame; the best `n_cands` distinct places are refined at full resolution."""
        import cv2

        gray = self._gray_full(frame)
        H, W = gray.shape
        x0, y0, x1, y1 = window if window is not None else (0, 0, W, H)
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        region = gray[y0:y1, x0:x1]
        half = cv2.resize(region, ((x1 - x0) // 2, (y1 - y0) // 2), interpolation=cv2.INTER_AREA)
        cands: list[tuple[float, int, int, float, float]] = []  # (mse, sprite, ai, cx, cy) full-res centre
        for s in range(len(self.sprites)):
            for ai in range(self._ai0 % self._coarse, len(self.angles_deg), self._coarse):
                t = self._tpl_half(s, ai)
                if t is None or t.w > half.shape[1] or t.h > half.shape[0]:
                    continue
                ssd = cv2.matchTemplate(half, t.gray, cv2.TM_SQDIFF, mask=t.mask)
                # a few best placements per template, not only the best one: the right one may be 2nd
                flat = ssd.ravel()
                k = min(3, flat.size)
                for idx in np.argpartition(flat, k - 1)[:k]:
                    j, i = divmod(int(idx), ssd.shape[1])
                    cands.append((float(flat[idx]) / t.n, s, ai,
                                  x0 + 2 * (i + t.w / 2) - 0.5, y0 + 2 * (j + t.h / 2) - 0.5))
        cands.sort(key=lambda z: z[0])
        picked: list[tuple[float, int, int, float, float]] = []
        for cand in cands:
            if all(math.hypot(cand[3] - p[3], cand[4] - p[4]) > 8 for p in picked):
                picked.append(cand)
            if len(picked) >= n_cands:
                break
        best: tuple[_Hit, float] | None = None
        for _, s, ai, cx, cy in picked:
            h0 = self._match(gray, 0, 0, s, ai, cx, cy, 3)
            if h0 is None:
                continue
            r = self._refine(gray, h0)
            if r is not None and (best is None or r[0].rms < best[0].rms):
                best = r
        return best

    # -- the protocol ---------------------------------------------------------------------------------
    def detect(self, frame_rgb: np.ndarray) -> Detection:
        if frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 frame [H, W, 3], got {frame_rgb.shape} {frame_rgb.dtype}")
        self._gray = None
        res = self._track(frame_rgb) if self._last is not None else None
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
        t = self._tpl(hit.sprite, hit.ai)
        tlx, tly = hit.tlx + hit.dx, hit.tly + hit.dy
        cx, cy = tlx + (t.w - 1) / 2, tly + (t.h - 1) / 2
        self._prev = self._last if self._lost == 0 else None
        self._last = (cx, cy)
        self._lost = 0
        self._dai = int(np.clip(hit.ai - self._ai, -5, 5)) if self._prev is not None else 0
        self._ai, self._sprite = hit.ai, hit.sprite
        self._global_wait, self._global_backoff = 0, 1
        score = max(0.0, 1.0 - self._nrms(hit) / (2 * self.cfg.max_nrms))
        return Detection(x=cx, y=cy, found=True, angle_deg=angle, sprite=hit.sprite, score=score,
                         x_tl=tlx, y_tl=tly)


def make_template_detector(arg: str, cfg: TemplateConfig | None = None) -> TemplateDetector:
    """`PATH[,PATH...]` (or a folder: its *.png, sorted) -> TemplateDetector; InputError names a bad file."""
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
    return TemplateDetector(sprites, cfg, name="template:" + ",".join(str(p) for p in paths))
