"""Failure marks: the lost lives that a game shows but does not end on, found from the env's own episode ends.

Refine learns from the env's termination (vidimit.refine): the steps before it are not imitated, and the branches
there find the action that avoids it. A game with lives ends only on the last one, so its earlier failures look,
to refine, like steps worth imitating (Catcher: three lives, so two misses of every three were kept as examples,
BENCHMARKS.md "Session 14"). Refine may not read the env's `info`, but it sees the frames, and a game that counts
lives draws them. This module finds that drawing without knowing the game:

- a *persistent change* is a pixel of the policy's 80x80 input that changes by more than `threshold` grey levels
  and was steady for `steady` steps before and after (a sprite passing over a pixel changes it twice in a few
  steps; a life that goes out changes it once, for good), at a pixel that changes at most `rare` times in the
  episode (the paddle's or the pipes' pixels change all the time);
- the *band*: the rows where such changes happen at the very end of the terminated episodes (the last life going
  out). It is accepted only if it behaves as a lives counter: at least `min_terminated` terminated episodes, and in
  most of them (`agree`) the band changes at the end and the same number m >= 1 of times before it, and no episode
  shows more than m earlier changes. A score that counts up, an overlay that appears at game over, or a game
  with no lives fails one of these, and refine is then exactly as without marks.
- the *marks* of an episode: the steps, before its end, where the band changes persistently: the failures that did
  not end it. Refine treats each like the termination (RefineConfig.marks).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

THRESHOLD = 24  # grey levels: sprites differ from what they cover by 50-200, the env's own frames have no noise
STEADY = 8  # steps a changed pixel must hold its value before and after
RARE = 3  # changes in one episode, at most, of a pixel that can mark a failure
END = 2  # a change in the last this many steps of a terminated episode is its end's


@dataclass(frozen=True)
class Band:
    """The rows [top, bottom) of the 80x80 input where a game draws its lives, and the number of marks (lives lost
    before the last) that a terminated episode shows in them."""

    top: int
    bottom: int
    marks: int

    def changed(self, a: np.ndarray, b: np.ndarray, threshold: int = THRESHOLD) -> bool:
        """Whether frame b differs from frame a inside the band (a life went out between them)."""
        ra = a[self.top:self.bottom].astype(np.int16)
        rb = b[self.top:self.bottom].astype(np.int16)
        return bool(np.abs(ra - rb).max(initial=0) > threshold)


def persistent_changes(frames80: np.ndarray, threshold: int = THRESHOLD, steady: int = STEADY,
                       rare: int = RARE) -> list[tuple[int, int]]:
    """[(t, row)] of every persistent change (module docstring) in an episode's frames [T+1, 80, 80]: frame t
    differs from frame t-1 at a pixel of that row, steady `steady` steps on both sides (fewer where the episode
    starts or ends)."""
    f = np.asarray(frames80)
    if len(f) < 2:
        return []
    diff = np.abs(f[1:].astype(np.int16) - f[:-1].astype(np.int16)) > threshold  # [T, 80, 80]; index t-1 = step t
    counts = diff.sum(axis=0)
    cand = (counts >= 1) & (counts <= rare)
    if not cand.any():
        return []
    ts, ys, xs = np.nonzero(diff & cand[None])
    out: set[tuple[int, int]] = set()
    by_pixel: dict[tuple[int, int], list[int]] = {}
    for t, y, x in zip(ts.tolist(), ys.tolist(), xs.tolist(), strict=True):
        by_pixel.setdefault((y, x), []).append(t + 1)
    for (y, _x), times in by_pixel.items():
        for i, t in enumerate(times):
            before = times[i - 1] if i > 0 else None
            after = times[i + 1] if i + 1 < len(times) else None
            if (before is None or t - before >= steady) and (after is None or after - t >= steady):
                out.add((t, y))
    return sorted(out)


def _events(changes: Sequence[tuple[int, int]], top: int, bottom: int) -> list[int]:
    """The steps of changes inside rows [top, bottom), changes within `STEADY` steps merged into the first."""
    steps = sorted({t for t, y in changes if top <= y < bottom})
    events: list[int] = []
    for t in steps:
        if not events or t - events[-1] >= STEADY:
            events.append(t)
    return events


def find_band(episodes: Sequence[tuple[np.ndarray, bool]], min_terminated: int = 3, agree: float = 0.8
              ) -> Band | None:
    """The lives band from played episodes [(frames80, terminated)], or None where the frames show no lives counter
    (module docstring)."""
    changes = [(persistent_changes(f), len(f) - 1, term) for f, term in episodes if f is not None and len(f) > 1]
    ends = [{y for t, y in ch if t > T - END} for ch, T, term in changes if term]
    if len(ends) < min_terminated:
        return None
    rows = Counter(y for e in ends for y in e)
    common = sorted(y for y, c in rows.items() if c >= agree * len(ends))
    if not common:
        return None
    top, bottom = common[0], common[-1] + 1
    if bottom - top > 8:  # a lives counter is a short row of pips or digits, not half the screen
        return None
    before = []  # per episode: the band's changes before its end
    term_counts = []  # the same, of the terminated episodes only
    ended = 0  # terminated episodes whose band changed at the end
    for ch, T, term in changes:
        ev = _events(ch, top, bottom)
        at_end = term and any(t > T - END for t in ev)
        n = sum(1 for t in ev if not (term and t > T - END))
        before.append(n)
        if term:
            term_counts.append(n)
            ended += at_end
    m, n_m = Counter(term_counts).most_common(1)[0]
    if m < 1 or n_m < agree * len(term_counts) or ended < agree * len(term_counts):
        return None
    if max(before) > m:  # more failures than lives: not a lives counter
        return None
    return Band(top, bottom, m)


def episode_marks(frames80: np.ndarray, terminated: bool, band: Band | None) -> tuple[int, ...]:
    """The steps of an episode where the band changed persistently before its end (a life lost, not the last)."""
    if band is None or frames80 is None or len(frames80) < 2:
        return ()
    T = len(frames80) - 1
    # every test of a persistent change is per pixel, so the band's rows alone give the band's changes
    ev = _events(persistent_changes(np.asarray(frames80)[:, band.top:band.bottom]), 0, band.bottom - band.top)
    return tuple(t for t in ev if not (terminated and t > T - END))
