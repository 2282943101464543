"""Benchmark (issue 13): every video detected from the detector as built (what `detect` / learn do now, so that a
video's track depends on no other video and not on --workers) against one detector carried from video to video
(what they did before), on the shipped recordings of both built-in games.

    .venv/bin/python bench/bench_detect_fresh.py [--games flapper,catcher]

Prints, per video, the fraction of frames within 2 px of truth/ both ways, the fraction of frames whose position
differs between the two, and the largest difference; per game, the time of each (one process, one after the other:
`fresh_detector`, what detect_one uses, shares the template caches between the videos' copies).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ENVS = {"flapper": "vidimit/Flapper-v0", "catcher": "vidimit/Catcher-v0"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--games", default="flapper,catcher")
    args = ap.parse_args()
    import vidimit  # noqa: F401  (headless SDL)
    from vidimit.detectors import detect_video, make_detector
    from vidimit.expert_data import fresh_detector
    from vidimit.video import list_videos, open_video

    for game in args.games.split(","):
        paths = list_videos([ROOT / "recordings" / game])
        det = make_detector(None, ENVS[game])
        pristine = copy.deepcopy(det)
        detect_video(open_video(paths[0]), copy.deepcopy(pristine), progress=False)  # numba's kernels loaded
        #                                                                                 (and not the caches)
        t0 = time.perf_counter()
        carried = [detect_video(open_video(p), det, progress=False) for p in paths]
        t_carried = time.perf_counter() - t0
        t0 = time.perf_counter()
        fresh = [detect_video(open_video(p), fresh_detector(pristine), progress=False) for p in paths]
        t_fresh = time.perf_counter() - t0
        ok_c = ok_f = n_all = 0
        for p, a, b in zip(paths, carried, fresh, strict=True):
            t = np.load(p.parent / "truth" / (p.stem + ".npz"))["pos_px"]
            n = min(len(t), len(a))
            ea = np.linalg.norm(a.pos_px[:n] - t[:n], axis=1) <= 2
            eb = np.linalg.norm(b.pos_px[:n] - t[:n], axis=1) <= 2
            d = np.linalg.norm(np.nan_to_num(a.pos_px, nan=-99) - np.nan_to_num(b.pos_px, nan=-99), axis=1)
            ok_c, ok_f, n_all = ok_c + int(ea.sum()), ok_f + int(eb.sum()), n_all + n
            print(f"{p.name}: within 2 px carried {ea.mean():.4f} fresh {eb.mean():.4f}; frames differing "
                  f"{np.mean(d > 0.01):.4f}, largest difference {d.max():.2f} px")
        print(f"{game}: within 2 px carried {ok_c / n_all:.4%}, fresh {ok_f / n_all:.4%} ({n_all} frames); "
              f"decode + detect carried {t_carried:.2f} s, fresh {t_fresh:.2f} s (ratio {t_fresh / t_carried:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
