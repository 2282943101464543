"""Detections -> phi(s_t): the agent's position and velocity, so the dynamics are Markov in phi.

Definition (the same offline in `phi_from_track` and online in `OnlinePhi`):
    p[t]   = the anchor's position in frame pixels (x, y)
    v[t]   = p[t] - p[t-1]      (backward difference, px/frame); v[0] = 0
    phi[t] = (x, y, vx, vy)                         with history=1 (the default)
           = (x, y, vx, vy, vx1, vy1), v1[t] = v[t-1]  with history=2 ("two past differences")

Why velocity: position alone is not Markov for a bird under gravity (the same height is reached
rising and falling). Why the first velocity is 0 and flagged: it is not observed; `filled[0]` is True
so no transition starting at frame 0 is used as expert evidence, and the online twin does the same
after `reset()`, so video and env phi agree step for step.

Gaps. The detector may miss the agent. A run of at most `max_gap` missing frames between two found
frames is linearly interpolated and flagged `filled`; so is the frame right after a gap (its
velocity reaches into the gap). A longer run, or one at the start or the end, cannot be interpolated
honestly: it is held at the nearest found position (velocity 0) only so that the array stays finite,
flagged `filled`, and `segments()` splits the trajectory there; nothing is invented unflagged.
A video whose agent was found in fewer than `min_found` of its frames is an `InputError` naming the
fraction.

Anchor (the lesson of the issue, point 4). The centre of a rotated sprite's bounding box moves when
the sprite turns, and a phi built on it makes the step after every flap look like another flap. Our
detectors report the sprite's rotation centre (`Track.pos_px`) and, for games that place the *rotated*
surface by its top-left corner (the classic FlapPyBird), that corner (`Track.pos_tl_px`). Between
flaps the physical anchor moves with constant acceleration (gravity, or none at terminal speed), so
its third differences vanish; the other one picks up the bounding box's size changes. `anchor="auto"`
picks the candidate with the smaller mean |third difference| (capped, so flaps count the same for
both). Resolve it once per dataset with `resolve_phi_config` and hand the result to `OnlinePhi`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from vidimit.errors import InputError
from vidimit.types import Phi, Track

ANCHORS = ("auto", "centre", "topleft")


@dataclass(frozen=True)
class PhiConfig:
    """anchor:    "auto" (pick per dataset, see the module doc), "centre" (rotation centre) or "topleft"
    max_gap:   missing runs of at most this many frames between found ones are interpolated (and flagged)
    min_found: a track found in fewer than this fraction of its frames is refused
    history:   1 -> (x, y, vx, vy); 2 -> also the previous velocity (vx1, vy1)
    """

    anchor: str = "auto"
    max_gap: int = 4
    min_found: float = 0.5
    history: int = 1

    def __post_init__(self) -> None:
        if self.anchor not in ANCHORS:
            raise InputError(f"phi anchor {self.anchor!r}: expected one of {', '.join(ANCHORS)}")
        if self.history not in (1, 2):
            raise InputError(f"phi history {self.history}: expected 1 or 2")
        if self.max_gap < 0 or not 0.0 <= self.min_found <= 1.0:
            raise InputError(f"phi max_gap {self.max_gap} / min_found {self.min_found}: need >= 0 / in [0, 1]")

    @property
    def names(self) -> tuple[str, ...]:
        return ("x", "y", "vx", "vy") if self.history == 1 else ("x", "y", "vx", "vy", "vx1", "vy1")


def anchor_positions(track: Track, anchor: str) -> np.ndarray:
    """[T, 2] float32 positions of `anchor` ("centre" or "topleft"); NaN where not found."""
    if anchor == "centre":
        return track.pos_px
    if anchor == "topleft":
        if track.pos_tl_px is None:
            raise InputError(f"track {track.source or '?'}: its detector reports no top-left anchor; use anchor=centre")
        return track.pos_tl_px
    raise ValueError(f"anchor must be centre or topleft here, got {anchor!r}")


def irregularity(pos_px: np.ndarray, cap_px: float = 2.0) -> tuple[float, int]:
    """(mean of min(|third difference|, cap) over runs of 4 consecutive found frames, number of terms).

    Zero for motion with piecewise-constant acceleration; each flap adds a few capped terms.
    """
    ok = np.isfinite(pos_px).all(axis=1)
    if len(pos_px) < 4:
        return 0.0, 0
    d3 = pos_px[3:] - 3 * pos_px[2:-1] + 3 * pos_px[1:-2] - pos_px[:-3]
    valid = ok[3:] & ok[2:-1] & ok[1:-2] & ok[:-3]
    if not valid.any():
        return 0.0, 0
    terms = np.minimum(np.abs(d3[valid]), cap_px).sum(axis=1)
    return float(terms.mean()), int(valid.sum())


def choose_anchor(tracks: Track | list[Track]) -> str:
    """The anchor whose motion is the most regular over all `tracks` ("centre" unless "topleft" is clearly so)."""
    tracks = [tracks] if isinstance(tracks, Track) else list(tracks)
    if not tracks or any(t.pos_tl_px is None for t in tracks):
        return "centre"
    score = {}
    for anchor in ("centre", "topleft"):
        total, n = 0.0, 0
        for t in tracks:
            m, k = irregularity(anchor_positions(t, anchor))
            total, n = total + m * k, n + k
        score[anchor] = total / n if n else 0.0
    # the centre is the default (our env's physics); the corner must win by a margin
    return "topleft" if score["topleft"] < 0.8 * score["centre"] else "centre"


def resolve_phi_config(tracks: Track | list[Track], cfg: PhiConfig) -> PhiConfig:
    """`cfg` with a concrete anchor: "auto" is decided once over the whole dataset."""
    return replace(cfg, anchor=choose_anchor(tracks)) if cfg.anchor == "auto" else cfg


def _check_found(track: Track, cfg: PhiConfig) -> None:
    T = len(track)
    frac = track.found_fraction
    if T == 0:
        raise InputError(f"{track.source or 'track'}: no frames")
    if frac < cfg.min_found:
        raise InputError(f"{track.source or 'track'}: the agent was found in only {frac:.1%} of {T} frames "
                         f"({int(track.found.sum())}; fewer than {cfg.min_found:.0%}); check the video or pass "
                         f"another --detector")


def fill_gaps(pos_px: np.ndarray, found: np.ndarray, max_gap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions with gaps filled, missing [T] bool, long [T] bool = in a gap too long to interpolate).

    Short interior gaps: linear interpolation. Long, leading or trailing gaps: the nearest found position.
    """
    T = len(found)
    p = pos_px.astype(np.float64).copy()
    missing = ~found.astype(bool)
    long_gap = np.zeros(T, bool)
    idx = np.flatnonzero(found)
    if len(idx) == 0:
        raise InputError("no frame with the agent found")
    t = 0
    while t < T:
        if not missing[t]:
            t += 1
            continue
        s = t
        while t < T and missing[t]:
            t += 1
        e = t  # gap is [s, e)
        if s > 0 and e < T and e - s <= max_gap:
            w = (np.arange(s, e) - (s - 1)) / (e - (s - 1))
            p[s:e] = p[s - 1][None] * (1 - w[:, None]) + p[e][None] * w[:, None]
        else:
            long_gap[s:e] = True
            if s == 0:
                p[s:e] = p[e]
            elif e == T:
                p[s:e] = p[s - 1]
            else:  # hold the last position for the first half, the next for the second
                mid = (s + e) // 2
                p[s:mid] = p[s - 1]
                p[mid:e] = p[e]
    return p, missing, long_gap


