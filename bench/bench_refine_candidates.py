"""Benchmark (issue 10): how well refine's own selection judges its candidates, against a long evaluation.

    .venv/bin/python bench/bench_refine_candidates.py RUN [RUN ...] [--episodes 50] [--eval-seed 1000]
        [--scratch runs/bench-candidates] [--set refine__K=V ...] [--json bench/results/refine_candidates.json]

Refine scores every candidate (the clone, then one per round) on 20 selection episodes and keeps one; the
evaluation then sees only the kept policy. This bench sees them all: per finished `vidimit learn` run it copies
the run to SCRATCH, restarts refine there from the run's own clone (`vidimit learn --resume` of a copy without
refine.json: the same seeds, so without --set the same candidates and a bit-identical policy.pt, which it checks),
keeps every candidate (vidimit.refine.RefineResult.candidates) and plays each on the same `--episodes`
evaluation episodes. It prints, per run, each candidate's selection mean length and paired z against the clone
(what refine decided on) beside its evaluation return and paired z (what a user gets), and the rank correlation of
the two: near 0 means that refine's 20 episodes cannot tell its candidates apart.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
import vidimit.refine as refine_mod
from vidimit.cli import main as cli_main
from vidimit.errors import InputError
from vidimit.evaluate import evaluate
from vidimit.explorer import make_env
from vidimit.learn import apply_settings, config_from_dict, config_to_dict
from vidimit.policy import average_policies, load_policy, save_policy
from vidimit.refine import paired_z, score_policy, selection_seeds
from vidimit.runs import atomic_write_json

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stamp import stamp


def rerun_refine(run: Path, scratch: Path, sets: list[str]) -> tuple[Any, tuple[Any, Any, Any]]:
    """Refine re-run from `run`'s clone in a copy at `scratch`; returns its RefineResult (every candidate) and the
    expert samples it was given (frames, actions, valid)."""
    if scratch.exists():
        shutil.rmtree(scratch)
    shutil.copytree(run, scratch)
    for name in ("refine.json", "summary.json"):
        (scratch / name).unlink(missing_ok=True)
    for rrd in scratch.glob("*.rrd"):
        rrd.unlink()
    if not (scratch / "policy_bc.pt").is_file():  # a run learned with --refine-steps 0: policy.pt is its clone
        shutil.copy(scratch / "policy.pt", scratch / "policy_bc.pt")
    shutil.copy(scratch / "policy_bc.pt", scratch / "policy.pt")
    raw = json.loads((scratch / "config.json").read_text())
    for kv in sets:
        if not kv.startswith("refine__"):
            raise SystemExit(f"--set {kv}: only refine__ settings can change (the clone is the run's own)")
    try:
        cfg = apply_settings(config_from_dict(raw), sets)  # learn's own --set: the same parsing and field checks
    except InputError as e:
        raise SystemExit(f"bench_refine_candidates: {e}") from None
    atomic_write_json(scratch / "config.json", {"videos": raw["videos"], **config_to_dict(cfg)})
    kept: dict[str, Any] = {}
    original = refine_mod.refine_policy

    def keeping(*a: Any, **k: Any) -> Any:  # learn imports refine_policy at call time: this one is used
        kept["result"] = original(*a, **k)
        kept["expert"] = (a[2], a[3], a[4])  # the expert samples (for --average's bias calibration)
        return kept["result"]

    refine_mod.refine_policy = keeping
    try:
        rc = cli_main(["learn", "--resume", str(scratch), "--workers", "1", "--quiet"])
    finally:
        refine_mod.refine_policy = original
    if rc not in (0, None) or "result" not in kept:
        raise SystemExit(f"{run}: the refine re-run failed (exit {rc})")
    return kept["result"], kept["expert"]


def same_weights(a: Any, b: Any) -> bool:
    sa, sb = a.model.state_dict(), b.model.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa) and np.array_equal(a.bias, b.bias)


def ranks(x: list[float]) -> np.ndarray:
    """Ranks with ties averaged (Spearman's): equal figures do not make a correlation."""
    x = np.asarray(x, float)
    r = np.empty(len(x))
    r[np.argsort(x, kind="stable")] = np.arange(len(x), dtype=float)
    for v in np.unique(x):
        r[x == v] = r[x == v].mean()
    return r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="finished `vidimit learn` runs (with policy_bc.pt and refine.json)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--scratch", default="runs/bench-candidates")
    ap.add_argument("--set", dest="sets", nargs="*", default=[], help="refine__K=V for the re-run (as learn's --set)")
    ap.add_argument("--eval-rounds", default="all",
                    help="rounds to evaluate, e.g. 4,8,12 (the clone, the kept one and the last are always evaluated)")
    ap.add_argument("--average", action="store_true",
                    help="also evaluate weight averages of the candidates (vidimit.policy.average_policies, the "
                         "bias calibrated on the expert samples): of all of them, of the rounds, of the kept and later")
    ap.add_argument("--save", default=None,
                    help="also write every candidate to SAVE/<i>-<run>/round<r>.pt (for bench/bench_signals.py)")
    ap.add_argument("--json", default="bench/results/refine_candidates.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out: dict[str, Any] = {**stamp(), "episodes": args.episodes, "eval_seed": args.eval_seed, "set": args.sets,
                           "command": "python bench/bench_refine_candidates.py " + " ".join(sys.argv[1:]), "runs": {}}
    for i, run_s in enumerate(args.runs):
        run = Path(run_s)
        cfg = json.loads((run / "config.json").read_text())
        scratch = Path(args.scratch) / f"{i}-{run.name}"
        res, expert = rerun_refine(run, scratch, args.sets)
        run_cfg = config_from_dict(json.loads((scratch / "config.json").read_text()))
        original, _ = load_policy(run / "policy.pt")
        reproduced = same_weights(res.policy, original)
        if args.save:
            meta = {"env_id": cfg["env_id"], "env_kwargs": cfg.get("env_kwargs") or {}}
            (Path(args.save) / f"{i}-{run.name}").mkdir(parents=True, exist_ok=True)
            for cand, r in zip(res.candidates, res.rounds, strict=True):
                save_policy(Path(args.save) / f"{i}-{run.name}" / f"round{int(r['round'])}.pt", cand,
                            {**meta, "refine_round": int(r["round"]), "selection_lengths": list(r["lengths"])})
        rows = []
        clone_sel = res.rounds[0]["lengths"]
        last = len(res.rounds) - 1
        wanted = (set(range(last + 1)) if args.eval_rounds == "all"
                  else {int(x) for x in args.eval_rounds.split(",")} | {0, int(res.best_round), last})
        for cand, r in zip(res.candidates, res.rounds, strict=True):
            row = {"round": int(r["round"]), "selection_mean_length": float(r["mean_length"]),
                   "selection_lengths": list(r["lengths"]), "selection_terminated": int(r["terminated"]),
                   "selection_z": None if not rows else paired_z(r["lengths"], clone_sel),
                   "play_mean_length": r.get("play_mean_length"), "branch_labels": r.get("branch_labels"),
                   "marks": r.get("marks"), "branch_marks": r.get("branch_marks")}
            if row["round"] in wanted:
                ev = evaluate(cand, cfg["env_id"], {}, episodes=args.episodes, seed=args.eval_seed, progress=False)
                row.update({"eval_mean_return": float(ev.mean_return), "eval_terminated": int((~ev.truncated).sum()),
                            "eval_returns": [float(x) for x in ev.returns]})
            rows.append(row)
        if args.average:
            groups = {"mean of all": list(range(last + 1)), "mean of the rounds": list(range(1, last + 1)),
                      "mean of the kept and later": list(range(int(res.best_round), last + 1))}
            seen: list[list[int]] = []
            env = make_env(cfg["env_id"], cfg.get("env_kwargs") or {})
            sel_seeds = selection_seeds(run_cfg.refine, run_cfg.seed)
            for name, idx in groups.items():
                if len(idx) < 2 or idx in seen:  # (the kept one is the clone: "all" again)
                    continue
                seen.append(idx)
                avg = average_policies([res.candidates[j] for j in idx], *expert)
                sc = score_policy(avg, env, sel_seeds, res.episode_limit)
                ev = evaluate(avg, cfg["env_id"], {}, episodes=args.episodes, seed=args.eval_seed, progress=False)
                rows.append({"round": name, "members": idx, "selection_mean_length": sc.mean_length,
                             "selection_lengths": list(sc.lengths), "selection_terminated": sc.terminated,
                             "selection_z": paired_z(sc.lengths, clone_sel),
                             "eval_mean_return": float(ev.mean_return), "eval_terminated": int((~ev.truncated).sum()),
                             "eval_returns": [float(x) for x in ev.returns]})
        for r in rows[1:]:
            if "eval_returns" in r:
                r["eval_z"] = paired_z(r["eval_returns"], rows[0]["eval_returns"])
        done = [r for r in rows if "eval_returns" in r and isinstance(r["round"], int)]
        sel = [r["selection_mean_length"] for r in done]
        evs = [r["eval_mean_return"] for r in done]
        rho = float(np.corrcoef(ranks(sel), ranks(evs))[0, 1]) if len(done) > 2 else float("nan")
        best_eval = done[int(np.argmax(evs))]["round"]
        kept_eval = next(r["eval_mean_return"] for r in done if r["round"] == res.best_round)
        out["runs"][str(run)] = {"env": cfg["env_id"], "seed": cfg["seed"], "kept_round": int(res.best_round),
                                 "reproduced_policy": reproduced if not args.sets else None,
                                 "selection_eval_rank_correlation": rho, "best_eval_round": best_eval,
                                 "confirmation": res.confirmation, "final": res.final,
                                 "refine_env_steps": int(res.env_steps), "refine_budget": int(res.budget),
                                 "refine_seconds": float(res.seconds),
                                 "lives_band": None if res.band is None else [res.band.top, res.band.bottom,
                                                                               res.band.marks],
                                 "candidates": rows}
        print(f"\n{run} ({cfg['env_id']}, seed {cfg['seed']}): kept round {res.best_round}"
              + ("" if args.sets else f", policy.pt reproduced bit for bit: {'yes' if reproduced else 'NO'}"))
        print(f"| round | selection mean length (terminated / {len(clone_sel)}) | selection z vs clone | "
              f"evaluation return, {args.episodes} episodes (terminated) | evaluation z vs clone |")
        print("|---|---|---|---|---|")
        for r in rows:
            b = "**" if r["round"] == res.best_round else ""
            zs = "-" if r["selection_z"] is None else f"{r['selection_z']:+.2f}"
            ze = f"{r['eval_z']:+.2f}" if "eval_z" in r else "-"
            ev_s = f"{b}{r['eval_mean_return']:.2f}{b} ({r['eval_terminated']})" if "eval_returns" in r else "-"
            print(f"| {b}{r['round']}{b} | {r['selection_mean_length']:.1f} ({r['selection_terminated']}) | {zs} | "
                  f"{ev_s} | {ze} |")
        if res.final is not None:
            f = res.final
            print(f"the last candidate (round {f['round']}) against the kept round {f['kept_before']}: z "
                  f"{f['z']:+.2f}: " + ("promoted" if f["promoted"] else "not promoted"))
        if res.confirmation is not None:
            c = res.confirmation
            print(f"confirmation on {c['episodes']} fresh episodes: round {c['runner_up']} "
                  f"{c['runner_up_mean_length']:.1f} against the kept round {c['kept_before']}'s "
                  f"{c['kept_mean_length']:.1f}, z {c['z']:+.2f}: "
                  + ("promoted" if c["promoted"] else "not promoted"))
            if "clone" in c:
                k = c["clone"]
                print(f"  the clone on the same episodes: {k['mean_length']:.1f} against round {k['against']}, z "
                      f"{k['z']:+.2f}: " + ("the clone is kept" if k["promoted"] else f"round {k['against']} is kept"))
        print(f"rank correlation, selection against evaluation: {rho:+.2f}; best on the evaluation: round "
              f"{best_eval} ({max(evs):.2f}), kept: round {res.best_round} ({kept_eval:.2f})", flush=True)
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
