"""`vidimit learn` with refine through the CLI (issue 10), on two short recorded videos and the tiny preset: the clone
and the refined policy, the refine curve in metrics.jsonl, the plot and the .rrd; the env's reward replaced by NaN
changes nothing (bit-identical); the confirmation on fresh seeds is played, said and kept; Ctrl-C during refine
leaves a playable policy.pt and --resume finishes it exactly as an uninterrupted run; a run made before refine
existed resumes without it; bad flags."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from _cli import ENV, interrupt_cli, one_line_exit_2, record
from _cli import cli as run_cli
from _refine_rule import kept_round

TESTS = Path(__file__).resolve().parent
NAN_ENV = {**ENV, "PYTHONPATH": os.pathsep.join([str(TESTS), ENV.get("PYTHONPATH", "")])}


def cli(*args: str, timeout: float = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    return run_cli(*args, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "flapper"
    record(out, "vidimit/Flapper-v0", episodes=2, seed=3, max_steps=300)
    return out


@pytest.fixture(scope="module")
def run(rec, tmp_path_factory) -> Path:
    """One uninterrupted tiny learn, refine included (the tiny preset's own refine settings), in one process."""
    run_dir = tmp_path_factory.mktemp("runs") / "tiny"
    r = cli("learn", str(rec), "--preset", "tiny", "--out", str(run_dir), "--seed", "0", "--quiet", "--workers", "1")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "refine" in r.stdout  # the summary table has a refine row
    # refine's outcome is said once: the final check's line carries "the clone is kept" when nothing beat it
    assert r.stderr.count("policy.pt is the clone") <= 1, r.stderr[-3000:]
    (run_dir.parent / "tiny.stderr").write_text(r.stderr)  # beside the run, not in it
    (run_dir.parent / "tiny.stdout").write_text(r.stdout)
    return run_dir


def _weights(path: Path) -> dict[str, np.ndarray]:
    import torch

    ck = torch.load(path, map_location="cpu", weights_only=True)
    return {**{k: v.numpy() for k, v in ck["state_dict"].items()}, "bias": np.asarray(ck["bias"])}


def _same(a: Path, b: Path) -> bool:
    wa, wb = _weights(a), _weights(b)
    return wa.keys() == wb.keys() and all(np.array_equal(wa[k], wb[k]) for k in wa)


def _refine_rows(run_dir: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["metric"].startswith("refine/")]


def test_learn_with_refine_keeps_the_clone_and_logs_the_curve(run):
    for name in ("policy_bc.pt", "policy.pt", "plots/refine.png", "summary.json", "run.rrd"):
        assert (run / name).is_file(), name
    s = json.loads((run / "summary.json").read_text())
    cfg = json.loads((run / "config.json").read_text())
    assert 0 < s["refine_env_steps"] <= s["refine_budget"]
    # the budget is --refine-steps, or grew to extend_to x that while the kept policy failed often (one record of it)
    base, grown = cfg["refine"]["env_steps"], int(cfg["refine"]["env_steps"] * cfg["refine"]["extend_to"])
    assert s["refine_budget"] == (grown if "refine_extended" in s else base)
    rows = _refine_rows(run)
    lengths = [r for r in rows if r["metric"] == "refine/mean_length"]
    assert len(lengths) == 1 + s["refine_rounds"] >= 2  # the clone's score, then one per round
    assert [r["step"] for r in lengths] == sorted(r["step"] for r in lengths)  # against refine's env steps
    assert lengths[-1]["step"] <= s["refine_env_steps"]
    # policy.pt is the candidate refine's promotion rule keeps (replayed from refine.json's candidates, which match
    # the curve): the clone when nothing beat it
    est = [r["value"] for r in rows if r["metric"] == "refine/estimated_reward"]
    assert len(est) == len(lengths)
    cands = json.loads((run / "refine.json").read_text())["refine_candidates"]
    assert [c["mean_length"] for c in cands] == [r["value"] for r in lengths]
    from vidimit.refine import RefineConfig, paired_p

    # the confirmation (on by default) fits: the budget grew while the clone failed. It plays as many fresh pairs as
    # the budget left allows in the worst case (both episodes to the limit), up to confirm_episodes, and is said once
    ref = json.loads((run / "refine.json").read_text())
    c = ref["refine_confirmation"]
    clone = c.get("clone", {"lengths": []})
    before = c["env_steps"] - sum(c["runner_up_lengths"]) - sum(c["kept_lengths"]) - sum(clone["lengths"])
    limit = cfg["refine"]["max_episode_steps"]

    def fit(players: int) -> int:
        return min(cfg["refine"]["confirm_episodes"], (s["refine_budget"] - before) // (players * limit))

    # the clone plays too exactly when neither of the two is the clone and 5 triples fit
    assert ("clone" in c) == (0 not in (c["runner_up"], c["kept_before"]) and fit(3) >= 5), c
    assert c["episodes"] == fit(3 if "clone" in c else 2) >= 5
    assert len(c["runner_up_lengths"]) == len(c["kept_lengths"]) == c["episodes"]
    assert s["refine_env_steps"] == c["env_steps"]
    assert s["refine_confirm_promoted"] == c["promoted"] and s["refine_confirm_z"] == c["z"]
    assert s["refine_confirm_p"] == c["p"] == paired_p(c["runner_up_lengths"], c["kept_lengths"])
    for r in cands[1:]:  # each round's comparison with the best before it, as promote_z judged it
        vs = r["vs_best"]
        assert vs["p"] == paired_p(r["lengths"], cands[vs["round"]]["lengths"]), r
    said = (run.parent / "tiny.stderr").read_text()
    lines = [ln for ln in said.splitlines() if f"confirmation on {c['episodes']} fresh episodes" in ln]
    assert len(lines) == 1 and ("not promoted" in lines[0]) != c["promoted"], said[-3000:]
    assert f"(z {c['z']:.2f}, needs {cfg['refine']['confirm_z']:g})" in lines[0], lines[0]  # the default test, "z"
    assert [r["step"] for r in rows if r["metric"] == "refine/confirm_z"] == [c["env_steps"]]
    best = kept_round(cands, RefineConfig(**cfg["refine"]), c)
    assert ("policy.pt is the clone" in said) == (best == 0), said[-3000:]
    assert s["refine_best_round"] == best
    # the table's refine row ends with what chose policy.pt: the fresh-seed means, the kept one first
    means = {c["runner_up"]: c["runner_up_mean_length"], c["kept_before"]: c["kept_mean_length"]}
    if "clone" in c:
        means[0] = c["clone"]["mean_length"]

    def name(r: int) -> str:
        return "the clone" if r == 0 else f"round {r}"

    # the other rounds in their order, then the clone
    others = " and ".join(f"{name(r)}'s {means[r]:.0f}" for r in sorted(means, key=lambda r: (r == 0, r)) if r != best)
    row = next(ln for ln in (run.parent / "tiny.stdout").read_text().splitlines() if ln.startswith("refine "))
    assert f"on {c['episodes']} fresh episodes {name(best)} {means[best]:.0f} against {others}" in row, row
    assert _same(run / "policy.pt", run / "policy_bc.pt") == (best == 0)
    from vidimit.viewer import read_rrd_summary

    entities = read_rrd_summary(run / "run.rrd").entities
    assert "/refine/mean_length" in entities and "/refine/estimated_reward" in entities, sorted(entities)
    e = cli("evaluate", str(run), "--episodes", "1", "--max-steps", "40", "--json", "--quiet")
    assert e.returncode == 0, e.stderr[-2000:]


def test_nan_reward_interrupted_in_refine_and_resumed_is_bit_identical(run, rec, tmp_path):
    """The env's reward replaced by NaN (tests/nan_reward_env.py) must change nothing that learn makes; a Ctrl-C
    during refine leaves the best policy so far as a playable policy.pt, and --resume restarts refine from the
    clone (policy_bc.pt) with the same seeds, so the finished run equals the uninterrupted one, bit for bit; and
    this run spreads its videos and refine's episodes over two worker processes where the other played in one."""
    run_dir = tmp_path / "nan"
    metrics = run_dir / "metrics.jsonl"
    rc, err = interrupt_cli(
        ["learn", rec, "--preset", "tiny", "--out", run_dir, "--seed", "0", "--quiet", "--env",
         "nan_reward_env:NaNRewardFlapper-v0", "--detector", "env:vidimit/Flapper-v0", "--workers", "2"],
        lambda: metrics.is_file() and "refine/mean_length" in metrics.read_text(), env=NAN_ENV)
    assert rc == 130, err[-2000:]
    assert (run_dir / "policy_bc.pt").is_file() and not (run_dir / "summary.json").exists()
    e = cli("evaluate", str(run_dir / "policy.pt"), "--env", "vidimit/Flapper-v0", "--episodes", "1",
            "--max-steps", "40", "--json", "--quiet")
    assert e.returncode == 0, e.stderr[-2000:]
    r = cli("learn", "--resume", str(run_dir), "--quiet", "--workers", "2", env=NAN_ENV)
    assert r.returncode == 0, r.stderr[-3000:]
    assert _same(run_dir / "policy_bc.pt", run / "policy_bc.pt")
    assert _same(run_dir / "policy.pt", run / "policy.pt")
    a = json.loads((run / "summary.json").read_text())
    b = json.loads((run_dir / "summary.json").read_text())
    assert a["refine_env_steps"] == b["refine_env_steps"] and a["refine_best_round"] == b["refine_best_round"]
    assert a["refine_played_in"] == "in process" and b["refine_played_in"] == "2 worker processes"
    assert json.loads((run / "refine.json").read_text())["refine_candidates"] == \
        json.loads((run_dir / "refine.json").read_text())["refine_candidates"]
    # the plotted curve is the resumed refine's alone (metrics.jsonl keeps both tries, with a restart mark between)
    from vidimit.runs import read_metrics

    cands = json.loads((run_dir / "refine.json").read_text())["refine_candidates"]
    curve = read_metrics(metrics, last_attempt=True)["refine/mean_length"]
    assert [v for _, v in curve] == [c["mean_length"] for c in cands]
    assert len(read_metrics(metrics)["refine/mean_length"]) > len(curve)  # the interrupted try's rows are still there


def test_resume_of_a_run_made_before_refine_finishes_without_it(run, tmp_path):
    old = tmp_path / "old"
    for p in run.rglob("*"):
        if p.is_file() and p.name not in ("policy_bc.pt", "refine.json", "run.rrd"):
            dst = old / p.relative_to(run)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(p.read_bytes())
    (old / "policy.pt").write_bytes((run / "policy_bc.pt").read_bytes())  # what learn made then: the clone
    cfg = json.loads((old / "config.json").read_text())
    del cfg["refine"]
    (old / "config.json").write_text(json.dumps(cfg))
    policy = (old / "policy.pt").read_bytes()
    r = cli("learn", "--resume", str(old), "--quiet", "--rerun", "off")
    assert r.returncode == 0, r.stderr[-2000:]
    said = [ln for ln in r.stderr.splitlines() if "refine" in ln]
    assert len(said) == 1 and "before refine" in said[0], r.stderr
    assert (old / "policy.pt").read_bytes() == policy and not (old / "policy_bc.pt").exists()
    assert json.loads((old / "summary.json").read_text())["refine_env_steps"] == 0


@pytest.mark.parametrize("value", ["-1", "abc", "1.5"])
def test_bad_refine_steps_is_one_line(value, rec, tmp_path):
    one_line_exit_2(cli("learn", str(rec), "--refine-steps", value, "--out", str(tmp_path / "x"), "--quiet"))
    assert not (tmp_path / "x").exists()
