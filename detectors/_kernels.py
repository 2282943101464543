"""The template detector's per-frame inner loop, compiled with numba when it is installed.

Why compiled: decode takes ~0.2 ms a frame and the default detector must cost a fraction of that *while
the decoder runs between its calls*. Measured: the same numpy/OpenCV fast path costs ~85 us on frames
in memory but ~160 us between decodes, because the decoder's megabytes of traffic evict the many code
paths a dozen numpy and OpenCV calls walk through. One compiled loop touches far less. Without numba
the same arithmetic runs through OpenCV and numpy (identical results up to float rounding).

`sparse_ssd(frame, x0, y0, rw, rows, vals, grid)`:
    frame: [H, W, 3] uint8 RGB;  the window is frame[y0:y0+rw, x0:x0+rw] (a 1-px margin around it must exist)
    rows:  [C, K] int64, flat offsets (row stride rw) of each candidate's K sample points
    vals:  [C, K] float32, the template's blurred luma there
    grid:  [G] int64, flat offsets of the positions searched
    ->     [C, G] float64 sum of squared differences of the window's blurred luma (BT.601 luma, 3x3 [1 2 1]^2/16)
`fast_eval(..., stds, n_side, lo, hi)`: that table's best row with its sub-pixel / sub-step refinement, in one
call (see _select_body).
"""

from __future__ import annotations

import numpy as np

_W_R, _W_G, _W_B = 0.299, 0.587, 0.114


def sparse_ssd_numpy(frame: np.ndarray, x0: int, y0: int, rw: int, rows: np.ndarray, vals: np.ndarray,
                     grid: np.ndarray) -> np.ndarray:
    import cv2

    gray = cv2.cvtColor(np.ascontiguousarray(frame[y0 - 1:y0 + rw + 1, x0 - 1:x0 + rw + 1]), cv2.COLOR_RGB2GRAY)
    roi = cv2.GaussianBlur(gray.astype(np.float32), (3, 3), 0)[1:-1, 1:-1].ravel()
    d = roi[rows[:, None, :] + grid[None, :, None]] - vals[:, None, :]
    return np.einsum("cok,cok->co", d, d).astype(np.float64)


def _select_body(ssd, stds, K, n_side, lo, hi):  # compiled as it is when numba is there
    """Best candidate of an [C, n_side^2] SSD table: (row, offset index, nrms, rms, sub-pixel dx, dy, on_edge,
    sub-step angle); lo/hi[c] = the row of the same sprite one angle step down/up, or -1."""
    C, G = ssd.shape
    best_c, best_o, best_n = 0, 0, 1e30
    mins = np.empty(C, np.float64)
    for c in range(C):
        m, mo = ssd[c, 0], 0
        for o in range(1, G):
            if ssd[c, o] < m:
                m, mo = ssd[c, o], o
        mins[c] = m
        nr = np.sqrt(max(m, 0.0) / K) / stds[c]
        if nr < best_n:
            best_c, best_o, best_n = c, mo, nr
    j, i = best_o // n_side, best_o % n_side
    edge = i == 0 or j == 0 or i == n_side - 1 or j == n_side - 1
    dx = dy = dang = 0.0
    b = ssd[best_c, best_o]
    if not edge:
        a, c2 = ssd[best_c, best_o - 1], ssd[best_c, best_o + 1]
        den = a - 2 * b + c2
        if den > 1e-9:
            dx = min(0.5, max(-0.5, 0.5 * (a - c2) / den))
        a, c2 = ssd[best_c, best_o - n_side], ssd[best_c, best_o + n_side]
        den = a - 2 * b + c2
        if den > 1e-9:
            dy = min(0.5, max(-0.5, 0.5 * (a - c2) / den))
    if lo[best_c] >= 0 and hi[best_c] >= 0:
        a, c2 = mins[lo[best_c]], mins[hi[best_c]]
        den = a - 2 * mins[best_c] + c2
        if den > 1e-9:
            dang = min(0.5, max(-0.5, 0.5 * (a - c2) / den))
    return best_c, best_o, best_n, np.sqrt(max(b, 0.0) / K), dx, dy, edge, dang


try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency; this keeps the detector working without it
    njit = None

if njit is not None:

    @njit(cache=True, nogil=True, fastmath=True)
    def _sparse_ssd_compiled(frame, x0, y0, rw, rows, vals, grid):
        n = rw + 2
        lum = np.empty((n, n), np.float32)
        for y in range(n):
            yy = y0 - 1 + y
            for x in range(n):
                xx = x0 - 1 + x
                lum[y, x] = (np.float32(_W_R) * frame[yy, xx, 0] + np.float32(_W_G) * frame[yy, xx, 1]
                             + np.float32(_W_B) * frame[yy, xx, 2])
        hor = np.empty((n, rw), np.float32)
        for y in range(n):
            for x in range(rw):
                hor[y, x] = lum[y, x] + 2.0 * lum[y, x + 1] + lum[y, x + 2]
        blur = np.empty(rw * rw, np.float32)
        for y in range(rw):
            for x in range(rw):
                blur[y * rw + x] = (hor[y, x] + 2.0 * hor[y + 1, x] + hor[y + 2, x]) * 0.0625
        C, K = rows.shape
        G = grid.shape[0]
        out = np.empty((C, G), np.float64)
        for c in range(C):
            for o in range(G):
                g = grid[o]
                s = 0.0
                for k in range(K):
                    d = blur[rows[c, k] + g] - vals[c, k]
                    s += d * d
                out[c, o] = s
        return out

    _select_compiled = njit(cache=True, nogil=True)(_select_body)

    @njit(cache=True, nogil=True)
    def _fast_eval_compiled(frame, x0, y0, rw, rows, vals, grid, stds, n_side, lo, hi):
        ssd = _sparse_ssd_compiled(frame, x0, y0, rw, rows, vals, grid)
        return _select_compiled(ssd, stds, rows.shape[1], n_side, lo, hi)

    fast_eval = _fast_eval_compiled  # sparse_ssd then select, in one compiled call (no Python frame around it)

    COMPILED = True
else:  # pragma: no cover

    def fast_eval(frame: np.ndarray, x0: int, y0: int, rw: int, rows: np.ndarray, vals: np.ndarray,
                  grid: np.ndarray, stds: np.ndarray, n_side: int, lo: np.ndarray, hi: np.ndarray) -> tuple:
        ssd = sparse_ssd_numpy(frame, x0, y0, rw, rows, vals, grid)
        return _select_body(ssd, stds, rows.shape[1], n_side, lo, hi)

    COMPILED = False
