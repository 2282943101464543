"""Benchmark (issue 10): which cheap signal ranks refine's candidates as a long evaluation does.

    .venv/bin/python bench/bench_signals.py CANDS [CANDS ...] [--extra NAME=POLICY.pt ...] [--truth-episodes 200]
        [--truth-seed 2000] [--episodes 20] [--noise 0.003,0.01] [--probes 200] [--probe-stride 50]
        [--kicks 0,1,2] [--probe-horizon 100] [--json bench/results/signals.json]

CANDS: a folder of one run's candidates, round0.pt (the clone), round1.pt, ... (bench_refine_candidates.py --save).
On Flapper refine's 20 greedy selection episodes cannot rank its candidates (rank correlation with 50 evaluation
episodes -0.3 to -1.0, sessions 15-17): the candidates crash in 4-12% of their episodes, and an episode that
reaches the time limit says nothing about how close the policy came to failing. Two denser signals, each on
every candidate of a run, on the same seeds / states:
- noisy episodes: greedy play with probability `noise` per step of a random other action (the rng per episode the
  same for every candidate): the noise pushes every policy into states it must recover from, so crashes become
  common enough to count, and a policy with more margin survives longer.
- probes: states of the clone's own greedy play (an env copy every `probe-stride` steps, on seeds of their own);
  from each, `kick` uniformly random actions (the same for every candidate), then the candidate plays greedily for
  `probe-horizon` steps; the signal is the fraction that survive (no termination). Each probe costs ~100 steps
  against an episode's ~1000, so one budget buys ten times as many trials.
Truth: `--truth-episodes` greedy episodes from `--truth-seed` (vidimit.evaluate, the env's return; the bench may
read it, refine may not). It prints per run each candidate's figures and, per signal, the rank correlation with
the truth over the run's candidates, and the same pooled over all runs (each run's figures centred on its clone).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

import vidimit  # noqa: F401  (headless SDL before pygame)
from vidimit.evaluate import evaluate
from vidimit.explorer import make_env
from vidimit.frames import FrameStacker
from vidimit.policy import TrainedPolicy, load_policy
from vidimit.refine import play_episode, render_frame, stack_at
from vidimit.runs import atomic_write_json

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stamp import stamp
from bench_refine_candidates import ranks

NOISY_SEED = 700_000  # disjoint from evaluation (< 100,000) and refine's blocks (100,000 + 1,000 per seed)
PROBE_SEED = 800_000


def rank_corr(a: list[float], b: list[float]) -> float:
    if len(a) < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(np.corrcoef(ranks(a), ranks(b))[0, 1])


def noisy_lengths(policy: TrainedPolicy, env: Any, episodes: int, noise: float, limit: int) -> list[int]:
    out = []
    for i in range(episodes):
        rng = np.random.default_rng([NOISY_SEED + i, int(noise * 1e6)])
        e = play_episode(policy, env, NOISY_SEED + i, limit, noise, rng, keep_frames=False)
        out.append(int(e.length))
    return out


def probe_states(clone: TrainedPolicy, env: Any, n: int, stride: int, limit: int) -> list[tuple[Any, np.ndarray]]:
    """(env copy, the policy's input stack there) at every `stride`-th step of the clone's greedy play."""
    out: list[tuple[Any, np.ndarray]] = []
    i = 0
    while len(out) < n and i < 10 * n:
        e = play_episode(clone, env, PROBE_SEED + i, limit, snapshot_every=stride, snapshot_keep=limit // stride + 1)
        for t, snap in e.snapshots:
            if t >= stride and len(out) < n:
                out.append((snap, stack_at(e.frames80, t)))
        i += 1
    return out


def probe(policy: TrainedPolicy, snap: Any, stack: np.ndarray, kick: np.ndarray, horizon: int) -> bool:
    """From the copy: the `kick` actions, then `horizon` greedy steps -> it did not end in the env's termination."""
    env = copy.deepcopy(snap)
    stacker = FrameStacker.from_stack(stack)
    st = stack
    for k in range(len(kick) + horizon):
        a = int(kick[k]) if k < len(kick) else int(policy.act_batch(st[None])[0])
        _, _r, term, trunc, _info = env.step(a)  # the env's reward and info are never used
        if term:
            return False
        if trunc:
            return True
        st = stacker.push(render_frame(env))
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cands", nargs="+", help="folders with round0.pt, round1.pt, ... (one run's candidates)")
    ap.add_argument("--extra", nargs="*", default=[], help="NAME=POLICY.pt: more policies, with the first folder's")
    ap.add_argument("--truth-episodes", type=int, default=200)
    ap.add_argument("--truth-seed", type=int, default=2000)
    ap.add_argument("--episodes", type=int, default=20, help="noisy episodes per candidate and noise level")
    ap.add_argument("--noise", default="0.003,0.01")
    ap.add_argument("--probes", type=int, default=200)
    ap.add_argument("--probe-stride", type=int, default=50)
    ap.add_argument("--kicks", default="0,1,2")
    ap.add_argument("--probe-horizon", type=int, default=100)
    ap.add_argument("--json", default="bench/results/signals.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    noises = [float(x) for x in args.noise.split(",") if x]
    kicks = [int(x) for x in args.kicks.split(",") if x]
    out: dict[str, Any] = {**stamp(), "command": "python bench/bench_signals.py " + " ".join(sys.argv[1:]),
                           "runs": {}}
    pooled: dict[str, list[tuple[float, float]]] = {}
    for ci, folder_s in enumerate(args.cands):
        folder = Path(folder_s)
        paths = sorted(folder.glob("round*.pt"), key=lambda p: int(p.stem[5:]))
        names = [p.stem for p in paths]
        if ci == 0:
            for kv in args.extra:
                name, _, path = kv.partition("=")
                names.append(name)
                paths.append(Path(path))
        pols = [load_policy(p) for p in paths]
        meta = pols[0][1]
        env = make_env(meta["env_id"], meta.get("env_kwargs") or {})
        limit = int(getattr(env.spec, "max_episode_steps", None) or 1000)
        t0 = time.perf_counter()
        states = probe_states(pols[0][0], env, args.probes, args.probe_stride, limit)
        krng = np.random.default_rng(12345)
        n_act = int(pols[0][0].n_actions)
        kick_seqs = {k: [krng.integers(0, n_act, size=k) for _ in states] for k in kicks}
        rows = []
        for name, (pol, _m) in zip(names, pols, strict=True):
            ev = evaluate(pol, meta["env_id"], meta.get("env_kwargs") or {}, episodes=args.truth_episodes,
                          seed=args.truth_seed, progress=False)
            row: dict[str, Any] = {"policy": name, "truth_mean_return": float(ev.mean_return),
                                   "truth_terminated": int((~ev.truncated).sum()),
                                   "truth_returns": [float(x) for x in ev.returns]}
            for nz in noises:
                ls = noisy_lengths(pol, env, args.episodes, nz, limit)
                row[f"noisy{nz}_mean_length"] = float(np.mean(ls))
                row[f"noisy{nz}_lengths"] = ls
            for k in kicks:
                surv = [probe(pol, s, st, kick_seqs[k][j], args.probe_horizon) for j, (s, st) in enumerate(states)]
                row[f"probe_k{k}_survived"] = float(np.mean(surv))
                row[f"probe_k{k}_outcomes"] = [bool(x) for x in surv]
            rows.append(row)
            print(f"{folder.name} {name}: truth {row['truth_mean_return']:.2f} ({row['truth_terminated']}) "
                  + " ".join(f"noisy{nz} {row[f'noisy{nz}_mean_length']:.1f}" for nz in noises) + " "
                  + " ".join(f"k{k} {row[f'probe_k{k}_survived']:.3f}" for k in kicks), flush=True)
        signals = [f"noisy{nz}_mean_length" for nz in noises] + [f"probe_k{k}_survived" for k in kicks]
        cand_rows = [r for r in rows if r["policy"].startswith("round")]
        truth = [r["truth_mean_return"] for r in cand_rows]
        corr = {s: rank_corr([r[s] for r in cand_rows], truth) for s in signals}
        for s in signals:
            pooled.setdefault(s, []).extend((r[s] - cand_rows[0][s], r["truth_mean_return"] - truth[0])
                                            for r in cand_rows[1:])
        out["runs"][str(folder)] = {"env": meta["env_id"], "probes": len(states), "rank_correlation": corr,
                                    "seconds": time.perf_counter() - t0, "rows": rows}
        print(f"{folder}: rank correlation with the truth over {len(cand_rows)} candidates: "
              + ", ".join(f"{s} {v:+.2f}" for s, v in corr.items()), flush=True)
        out["pooled_rank_correlation"] = {s: rank_corr([a for a, _ in v], [b for _, b in v])
                                          for s, v in pooled.items()}
        atomic_write_json(args.json, out)
    print("pooled over the runs (each candidate minus its clone): "
          + ", ".join(f"{s} {v:+.2f}" for s, v in out["pooled_rank_correlation"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