def _assemble(p: np.ndarray, filled: np.ndarray, long_gap: np.ndarray, history: int) -> np.ndarray:
    T = len(p)
    v = np.zeros_like(p)
    v[1:] = p[1:] - p[:-1]
    # a velocity across a long gap is meaningless: zero it (those frames are flagged anyway)
    bad_v = np.zeros(T, bool)
    bad_v[1:] = long_gap[1:] | long_gap[:-1]
    v[bad_v] = 0.0
    cols = [p, v]
    if history == 2:
        v1 = np.zeros_like(v)
        v1[1:] = v[:-1]
        cols.append(v1)
    return np.concatenate(cols, axis=1).astype(np.float32)


def phi_flags(missing: np.ndarray, history: int) -> np.ndarray:
    """filled[t]: phi[t] uses a position that was not observed (t itself, or the frames its velocities reach)."""
    T = len(missing)
    filled = missing.copy()
    for k in range(1, history + 1):
        filled[:k] = True  # the first velocities are not observed
        if k < T:
            filled[k:] |= missing[:-k]
    return filled


def phi_from_track(track: Track, cfg: PhiConfig | None = None) -> Phi:
    """phi [T, D] for one video (see the module doc); InputError when the agent was found in < min_found."""
    cfg = cfg or PhiConfig()
    _check_found(track, cfg)
    anchor = choose_anchor(track) if cfg.anchor == "auto" else cfg.anchor
    p, missing, long_gap = fill_gaps(anchor_positions(track, anchor), track.found, cfg.max_gap)
    values = _assemble(p, missing, long_gap, cfg.history)
    return Phi(values=values, filled=phi_flags(missing, cfg.history), names=cfg.names, source=track.source)


