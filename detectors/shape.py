"""Flat sprites and colour blobs: `template:` on a one-colour sprite, and `colour:R,G,B[,TOL]`.

Why not the template detector: a one-colour sprite (a paddle, a ship drawn with 1-2 px strokes) has no
contrast of its own. Its masked SSD, normalised by its own luma spread (floored), cannot say whether it
was found; a floor band of the same colour matches it perfectly; and the 3x3 blur and mask erosion that
make the template detector tolerant of rotated, interpolated sprites wipe out a 4-px-tall paddle or a
1-px stroke. What identifies a flat sprite is its shape against its surroundings: inside its mask the
frame has its colour, in a ring around the mask it has not. So both detectors here work on the colour
distance D = |Y - Yc| + (|Cr - Crc| + |Cb - Cbc|) / 2 (luma counts most: codecs keep it at full resolution):

- `ShapeDetector` scores a placement by the normalised correlation of D with the shape (0 inside the mask,
  1 in a `ring_px` ring around it) over mask and ring. Inside a uniform band D is flat there: no
  correlation at all, whatever its colour. Polarity-free (any background) and contrast-normalised (a
  codec that dims a thin stroke lowers D's contrast, not the correlation). The frame is padded with "not
  the colour", so a sprite touching the frame's edge scores as it looks.
- `ColourDetector` takes the connected blob of pixels within TOL of the colour.

Both use the motion prior of `vidimit.detectors.motion`: a local search around the constant-velocity
prediction first; a whole-frame search prefers anything that is not static scenery (and, for the colour
blob, drops the static pixels: a blob merged with a same-coloured floor loses the floor); a track that has
not moved for `verify_every` frames and sits on static scenery is re-checked; a start pose is remembered for
the next video only once the track has moved. No rotation search: flat game sprites are drawn upright.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from vidimit.detectors.base import NOT_FOUND, Detection
from vidimit.detectors.motion import StaticModel, static_cell
from vidimit.errors import InputError


@dataclass(frozen=True)
class ShapeConfig:
    """Search settings of `ShapeDetector` / `ColourDetector`."""

    ring_px: int = 2  # the ring around a flat sprite that must not have its colour
    min_score: float = 0.5  # shape correlation needed to call it found (a uniform band scores 0, the sprite ~0.9)
    local_radius_px: int = 6  # the local window's half-size around the prediction (plus the last speed)
    candidates: int = 6  # whole-frame peaks considered
    verify_every: int = 16  # see TemplateConfig.verify_every
    moved_px: float = 2.0
    lost_forget: int = 30  # frames without a detection after which the track is forgotten
    min_area_px: int = 3  # colour blobs smaller than this are noise


def is_flat(rgba: np.ndarray, spread: float = 6.0) -> bool:
    """Whether a sprite is one colour (every channel's spread over its opaque pixels within `spread`)."""
    px = rgba[rgba[..., 3] >= 128][:, :3].astype(np.float32)
    return len(px) > 0 and float(px.std(axis=0).max()) <= spread


def colour_distance(rgb: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """[H, W] float32 D = |dY| + (|dCr| + |dCb|) / 2 of an RGB uint8 image to one RGB colour."""
    import cv2

    ycc = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2YCrCb).astype(np.float32)
    ref = cv2.cvtColor(np.asarray(colour, np.uint8).reshape(1, 1, 3), cv2.COLOR_RGB2YCrCb).astype(np.float32)[0, 0]
    d = np.abs(ycc - ref)
    return d[..., 0] + 0.5 * (d[..., 1] + d[..., 2])


class _Shape(NamedTuple):
    inside: np.ndarray  # [h, w] float32, 1 on the sprite's pixels (canvas = sprite image + ring on every side)
    ring: np.ndarray  # [h, w] float32, 1 on the ring
    region: np.ndarray  # inside + ring
    n_in: int
    n_ring: int
    w: int
    h: int
    colour: tuple[int, int, int]


def _shape(rgba: np.ndarray, ring_px: int) -> _Shape:
    import cv2

    r = ring_px
    inside = np.pad((rgba[..., 3] >= 128).astype(np.uint8), r)
    grown = cv2.dilate(inside, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    ring = (grown > 0) & (inside == 0)
    colour = tuple(round(float(c)) for c in np.median(rgba[rgba[..., 3] >= 128][:, :3], axis=0))
    h, w = inside.shape
    return _Shape(inside.astype(np.float32), ring.astype(np.float32), (grown > 0).astype(np.float32),
                  int(inside.sum()), int(ring.sum()), w, h, colour)  # type: ignore[arg-type]


class _Tracker:
    """What both detectors share: the static model, the constant-velocity prediction, verification, start pose."""

    def __init__(self, cfg: ShapeConfig, cell: int):
        self.cfg = cfg
        self.static = StaticModel(cell=cell)
        self._frame = np.zeros((1, 1, 3), np.uint8)  # the frame being searched (the static model compares it)
        self._start_pose: tuple[float, float] | None = None
        self.reset()

    def reset(self) -> None:
        self._last: tuple[float, float] | None = None
        self._vel = (0.0, 0.0)
        self._known_vel = False
        self._lost = 0
        self._fresh = True
        self._first: tuple[float, float] | None = None
        self._still_at: tuple[float, float] | None = None
        self._still = 0

    def prime(self, frames_rgb: list[np.ndarray]) -> None:
        """See TemplateDetector.prime."""
        self.static.prime(frames_rgb)

    def _predicted(self) -> tuple[float, float] | None:
        if self._last is None:
            return None
        return self._last[0] + self._vel[0], self._last[1] + self._vel[1]

    def _accept(self, x: float, y: float) -> None:
        self._known_vel = self._last is not None and self._lost == 0
        if self._known_vel:
            self._vel = (x - self._last[0], y - self._last[1])  # type: ignore[index]
        else:
            self._vel = (0.0, 0.0)
        if self._fresh:
            self._first, self._fresh = (x, y), False
        if self._still_at is None or math.hypot(x - self._still_at[0], y - self._still_at[1]) > self.cfg.moved_px:
            if self._still_at is not None and self._first is not None:
                self._start_pose, self._first = self._first, None  # verified: it moved
            self._still_at, self._still = (x, y), 0
        else:
            self._still += 1
        self._last, self._lost = (x, y), 0

    def _miss(self) -> Detection:
        if self._last is not None:
            self._lost += 1
            if self._lost > self.cfg.lost_forget:
                self._last, self._lost = None, 0
        return NOT_FOUND

    def _due_for_verification(self) -> bool:
        return self._still > 0 and self._still % self.cfg.verify_every == 0


class ShapeDetector(_Tracker):
    """A one-colour sprite found by its shape against its surroundings (see the module doc).

    sprites_rgba: the animation frames, RGBA uint8 [h, w, 4] (alpha = mask), each one colour; positions are the
    centre of the sprite image (its top-left is reported as the corner anchor).
    """

    def __init__(self, sprites_rgba: list[np.ndarray], cfg: ShapeConfig | None = None, name: str = "template"):
        if not sprites_rgba:
            raise InputError("shape detector: no sprite image given")
        cfg = cfg or ShapeConfig()
        self.name = name
        self.sprites = [np.ascontiguousarray(s) for s in sprites_rgba]
        self.shapes = [_shape(s, cfg.ring_px) for s in self.sprites]
        super().__init__(cfg, cell=static_cell(self.sprites))
        self._pad = max(max(sh.w, sh.h) for sh in self.shapes)

    def _dist(self, frame: np.ndarray, colour: tuple[int, int, int], x0: int, y0: int, x1: int,
              y1: int) -> np.ndarray:
        """D over frame[y0:y1, x0:x1] (a window that may reach past the frame: padded with 'not the colour')."""
        import cv2

        H, W = frame.shape[:2]
        cx0, cy0, cx1, cy1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
        d = colour_distance(frame[cy0:cy1, cx0:cx1], np.array(colour))
        if (cx0, cy0, cx1, cy1) != (x0, y0, x1, y1):
            d = cv2.copyMakeBorder(d, cy0 - y0, y1 - cy1, cx0 - x0, x1 - cx1, cv2.BORDER_CONSTANT, value=255.0)
        return d

    def _score_map(self, d: np.ndarray, sh: _Shape) -> np.ndarray:
        """Shape correlation of every placement of `sh` in D (see the module doc); 0 where undefined."""
        import cv2

        s_in = cv2.matchTemplate(d, sh.inside, cv2.TM_CCORR)
        s_ring = cv2.matchTemplate(d, sh.ring, cv2.TM_CCORR)
        s2 = cv2.matchTemplate(d * d, sh.region, cv2.TM_CCORR)
        n = sh.n_in + sh.n_ring
        m_in, m_ring = s_in / sh.n_in, s_ring / sh.n_ring
        mean = (s_in + s_ring) / n
        sd = np.sqrt(np.maximum(s2 / n - mean * mean, 0.0))
        ncc = math.sqrt(sh.n_in * sh.n_ring) / n * (m_ring - m_in) / np.maximum(sd, 1e-3)
        # the inside must have the colour, clearly more than the ring: a dark hole in a bright wall is no paddle
        ok = (sd > 2.0) & (m_in <= 0.75 * m_ring)
        return np.where(ok, ncc, 0.0).astype(np.float32)

    def _search(self, frame: np.ndarray, x0: int, y0: int, x1: int, y1: int,
                n: int) -> list[tuple[float, float, float, int]]:
        """The n best distinct placements in the window [x0, x1) x [y0, y1): (score, centre x, centre y, sprite)."""
        out: list[tuple[float, float, float, int]] = []
        dists: dict[tuple[int, int, int], np.ndarray] = {}
        for k, sh in enumerate(self.shapes):
            d = dists.get(sh.colour)
            if d is None:
                d = dists[sh.colour] = self._dist(frame, sh.colour, x0, y0, x1, y1)
            if d.shape[0] < sh.h or d.shape[1] < sh.w:
                continue
            sc = self._score_map(d, sh)
            work = sc.copy()
            for _ in range(n):
                j, i = np.unravel_index(int(np.argmax(work)), work.shape)
                best = float(work[j, i])
                if best < self.cfg.min_score:
                    break
                dx = _parabola(sc[j, i - 1], best, sc[j, i + 1]) if 0 < i < sc.shape[1] - 1 else 0.0
                dy = _parabola(sc[j - 1, i], best, sc[j + 1, i]) if 0 < j < sc.shape[0] - 1 else 0.0
                out.append((best, x0 + i + dx + (sh.w - 1) / 2, y0 + j + dy + (sh.h - 1) / 2, k))
                rx, ry = max(1, sh.w // 2), max(1, sh.h // 2)  # suppress this peak's neighbourhood
                work[max(0, j - ry):j + ry + 1, max(0, i - rx):i + rx + 1] = -1.0
        out.sort(key=lambda z: -z[0])
        return out[:n]

    def _on_static(self, x: float, y: float, k: int) -> bool:
        sh = self.shapes[k]
        return self.static.is_static_under(self._frame, sh.inside, round(x - (sh.w - 1) / 2),
                                           round(y - (sh.h - 1) / 2))

    def _whole_frame(self, frame: np.ndarray, moving_only: bool = False) -> tuple[float, float, float, int] | None:
        H, W = frame.shape[:2]
        P = self._pad
        cands = self._search(frame, -P, -P, W + P, H + P, self.cfg.candidates)
        moving = [c for c in cands if not self._on_static(c[1], c[2], c[3])]
        pool = moving if (moving or moving_only) else cands  # nothing moves that fits: an agent at rest is static too
        if not pool:
            return None
        pred = self._predicted() if self._last is not None else None
        if pred is None:
            return pool[0]
        # the motion prior once more: of the ones that fit about as well as the best, the nearest the prediction
        good = [c for c in pool if c[0] >= pool[0][0] - 0.1]
        return min(good, key=lambda c: math.hypot(c[1] - pred[0], c[2] - pred[1]))

    def _local(self, frame: np.ndarray, px: float, py: float, radius: int) -> tuple[float, float, float, int] | None:
        """The best placement with its centre within about `radius` px of (px, py)."""
        e = (self._pad + 1) // 2 + radius
        got = self._search(frame, int(px) - e, int(py) - e, int(px) + e + 1, int(py) + e + 1, 1)
        return got[0] if got else None

    def detect(self, frame_rgb: np.ndarray) -> Detection:
        if frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 frame [H, W, 3], got {frame_rgb.shape} {frame_rgb.dtype}")
        self._frame = frame_rgb
        self.static.observe(frame_rgb, force=self._fresh)
        hit = None
        pred = self._predicted()
        if pred is not None:  # the window grows with the speed, the frames lost, and while the speed is unknown
            # (twice the speed: a bounce or a flap reverses it)
            reach = self.cfg.local_radius_px * (1 if self._known_vel else 2) + math.ceil(2 * math.hypot(*self._vel))
            hit = self._local(frame_rgb, *pred, reach + 2 * self._lost)
        if hit is None and self._fresh and self._start_pose is not None:
            hit = self._local(frame_rgb, *self._start_pose, 2)
            if hit is not None and self._on_static(hit[1], hit[2], hit[3]):
                hit = None
        if hit is None:
            hit = self._whole_frame(frame_rgb)
        elif self._due_for_verification() and self._on_static(hit[1], hit[2], hit[3]):
            other = self._whole_frame(frame_rgb, moving_only=True)
            if other is not None:
                hit = other
                self.reset()
                self._fresh = False
        if hit is None:
            return self._miss()
        score, x, y, k = hit
        self._accept(x, y)
        sh = self.shapes[k]
        return Detection(x=x, y=y, found=True, angle_deg=0.0, sprite=k, score=float(min(1.0, max(0.0, score))),
                         x_tl=x - (sh.w - 1) / 2 + self.cfg.ring_px, y_tl=y - (sh.h - 1) / 2 + self.cfg.ring_px)


def _parabola(a: float, b: float, c: float) -> float:
    """Sub-pixel offset of a maximum b between neighbours a, c."""
    den = a - 2 * b + c
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < -1e-9 else 0.0


class ColourDetector(_Tracker):
    """`colour:R,G,B[,TOL]`: the centroid of the connected blob of pixels within TOL of the colour (D, see above)."""

    def __init__(self, colour: tuple[int, int, int], tol: float = 40.0, cfg: ShapeConfig | None = None,
                 name: str | None = None):
        self.colour = np.array(colour, np.uint8)
        self.tol = float(tol)
        self.name = name or f"colour:{colour[0]},{colour[1]},{colour[2]},{tol:g}"
        self._area: float | None = None  # the blob's usual area (running median of accepted blobs)
        self._areas: list[int] = []
        super().__init__(cfg or ShapeConfig(), cell=1)

    def detect(self, frame_rgb: np.ndarray) -> Detection:
        import cv2

        if frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 frame [H, W, 3], got {frame_rgb.shape} {frame_rgb.dtype}")
        self._frame = frame_rgb
        self.static.observe(frame_rgb, force=self._fresh)
        mask = (colour_distance(frame_rgb, self.colour) <= self.tol).astype(np.uint8)
        n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        blobs = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= self.cfg.min_area_px]
        if not blobs:
            return self._miss()
        changed = self.static.changed_mask(frame_rgb)
        pred = self._predicted() or (self._start_pose if self._fresh else None)

        def moving_part(i: int) -> tuple[int, float, float]:
            """(pixels of blob i that changed lately, their centroid)."""
            if changed is None:
                return int(stats[i, cv2.CC_STAT_AREA]), float(cents[i][0]), float(cents[i][1])
            ys, xs = np.nonzero((labels == i) & changed)
            return (len(xs), float(xs.mean()), float(ys.mean())) if len(xs) else (0, math.nan, math.nan)

        def centre(i: int) -> tuple[float, float]:
            """The blob's centroid; a blob far larger than the agent's usual one (merged with same-coloured scenery)
            gives the centroid of its moving part instead."""
            area = int(stats[i, cv2.CC_STAT_AREA])
            if self._area is not None and area > 3 * self._area and changed is not None:
                k, mx, my = moving_part(i)
                if k >= self.cfg.min_area_px:
                    return mx, my
            return float(cents[i][0]), float(cents[i][1])

        pick = None
        if pred is not None:  # tracking: the blob nearest the prediction, within reach
            reach = self.cfg.local_radius_px + math.hypot(*self._vel) + 2 * self._lost + math.sqrt(self._area or 16)
            near = []
            for i in blobs:
                cx, cy = centre(i)
                x0, y0 = stats[i, cv2.CC_STAT_LEFT], stats[i, cv2.CC_STAT_TOP]
                x1, y1 = x0 + stats[i, cv2.CC_STAT_WIDTH], y0 + stats[i, cv2.CC_STAT_HEIGHT]
                dist = math.hypot(max(x0 - pred[0], 0, pred[0] - x1), max(y0 - pred[1], 0, pred[1] - y1))
                if dist <= reach:
                    near.append((math.hypot(cx - pred[0], cy - pred[1]), i))
            if near:
                pick = min(near)[1]
        if pick is None:  # the whole frame: the largest blob that moves, else the largest
            moving = [(moving_part(i)[0], i) for i in blobs] if changed is not None else []
            moving = [m for m in moving if m[0] >= self.cfg.min_area_px]
            pick = max(moving)[1] if moving else max(blobs, key=lambda i: stats[i, cv2.CC_STAT_AREA])
        x, y = centre(pick)
        if self._due_for_verification() and changed is not None and moving_part(pick)[0] == 0:
            moving = [(moving_part(i)[0], i) for i in blobs if i != pick]
            moving = [m for m in moving if m[0] >= self.cfg.min_area_px]
            if moving:
                pick = max(moving)[1]
                x, y = centre(pick)
                self.reset()
                self._fresh = False
        area = int(stats[pick, cv2.CC_STAT_AREA])
        if self._area is None or area <= 3 * self._area:
            self._areas = ([*self._areas, area])[-64:]
            self._area = float(np.median(self._areas))
        self._accept(x, y)
        return Detection(x=x, y=y, found=True, angle_deg=0.0, sprite=0, score=1.0)


def make_colour_detector(arg: str, cfg: ShapeConfig | None = None) -> ColourDetector:
    """`R,G,B[,TOL]` (0..255 each; TOL default 40, in units of the colour distance) -> ColourDetector."""
    parts = [p.strip() for p in arg.split(",") if p.strip()]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) not in (3, 4) or not all(0 <= v <= 255 for v in vals[:3]) or (len(vals) == 4 and vals[3] <= 0):
        raise InputError(f"bad detector spec 'colour:{arg}': give R,G,B[,TOL] with R, G, B in 0..255 and TOL > 0, "
                         "e.g. colour:214,92,64 or colour:214,92,64,30")
    rgb = (int(vals[0]), int(vals[1]), int(vals[2]))
    return ColourDetector(rgb, vals[3] if len(vals) == 4 else 40.0, cfg, name=f"colour:{arg.strip()}")
