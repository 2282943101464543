"""The round refine should have kept, replayed from the candidate rows it logged (refine.json's candidates, or
RefineResult.rounds): each candidate against the best before it, by `promotes`, then the last one against the kept
one by `final_z`, then the confirmation where one ran. Shared by the unit and e2e tests, so both check the loop's
bookkeeping against the same rule whatever promote_z and final_z are."""

from __future__ import annotations

import numpy as np

from vidimit.refine import RefineConfig, Score, clears, compared, promotes


def score_of(lengths: list[int], terminated: int = 0) -> Score:
    """A Score from selection lengths (and how many of them ended in termination; no estimated reward), as the
    rule tests need."""
    return Score(float(np.mean(lengths)), terminated, float("nan"), int(sum(lengths)), tuple(lengths))


def kept_round(rows: list[dict], cfg: RefineConfig, confirmation: dict | None = None) -> int:
    """confirmation: refine.json's `refine_confirmation`, where one ran: it must start from the round the rule
    keeps, judge the best-scored other candidate, and swap them exactly when its fresh lengths clear confirm_z (by
    cfg.test); where the clone played too, it replaces the one chosen exactly when its lengths clear confirm_z
    against that one's."""

    def score(r: dict) -> Score:
        est = float("nan") if r["est_reward"] is None else r["est_reward"]
        return Score(r["mean_length"], r["terminated"], est, 0, tuple(r["lengths"]))

    best = rows[0]
    for r in rows[1:]:
        if promotes(score(r), score(best), cfg):
            best = r
    last = rows[-1]
    if cfg.final_z > 0 and last is not best and promotes(score(last), score(best), cfg, z=cfg.final_z):
        best = last
    if confirmation is None:
        return best["round"]
    assert confirmation["kept_before"] == best["round"], confirmation
    others = [r for r in rows if r is not best]
    runner_up = max(others, key=lambda r: (score(r).key(), -r["round"]))
    assert confirmation["runner_up"] == runner_up["round"], confirmation
    fresh = compared(confirmation["runner_up_lengths"], confirmation["kept_lengths"])
    cleared = clears(fresh, cfg.confirm_z, cfg.test)
    assert confirmation["promoted"] == cleared, confirmation
    chosen = confirmation["runner_up"] if confirmation["promoted"] else best["round"]
    # the clone plays the same fresh seeds when neither of the two is the clone (confirm_clone, if 5 triples fit)
    if "clone" in confirmation:
        assert cfg.confirm_clone and 0 not in (best["round"], runner_up["round"]), confirmation
        k = confirmation["clone"]
        assert k["against"] == chosen, confirmation
        against = confirmation["runner_up_lengths"] if confirmation["promoted"] else confirmation["kept_lengths"]
        assert k["promoted"] == clears(compared(k["lengths"], against), cfg.confirm_z, cfg.test), confirmation
        if k["promoted"]:
            chosen = 0
    assert confirmation["chosen"] == chosen, confirmation
    return chosen
