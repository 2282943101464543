"""Issue 11, item 6: does a 2x4-px object survive the ONE preprocessing (vidimit/frames.py) into the policy's 80x80?

For each built-in game, a 2x4 object of the Catcher's object colour is put at every placement in a block of
positions that covers every phase of the resize (x over 2 * (W / 80) columns, y over 2 * (H / 80) rows, in an
empty part of a real env frame), and the peak change it makes in the 80x80 input is measured: the worst
placement is what a policy can count on. The same is measured for an exact area resize (cv2.INTER_AREA of the
grey frame), the best a linear 80x80 reduction can do. Prints a table; tests/test_frames.py asserts the bounds.

    .venv/bin/python bench/bench_small_objects.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))


def main() -> None:
    from _small_objects import small_object_visibility

    print(f"{'game':<10} {'frame':>9} {'contrast':>9} {'worst peak':>11} {'median':>7} {'area worst':>11}  "
          "worst/contrast")
    for game in ("catcher", "flapper"):
        r = small_object_visibility(game)
        print(f"{game:<10} {r['size']:>9} {r['contrast']:>9.0f} {r['worst']:>11.0f} {r['median']:>7.0f} "
              f"{r['area_worst']:>11.0f}  {r['worst'] / r['contrast']:.2f}")


if __name__ == "__main__":
    main()