def segments(track: Track, cfg: PhiConfig | None = None, min_len: int = 2) -> list[tuple[int, int]]:
    """[start, end) frame ranges of the trajectory between gaps too long to interpolate (for sequence models)."""
    cfg = cfg or PhiConfig()
    _, _, long_gap = fill_gaps(anchor_positions(track, "centre"), track.found, cfg.max_gap)
    out, t, T = [], 0, len(long_gap)
    while t < T:
        if long_gap[t]:
            t += 1
            continue
        s = t
        while t < T and not long_gap[t]:
            t += 1
        if t - s >= min_len:
            out.append((s, t))
    return out


class OnlinePhi:
    """The same phi, one detection at a time, for the explorer in the env.

    Identical to `phi_from_track` on every found frame. A missed frame cannot be interpolated online
    (the future is unknown), so it is extrapolated at constant velocity and flagged (`last_filled`);
    after more than `max_gap` misses the position is held and the velocity set to 0, as offline.
    `anchor="auto"` means "centre" here (our envs rotate sprites about their centre); resolve it on the
    videos with `resolve_phi_config` first when they may come from a corner-anchored game.
    """

    def __init__(self, cfg: PhiConfig | None = None):
        self.cfg = cfg or PhiConfig()
        self.anchor = "centre" if self.cfg.anchor == "auto" else self.cfg.anchor
        self.names = self.cfg.names
        self.reset()

    def reset(self) -> None:
        self._p: np.ndarray | None = None
        self._v = np.zeros(2)
        self._v1 = np.zeros(2)
        self._miss = 0
        self._t = 0
        self._recent: list[bool] = []  # missed flags of the last `history` frames
        self.last_filled = True

    def update(self, detection: object) -> np.ndarray:
        """Detection (x, y, found, x_tl, y_tl) -> phi [D] float32 for this frame."""
        found = bool(getattr(detection, "found", False))
        if found:
            if self.anchor == "topleft":
                p = np.array([detection.x_tl, detection.y_tl], np.float64)  # type: ignore[attr-defined]
            else:
                p = np.array([detection.x, detection.y], np.float64)  # type: ignore[attr-defined]
            if not np.isfinite(p).all():
                found = False
        prev_v = self._v.copy()
        filled = not found or any(self._recent) or self._t < self.cfg.history
        if found:
            v = np.zeros(2) if (self._p is None or self._miss > self.cfg.max_gap) else p - self._p
            self._miss = 0
        else:
            self._miss += 1
            if self._p is None:
                p, v = np.zeros(2), np.zeros(2)
            elif self._miss <= self.cfg.max_gap:
                p, v = self._p + self._v, self._v.copy()
            else:
                p, v = self._p.copy(), np.zeros(2)
        self._recent = ([*self._recent, not found])[-self.cfg.history:]
        self._v1 = prev_v if self._t > 0 else np.zeros(2)
        self._p, self._v = p, v
        self._t += 1
        self.last_filled = filled
        cols = [p, v] if self.cfg.history == 1 else [p, v, self._v1]
        return np.concatenate(cols).astype(np.float32)
