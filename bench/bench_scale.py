"""Benchmark (issue 13): detection over worker processes and Ray, learn's time and memory from 10 to 100 videos,
and the memory of detecting one hour of video.

    .venv/bin/python bench/bench_scale.py [--part detect|learn|hour|all] [--work /tmp/vidimit-bench-scale]
                                          [--repeats 2] [--sizes 10,30,100] [--no-ray]

Every figure comes from the real CLI (`vidimit record`, `vidimit detect`, `vidimit learn`) run as a subprocess.

- detect: 20 Flapper videos of 1000 env steps (1001 frames; `vidimit record --seed 0`), `vidimit detect` with
  --workers 1, --workers 2 and --ray auto, interleaved --repeats times in ONE run (the best wall time of each
  counts: on a shared machine the best is the least disturbed). frames/s = all frames / the command's detection wall
  time (the `wall` line it prints, which excludes interpreter start-up; Ray's includes starting its local instance)
  and the ratio to 1 worker (the bar: >= 1.8 with 2 workers on 2 quiet cores).
- learn: `vidimit learn` on the first 10, 30, 100 of 100 such videos with FIXED reduced settings, the same for every
  size: `--preset tiny --refine-steps 0 --set policy__epochs=1 policy__evals_per_epoch=1 --rerun off` (tiny:
  2 cycles of 1000 explorer steps, 40 predictor steps, 2500 dynamics steps; 1 policy epoch, so the policy's steps
  grow with the data as the default's 20 epochs would). Wall time, each stage's time (learn's metrics.jsonl:
  detect/seconds, predictor/seconds, cycle/seconds summed, dynamics/seconds summed (fit f + infer), policy/seconds)
  and peak RSS: the largest sum over learn's process tree (its worker processes too), sampled from /proc every
  0.1 s, and getrusage's ru_maxrss of the largest single process. RSS counts the pages of the memory-mapped frame
  store that are resident (file-backed, which the kernel can drop); the anonymous part (RssAnon) is printed beside
  it. Bar: <= 2.5 GB at 100 videos.
- hour: one 108,000-frame video (108 of those recordings end to end: 1 h at 30 fps), `vidimit detect` on it:
  peak RSS (bar <= 1.5 GB) and frames/s.

Prints its figures and writes bench/results/scale.json (merged with the parts run before).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from _stamp import stamp  # noqa: E402

VIDIMIT = [sys.executable, "-m", "vidimit.cli"]
ENV = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy", "PYGAME_HIDE_SUPPORT_PROMPT": "1"}
LEARN_SETTINGS = ["--preset", "tiny", "--refine-steps", "0", "--set", "policy__epochs=1", "policy__evals_per_epoch=1",
                  "--rerun", "off", "--seed", "0"]


def _tree_rss_bytes(pid: int) -> tuple[int, int]:
    """(VmRSS, RssAnon) summed over `pid` and all its descendants (from /proc). RssAnon leaves out file-backed
    pages: the shared libraries and the memory-mapped frame store, which the kernel can drop and read again."""
    total, anon, todo, seen = 0, 0, [pid], set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) * 1024
                elif line.startswith("RssAnon:"):
                    anon += int(line.split()[1]) * 1024
            for task in Path(f"/proc/{p}/task").iterdir():
                kids = (task / "children").read_text().split()
                todo.extend(int(k) for k in kids)
        except (OSError, ValueError):
            continue
    return total, anon


def run_measured(cmd: list[str], log: Path) -> dict:
    """Run a command; its wall time, the peak of its process tree's summed RSS (sampled every 0.1 s), stdout."""
    print("$", " ".join(str(c) for c in cmd[2:]), flush=True)
    t0 = time.perf_counter()
    with open(log, "w") as err:
        p = subprocess.Popen([str(c) for c in cmd], stdout=subprocess.PIPE, stderr=err, text=True, env=ENV)
        peak = [0, 0]

        def sample() -> None:
            while p.poll() is None:
                rss, anon = _tree_rss_bytes(p.pid)
                peak[0], peak[1] = max(peak[0], rss), max(peak[1], anon)
                time.sleep(0.1)

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        out, _ = p.communicate()
        th.join()
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"failed ({p.returncode}): {' '.join(map(str, cmd))}\n{log.read_text()[-3000:]}")
    return {"wall_s": wall, "peak_tree_rss_mb": peak[0] / 2**20, "peak_tree_anon_mb": peak[1] / 2**20, "stdout": out,
            "maxrss_children_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}


def ensure_recordings(work: Path, n: int) -> Path:
    """n Flapper expert videos of 1000 env steps (seeds 0..n-1), recorded once and reused."""
    rec = work / "rec"
    have = sorted(rec.glob("*.mp4"))
    if len(have) < n:
        r = subprocess.run([*VIDIMIT, "record", "--env", "vidimit/Flapper-v0", "--episodes", str(n), "--seed", "0",
                            "--max-steps", "1000", "--out", str(rec), "--force", "--quiet"], env=ENV,
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(r.stderr)
    return rec


def subset(work: Path, rec: Path, n: int) -> Path:
    """A folder with symlinks to the first n recordings (learn reads the videos directly inside a folder)."""
    d = work / f"videos{n}"
    d.mkdir(parents=True, exist_ok=True)
    for v in sorted(rec.glob("*.mp4"))[:n]:
        link = d / v.name
        if not link.exists():
            link.symlink_to(v)
    return d


def _wall_line(stdout: str) -> tuple[float, int]:
    m = re.search(r"^wall ([\d.]+) s: (\d+) frames/s", stdout, re.M)
    frames = re.search(r"^all\s+(\d+)", stdout, re.M)
    if not m or not frames:
        raise SystemExit(f"no wall line in:\n{stdout}")
    return float(m.group(1)), int(frames.group(1))


def part_detect(work: Path, repeats: int, with_ray: bool) -> dict:
    rec = ensure_recordings(work, 20)
    videos = subset(work, rec, 20)
    engines = {"workers1": ["--workers", "1"], "workers2": ["--workers", "2"]}
    if with_ray:
        engines["ray_auto"] = ["--ray", "auto"]
    import numpy as np

    best: dict[str, dict] = {}
    walls: dict[str, list[float]] = {name: [] for name in engines}
    for rep in range(repeats):
        for name, flags in engines.items():
            out = work / f"tracks-{name}"
            r = run_measured([*VIDIMIT, "detect", videos, "--out", out, "--force", "--quiet", *flags],
                             work / f"detect-{name}.log")
            wall, frames = _wall_line(r["stdout"])
            row = {"detect_wall_s": wall, "frames": frames, "frames_per_s": frames / wall,
                   "command_wall_s": r["wall_s"], "repeat": rep}
            print(f"  {name}: {frames} frames in {wall:.2f} s = {frames / wall:.0f} frames/s "
                  f"(command {r['wall_s']:.1f} s)", flush=True)
            walls[name].append(wall)
            if name not in best or wall < best[name]["detect_wall_s"]:
                best[name] = row
    res = {"videos": 20, "repeats": repeats, "load_before": os.getloadavg(), **best, "walls_s": walls}
    base = best["workers1"]["frames_per_s"]
    med = {name: float(np.median(w)) for name, w in walls.items()}
    res["median_wall_s"] = med
    for name in engines:
        if name != "workers1":
            res[f"ratio_{name}"] = best[name]["frames_per_s"] / base
            res[f"median_ratio_{name}"] = med["workers1"] / med[name]
    # the same tracks whatever the engine
    ref = sorted((work / "tracks-workers1").glob("*.npz"))
    res["tracks_identical"] = all(
        np.array_equal(np.load(p)["pos_px"], np.load(work / f"tracks-{name}" / p.name)["pos_px"], equal_nan=True)
        for name in engines for p in ref)
    return res


def _stage_seconds(run: Path) -> dict[str, float]:
    sums: dict[str, float] = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        m = row.get("metric", "")
        if m.endswith("/seconds"):
            sums[m] = sums.get(m, 0.0) + float(row["value"])
    return sums


def part_learn(work: Path, sizes: list[int]) -> dict:
    rec = ensure_recordings(work, max(sizes))
    rows = {}
    for n in sizes:
        videos = subset(work, rec, n)
        run = work / f"run{n}"
        r = run_measured([*VIDIMIT, "learn", videos, "--out", run, "--force-new", "--quiet", *LEARN_SETTINGS],
                         work / f"learn{n}.log")
        summary = json.loads((run / "summary.json").read_text())
        stages = _stage_seconds(run)
        rows[str(n)] = {"wall_s": r["wall_s"], "peak_tree_rss_mb": r["peak_tree_rss_mb"],
                        "peak_tree_anon_mb": r["peak_tree_anon_mb"],
                        "maxrss_largest_process_mb": r["maxrss_children_mb"], "stage_seconds": stages,
                        "frames_in_store_mb": sum(p.stat().st_size for p in (run / "frames").glob("*.u8")) / 2**20,
                        "env_steps": summary.get("env_steps"), "cycles": summary.get("cycles")}
        print(f"  {n} videos: wall {r['wall_s']:.0f} s, peak RSS (process tree) {r['peak_tree_rss_mb']:.0f} MB "
              f"(anonymous {r['peak_tree_anon_mb']:.0f} MB), largest process {r['maxrss_children_mb']:.0f} MB; stages: "
              + ", ".join(f"{k.split('/')[0]} {v:.1f} s" for k, v in sorted(stages.items())), flush=True)
    return {"settings": " ".join(LEARN_SETTINGS), "sizes": rows, "load_before": os.getloadavg()}


def part_hour(work: Path) -> dict:
    import numpy as np  # noqa: F401  (the import vidimit.video needs anyway)

    from vidimit.video import VideoWriter, open_video

    rec = ensure_recordings(work, 108)
    hour = work / "hour.mp4"
    if not hour.exists():
        tmp = work / "hour.tmp.mp4"
        with VideoWriter(tmp, 30.0, (288, 512)) as w:
            n = 0
            for v in sorted(rec.glob("*.mp4"))[:108]:
                for f in open_video(v):
                    if n < 108_000:
                        w.write(f)
                        n += 1
        tmp.rename(hour)
    r = run_measured([*VIDIMIT, "detect", hour, "--out", work / "hour.npz", "--quiet"], work / "hour.log")
    frames = re.search(r"^hour\.mp4\s+(\d+)\s+\S+\s+(\d+)", r["stdout"], re.M)
    res = {"frames": int(frames.group(1)) if frames else None, "wall_s": r["wall_s"],
           "frames_per_s": int(frames.group(2)) if frames else None, "peak_tree_rss_mb": r["peak_tree_rss_mb"],
           "peak_tree_anon_mb": r["peak_tree_anon_mb"],
           "maxrss_mb": r["maxrss_children_mb"]}
    print(f"  1 h video: {res['frames']} frames, {res['frames_per_s']} frames/s, peak RSS {r['peak_tree_rss_mb']:.0f} "
          f"MB (ru_maxrss {r['maxrss_children_mb']:.0f} MB)", flush=True)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", default="all", choices=("detect", "learn", "hour", "all"))
    ap.add_argument("--work", default="/tmp/vidimit-bench-scale", help="recordings and runs (kept for reuse)")
    ap.add_argument("--repeats", type=int, default=2, help="detect: interleaved repeats, the best of each counts")
    ap.add_argument("--sizes", default="10,30,100", help="learn: numbers of videos")
    ap.add_argument("--no-ray", action="store_true", help="detect: skip --ray auto")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    out_path = ROOT / "bench" / "results" / "scale.json"
    results = json.loads(out_path.read_text()) if out_path.is_file() else {}
    parts = ["detect", "learn", "hour"] if args.part == "all" else [args.part]
    for part in parts:
        print(f"== {part} ==", flush=True)
        if part == "detect":
            res = part_detect(work, args.repeats, not args.no_ray)
            print(f"detect, 20 videos: 1 worker {res['workers1']['frames_per_s']:.0f} frames/s, 2 workers "
                  f"{res['workers2']['frames_per_s']:.0f} (ratio {res['ratio_workers2']:.2f})"
                  + (f", --ray auto {res['ray_auto']['frames_per_s']:.0f} (ratio {res['ratio_ray_auto']:.2f})"
                     if "ray_auto" in res else "") + f"; tracks identical: {res['tracks_identical']}")
            print("  median of the repeats: " + ", ".join(f"{k[len('median_ratio_'):]} {v:.2f}x 1 worker"
                                                        for k, v in res.items() if k.startswith("median_ratio_"))
                  + " (wall s: " + "; ".join(f"{k} {' '.join(f'{w:.1f}' for w in ws)}"
                                             for k, ws in res["walls_s"].items()) + ")")
        elif part == "learn":
            res = part_learn(work, [int(s) for s in args.sizes.split(",")])
        else:
            res = part_hour(work)
        results[part] = {**res, **stamp(), "cores": len(os.sched_getaffinity(0)),
                         "command": "bench/bench_scale.py " + " ".join(sys.argv[1:])}
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(json.dumps(results, indent=2, default=float) + "\n")
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
