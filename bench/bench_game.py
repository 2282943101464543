"""Benchmark: the whole pipeline on a built-in game's shipped recordings, scored against the truth it never saw.

    .venv/bin/python bench/bench_game.py --videos recordings/catcher --env vidimit/Catcher-v0 --seeds 0,1,2
                                         [--episodes 20] [--eval-seed 1000] [--detector SPEC] [--steps N]
                                         [--preset default] [--json bench/results/game_catcher.json]
                                         [--set policy__frame_mean=True policy__noise_floor=3]

For each training seed: `vidimit learn VIDEOS --env ENV --seed S --rerun off` (the real CLI), then
- detection: the run's tracks/ against truth/ pos_px: frames found, and found within 2 px (issue 11: >= 99%);
- inference: the inferred actions against truth/ actions, overall and per true action (issue 11: >= 99%);
- play: `vidimit.evaluate` of the run's policy (refined), of its clone before refine (`policy_bc.pt`; issue 10:
  refined >= clone), of BC from the TRUE actions (vidimit.baselines, same network, same training seed), and of
  the scripted expert, all on the same `--episodes` seeds; the ratios vidimit / expert (issue 11: >= 0.8) and
  vidimit / BC (>= 1.0) are taken inside one seed's run.
Prints one table row per seed and the means; --json writes everything.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def detection_and_agreement(run: Path, videos: Path) -> dict:
    """Detection within 2 px (of the point phi follows) and inferred-action agreement over every video of the run,
    against truth/."""
    found = near = frames = 0
    eq = steps = 0
    per_action: dict[int, list[int]] = {}
    from vidimit.detectors import load_track
    from vidimit.phi import anchor_positions

    # the position phi follows: a sprite blitted by its rotated surface's corner is tracked by that corner (the
    # run's resolved phi anchor), which is what such a game's truth records, not the sprite's centre
    cfg = json.loads((run / "config.json").read_text()) if (run / "config.json").is_file() else {}
    anchor = cfg.get("phi", {}).get("anchor", "centre")
    for truth_file in sorted((videos / "truth").glob("*.npz")):
        truth = np.load(truth_file)
        tr = run / "tracks" / truth_file.name
        if tr.is_file():
            t = load_track(tr)
            ok = t.found
            err = np.linalg.norm(anchor_positions(t, anchor) - truth["pos_px"], axis=1)
            found, near, frames = found + int(ok.sum()), near + int((ok & (err <= 2.0)).sum()), frames + len(ok)
        inf = run / "inferred" / truth_file.name
        if inf.is_file():
            a, ta = np.load(inf)["actions"], truth["actions"]
            eq, steps = eq + int((a == ta).sum()), steps + len(ta)
            for c in np.unique(ta):
                row = per_action.setdefault(int(c), [0, 0])
                row[0] += int((a[ta == c] == c).sum())
                row[1] += int((ta == c).sum())
    return {"frames": frames, "found": found / max(frames, 1), "within_2px": near / max(frames, 1),
            "agreement": eq / max(steps, 1), "steps": steps,
            "per_action_recall": {k: v[0] / max(v[1], 1) for k, v in sorted(per_action.items())}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default=str(ROOT / "recordings" / "catcher"))
    ap.add_argument("--env", default="vidimit/Catcher-v0")
    ap.add_argument("--seeds", default="0", help="training seeds, comma-separated")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--detector", default=None)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--set", nargs="*", default=[], metavar="K=V",
                    help="passed to learn --set; the policy__ ones also configure BC from the true actions")
    ap.add_argument("--out", default=str(ROOT / "runs"), help="run folders go to OUT/bench-game-<env>-s<seed>")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from vidimit.baselines import bc_from_true_actions, evaluate_expert, load_frames80
    from vidimit.envs import make_env, resolve_env_id
    from vidimit.evaluate import evaluate
    from vidimit.video import list_videos

    env_id = resolve_env_id(args.env)
    env = make_env(env_id)
    n_actions = int(env.action_space.n)
    env.close()
    videos = Path(args.videos)
    expert = evaluate_expert(env_id, {}, episodes=args.episodes, seed=args.eval_seed, progress=False)
    print(f"expert: {expert.mean_return:.2f} +- {expert.std_return:.2f} over {args.episodes} episodes "
          f"(seeds {args.eval_seed}..)", flush=True)
    frames80 = [load_frames80(v) for v in list_videos([str(videos)])]
    from vidimit.policy import PolicyConfig
    from vidimit.runs import parse_kv

    bc_cfg = PolicyConfig(**{k[len("policy__"):]: v for k, v in parse_kv(args.set).items() if k.startswith("policy__")})
    name = env_id.split("/")[-1].split(":")[-1].split("-")[0].lower()
    rows = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        run = Path(args.out) / f"bench-game-{name}-s{seed}"
        cmd = [sys.executable, "-m", "vidimit.cli", "learn", str(videos), "--env", env_id, "--out", str(run),
               "--seed", str(seed), "--preset", args.preset, "--rerun", "off", "--force-new"]
        if args.detector:
            cmd += ["--detector", args.detector]
        if args.steps:
            cmd += ["--steps", str(args.steps)]
        if args.set:
            cmd += ["--set", *args.set]
        print("$", " ".join(cmd[2:]), flush=True)
        t0 = time.perf_counter()
        r = subprocess.run(cmd)
        wall = time.perf_counter() - t0
        row: dict = {"seed": seed, "learn_seconds": round(wall, 1), "learn_rc": r.returncode}
        row.update(detection_and_agreement(run, videos))
        if r.returncode == 0:
            s = json.loads((run / "summary.json").read_text())
            row["env_steps"] = s["env_steps"]
            row["summary"] = s
            res = evaluate(str(run), env_id, {}, episodes=args.episodes, seed=args.eval_seed, progress=False)
            row["vidimit_return"] = res.mean_return
            row["vidimit_std"] = res.std_return
            row["vidimit_returns"] = [float(x) for x in res.returns]  # per episode: any first-N figure, paired z
            row["refine_best_round"] = s.get("refine_best_round")
            if (run / "policy_bc.pt").is_file():  # the clone before refine, on the same episodes (issue 10)
                res_c = evaluate(str(run / "policy_bc.pt"), env_id, {}, episodes=args.episodes, seed=args.eval_seed,
                                 progress=False)
                row["clone_return"] = res_c.mean_return
                row["clone_std"] = res_c.std_return
                row["clone_returns"] = [float(x) for x in res_c.returns]
        t1 = time.perf_counter()
        bc = bc_from_true_actions([videos], n_actions, cfg=bc_cfg, seed=seed, frames80=frames80, env_id=env_id)
        res_bc = evaluate(bc, env_id, {}, episodes=args.episodes, seed=args.eval_seed, progress=False)
        row["bc_true_return"] = res_bc.mean_return
        row["bc_true_std"] = res_bc.std_return
        row["bc_true_returns"] = [float(x) for x in res_bc.returns]
        row["bc_seconds"] = round(time.perf_counter() - t1, 1)
        if "vidimit_return" in row:
            row["vs_expert"] = row["vidimit_return"] / expert.mean_return
            row["vs_bc_true"] = row["vidimit_return"] / res_bc.mean_return if res_bc.mean_return else float("nan")
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "summary"}), flush=True)

    print(f"\n== bench_game: {env_id} from {videos}, {args.episodes} episodes from seed {args.eval_seed} ==")
    print(f"expert {expert.mean_return:.2f}")
    print(f"{'seed':>4} {'found':>7} {'<=2px':>7} {'agree':>7} {'clone':>8} {'vidimit':>8} {'BC-true':>8} "
          f"{'/expert':>8} {'/BC':>6} {'env steps':>9} {'learn s':>8}")
    for r in rows:
        print(f"{r['seed']:>4} {100 * r['found']:>6.2f}% {100 * r['within_2px']:>6.2f}% {100 * r['agreement']:>6.2f}% "
              f"{r.get('clone_return', float('nan')):>8.2f} "
              f"{r.get('vidimit_return', float('nan')):>8.2f} {r['bc_true_return']:>8.2f} "
              f"{r.get('vs_expert', float('nan')):>8.3f} {r.get('vs_bc_true', float('nan')):>6.3f} "
              f"{r.get('env_steps', 0):>9} {r['learn_seconds']:>8.0f}")
    ok = [r for r in rows if "vidimit_return" in r]
    if len(ok) > 1:
        print(f"mean over {len(ok)} seeds: vidimit {np.mean([r['vidimit_return'] for r in ok]):.2f}, BC-true "
              f"{np.mean([r['bc_true_return'] for r in ok]):.2f}, /expert {np.mean([r['vs_expert'] for r in ok]):.3f}"
              f", /BC {np.mean([r['vs_bc_true'] for r in ok]):.3f}, clone "
              f"{np.mean([r.get('clone_return', np.nan) for r in ok]):.2f}")
    if args.json:
        from vidimit.runs import atomic_write_json

        atomic_write_json(args.json, {"env_id": env_id, "videos": str(videos), "episodes": args.episodes,
                                      "eval_seed": args.eval_seed, "expert": expert.to_dict(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
