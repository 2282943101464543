"""The learn loop in-process: config round trip, presets, and determinism (same seed, same inferred actions and policy).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from vidimit.dynamics import DynamicsConfig
from vidimit.errors import InputError
from vidimit.explorer import ExplorerConfig
from vidimit.learn import LearnConfig, config_from_dict, config_to_dict, learn, preset
from vidimit.predictor import PredictorConfig

torch.set_num_threads(1)


def test_config_round_trip_and_presets():
    for name in ("default", "tiny"):
        cfg = preset(name, seed=3, env_kwargs={"theme": "night"})
        d = json.loads(json.dumps(config_to_dict(cfg)))
        assert config_from_dict(d) == cfg
    assert preset("default").budget_steps <= 50_000
    with pytest.raises(InputError):
        preset("huge")
    with pytest.raises(ValueError):
        config_from_dict({**config_to_dict(LearnConfig()), "no_such_field": 1})


def test_a_run_made_before_the_confirmation_resumes_without_it():
    """The confirmation is on by default (20 fresh pairs); a config.json from before it existed has no such key and
    is finished as it was configured, without it. One that names it keeps its value."""
    assert LearnConfig().refine.confirm_episodes == 20
    d = json.loads(json.dumps(config_to_dict(LearnConfig())))
    assert config_from_dict(d).refine.confirm_episodes == 20
    del d["refine"]["confirm_episodes"]
    assert config_from_dict(d).refine.confirm_episodes == 0
    d["refine"]["confirm_episodes"] = 7
    assert config_from_dict(d).refine.confirm_episodes == 7
    # the clone's place in the confirmation (session 27) likewise: on by default, off for a run from before it
    assert LearnConfig().refine.confirm_clone is True and config_from_dict(d).refine.confirm_clone is True
    del d["refine"]["confirm_clone"]
    assert config_from_dict(d).refine.confirm_clone is False


def test_refine_png_shows_the_one_off_checks_in_a_panel_of_their_own(tmp_path):
    """refine/final_z and refine/confirm_z are one point each: not curves, but what chose policy.pt, so refine.png
    draws them together in one more panel; a one-point metric that is not a z (a stage's seconds) gets none."""
    import matplotlib.image as mpimg

    from vidimit.learn import plot_metrics
    from vidimit.runs import MetricsLog

    def heights(with_checks: bool) -> tuple[int, int]:
        run = tmp_path / str(with_checks)
        log = MetricsLog(run / "metrics.jsonl")
        for step, v in ((0, 870.0), (9000, 980.0), (18000, 960.0)):
            log.log("refine/mean_length", v, step)
            log.log("refine/best_mean_length", 980.0, step)
        log.log("policy/train_balanced_accuracy", 0.9, 0)  # one point, not a z: no panel, no figure
        if with_checks:
            log.log("refine/final_z", -0.78, 18000)
            log.log("refine/confirm_z", 3.62, 30000)
        log.close()
        paths = plot_metrics(run)
        assert [p.name for p in paths] == ["refine.png"]
        return mpimg.imread(paths[0]).shape[:2]

    (h0, w0), (h1, w1) = heights(False), heights(True)
    assert w0 == w1 and h1 == pytest.approx(h0 * 3 / 2, abs=2)  # 2 panels, then 3


@pytest.fixture(scope="module")
def one_video(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    r = subprocess.run([sys.executable, "-m", "vidimit.cli", "record", "--episodes", "1", "--seed", "7",
                        "--max-steps", "200", "--out", str(out), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out


def _micro(seed: int) -> LearnConfig:
    cfg = preset("tiny", seed=seed, budget_steps=600, steps_per_cycle=300)
    return dataclasses.replace(
        cfg, predictor=PredictorConfig(steps=10, eval_every=10, hidden=16),
        explorer=ExplorerConfig(learning_starts=100, buffer_size=600, eps_decay_steps=500, train_freq=8,
                                target_update_interval=100),
        dynamics=DynamicsConfig(steps=600))


def test_same_seed_same_inferred_actions_and_policy(one_video, tmp_path):
    from vidimit.policy import load_policy

    outs = []
    for k in range(2):
        run = tmp_path / f"run{k}"
        table = io.StringIO()
        s = learn([one_video], _micro(seed=5), run, progress=False, out=table)
        assert "inferred action rates" in table.getvalue() and "policy val bal. acc." in table.getvalue()
        inf = np.load(run / "inferred" / "flapper_s0007.npz")
        pol, meta = load_policy(run / "policy.pt")
        frames = np.load(run / "tracks" / "flapper_s0007.npz")  # any fixed input will do for the policy check
        assert meta["env_id"] == "vidimit/Flapper-v0"
        stacks = np.random.default_rng(0).integers(0, 255, (8, 4, 80, 80), dtype=np.uint8)
        outs.append((inf["actions"], inf["confidence"], pol.logits(stacks), s["env_steps"], len(frames["found"])))
    a, b = outs
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert np.array_equal(a[2], b[2])
    assert a[3] == b[3] >= 600
    truth = np.load(one_video / "truth" / "flapper_s0007.npz")["actions"]
    assert len(a[0]) == len(truth) == a[4] - 1


def test_videos_at_another_resolution_are_seen_at_the_envs_scale(one_video, tmp_path):
    """The shipped kind of video re-encoded at 3/4 size (216x384): learn rescales its frames to the env's 288x512
    before detection and says so in one line, so the bird is found and phi is in the env's pixels (the truth's
    positions, within 2 px on >= 95% of frames), and the explorer, which sees the env, finds it too."""
    import cv2

    from vidimit.video import VideoWriter, open_video

    src = next(one_video.glob("*.mp4"))
    small = tmp_path / "small"
    with VideoWriter(small / src.name, 30, (216, 384)) as w:
        for f in open_video(src):
            w.write(cv2.resize(f, (216, 384), interpolation=cv2.INTER_AREA))
    assert open_video(small / src.name, resize_to=(288, 512)).read_all(2).shape == (2, 512, 288, 3)
    cfg = _micro(0)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        summary = learn([small], cfg, tmp_path / "run", progress=False)
    note = [ln for ln in err.getvalue().splitlines() if "rescaled" in ln]
    assert len(note) == 1 and "216x384" in note[0] and "x1.333" in note[0], err.getvalue()[-2000:]
    # no warning about the video or its track (this micro learn's f is too short to pin every action: that one may)
    assert not [ln for ln in err.getvalue().splitlines() if "warning" in ln and "tell the actions apart" not in ln]
    assert summary["detector_found_fraction"] > 0.99 and summary["replay_size"] > 100
    from vidimit.detectors import load_track

    track = load_track(tmp_path / "run" / "tracks" / f"{src.stem}.npz")
    truth = np.load(one_video / "truth" / f"{src.stem}.npz")["pos_px"]
    d = np.linalg.norm(np.asarray(track.pos_px, np.float64) - truth[: len(track.pos_px)], axis=1)
    assert np.mean(d[np.isfinite(d)] <= 2.0) >= 0.95, np.nanmedian(d)


@pytest.mark.parametrize("drift", [True, False])
def test_learn_goes_back_to_the_surest_cycle_when_the_last_one_is_unsure(one_video, tmp_path, monkeypatch, capsys,
                                                                           drift):
    """A last cycle whose f is unsure of far more of the expert's steps than an earlier cycle's (made up here: its
    margins set to 0 and its actions flipped) is not what the policy learns from: learn says so in one line and
    goes on with the surest cycle's f and actions (RUN/inferred, summary.json inference_cycle). Without the drift
    the last cycle's are used, as before."""
    import vidimit.learn as learn_mod
    from vidimit.refine import RefineConfig

    real = learn_mod.infer_expert_actions
    seen: list[list[np.ndarray]] = []

    def infer(experts, dynamics, cfg, merged_before):
        inferred, merged = real(experts, dynamics, cfg, merged_before)
        last = drift and len(seen) == 1
        out = [dataclasses.replace(inf, actions=(1 - inf.actions) if last else inf.actions,
                                   confidence=np.full_like(inf.confidence, 0.0 if last else 5.0))
               for inf in inferred]
        seen.append([o.actions.copy() for o in out])
        return out, merged

    monkeypatch.setattr(learn_mod, "infer_expert_actions", infer)
    cfg = dataclasses.replace(_micro(seed=6), refine=RefineConfig(env_steps=0))
    run = tmp_path / "run"
    table = io.StringIO()
    s = learn([one_video], cfg, run, progress=False, out=table)
    err = capsys.readouterr().err
    assert ("actions from cycle      1 of 2 (the surest" in table.getvalue()) == drift, table.getvalue()
    assert len(seen) == s["cycles"] == 2
    used = np.load(run / "inferred" / "flapper_s0007.npz")["actions"]
    if drift:
        assert s["inference_cycle"] == 1 and s["inference_warning"] is not None
        assert "goes on with cycle 1's f and actions" in err and err.count("unsure of") == 1
        assert np.array_equal(used, seen[0][0]) and not np.array_equal(used, seen[1][0])
    else:
        assert s["inference_cycle"] == 2 and s["inference_warning"] is None and "unsure of" not in err
        assert np.array_equal(used, seen[1][0])
    assert (run / "surest" / "dynamics.pt").is_file()
    state = json.loads((run / "state.json").read_text())
    assert state["surest"]["cycle"] == 1 and state["inference_cycle"] == s["inference_cycle"]


@pytest.mark.parametrize("unsure", [0.0, 0.1])
def test_learn_says_so_when_f_cannot_tell_the_actions_apart_on_many_expert_steps(one_video, tmp_path, monkeypatch,
                                                                                   capsys, unsure):
    """Every cycle's margins made up: under 1 on a tenth of the expert's steps (an f that cannot pin the actions
    there, as a 16-unit f on Flapper seed 0 did with 8.8%) -> one warning line that says how many and what to try;
    none when every margin is large."""
    import vidimit.learn as learn_mod
    from vidimit.refine import RefineConfig

    real = learn_mod.infer_expert_actions

    def infer(experts, dynamics, cfg, merged_before):
        inferred, merged = real(experts, dynamics, cfg, merged_before)
        out = []
        for inf in inferred:
            conf = np.full_like(inf.confidence, 5.0)
            conf[: round(unsure * len(conf))] = 0.5
            out.append(dataclasses.replace(inf, confidence=conf))
        return out, merged

    monkeypatch.setattr(learn_mod, "infer_expert_actions", infer)
    s = learn([one_video], dataclasses.replace(_micro(seed=6), refine=RefineConfig(env_steps=0)), tmp_path / "run",
              progress=False, out=io.StringIO())
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "cannot tell the actions apart" in ln]
    assert s["inferred_low_confidence_fraction"] == pytest.approx(unsure, abs=0.01)
    if unsure:
        assert len(lines) == 1 and "10.0% of the expert's steps" in lines[0] and "--steps" in lines[0], err
    else:
        assert not lines, err


def test_a_set_value_of_the_wrong_kind_is_refused_in_one_line():
    """`--set refine__marks=maybe` used to be a truthy string that turned marks on; every default given back as
    itself is still taken, an int widens to a float field, and a field whose default is None takes anything."""
    import dataclasses

    from vidimit.errors import InputError
    from vidimit.learn import LearnConfig, apply_settings

    cfg = LearnConfig()
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        subs = dataclasses.fields(v) if dataclasses.is_dataclass(v) else [None]
        for g in subs:
            key = f.name if g is None else f"{f.name}__{g.name}"
            apply_settings(cfg, [f"{key}={(v if g is None else getattr(v, g.name))!r}"])
    assert apply_settings(cfg, ["refine__extend_to=1", "refine__marks=False"]).refine.marks is False
    assert apply_settings(cfg, ["refine__max_episode_steps=200"]).refine.max_episode_steps == 200
    for bad, word in [("refine__marks=maybe", "bool"), ("refine__env_steps=1.5", "int"),
                      ("refine__env_steps=True", "int"), ("refine__method=3", "str")]:
        with pytest.raises(InputError, match=f"--set {bad.split('=')[0]}=.*expected {word}"):
            apply_settings(cfg, [bad])


def test_the_refine_rows_confirmation_names_the_kept_one_first_then_the_rounds_then_the_clone():
    """The table's refine row after a confirmation: the kept one's fresh-seed mean first, then every other one that
    played there, the rounds in order and the clone last, whatever order summary.json keeps them in."""
    from vidimit.learn import confirmed

    three = {"refine_best_round": 4, "refine_confirm_episodes": 20,
             "refine_confirm_mean_lengths": {"0": 511.9, "5": 876.0, "4": 946.1}}
    assert confirmed(three) == "; on 20 fresh episodes round 4 946 against round 5's 876 and the clone's 512"
    back = {**three, "refine_best_round": 0}  # the clone beat the one chosen: it is kept, and named so
    assert confirmed(back) == "; on 20 fresh episodes the clone 512 against round 4's 946 and round 5's 876"
    two = {"refine_best_round": 0, "refine_confirm_episodes": 18, "refine_confirm_mean_lengths": {"2": 965.4,
                                                                                               "0": 869.6}}
    assert confirmed(two) == "; on 18 fresh episodes the clone 870 against round 2's 965"
    assert confirmed({"refine_best_round": 0}) == ""  # no confirmation ran


def test_when_the_clone_wins_the_confirmation_policy_pt_is_the_clone_again(one_video, tmp_path, monkeypatch, capsys):
    """Round 1 beat the clone on the selection seeds and was written as policy.pt; round 2 is the runner-up. On the
    fresh seeds round 2 loses to round 1 and the clone beats round 1: policy.pt must be the clone again (the same
    weights as policy_bc.pt), and refine.json, summary.json, the line and the table say so. The selection lengths
    are scripted (score_policy), everything else is the real learn."""
    from _refine_rule import score_of

    import vidimit.refine as refine_mod
    from vidimit.policy import load_policy
    from vidimit.refine import RefineConfig

    scripted = iter([[20, 30, 25, 20], [60, 60, 60, 60], [55, 60, 58, 60],  # clone, round 1, round 2: selection
                     [40, 41, 42, 43, 44], [50, 51, 52, 53, 54], [60, 60, 59, 60, 60]])  # fresh: round 2, 1, clone
    monkeypatch.setattr(refine_mod, "score_policy", lambda *a, **k: score_of(next(scripted)))
    refine = RefineConfig(env_steps=2_000, rounds=2, play_episodes=1, select_episodes=4, signal_episodes=1,
                          max_episode_steps=60, epochs=1.0, extend_to=1.0, confirm_episodes=5)
    cfg = dataclasses.replace(_micro(seed=5), refine=refine)
    table = io.StringIO()
    run = tmp_path / "run"
    s = learn([one_video], cfg, run, progress=False, out=table)
    c = json.loads((run / "refine.json").read_text())["refine_confirmation"]
    assert (c["kept_before"], c["runner_up"], c["promoted"], c["episodes"]) == (1, 2, False, 5)
    assert c["clone"]["against"] == 1 and c["clone"]["promoted"] is True and c["chosen"] == 0
    assert s["refine_best_round"] == 0 and s["refine_confirm_clone_promoted"] is True
    assert s["refine_confirm_mean_lengths"] == {"2": 42.0, "1": 52.0, "0": 59.8}
    assert s["refine_confirm_clone_z"] == pytest.approx(refine_mod.paired_z([60, 60, 59, 60, 60],
                                                                            [50, 51, 52, 53, 54]))
    kept, _ = load_policy(run / "policy.pt")
    clone, _ = load_policy(run / "policy_bc.pt")
    stacks = np.random.default_rng(0).integers(0, 255, (8, 4, 80, 80), dtype=np.uint8)
    assert np.array_equal(kept.logits(stacks), clone.logits(stacks))
    said = capsys.readouterr().err
    assert "the clone 59.8 steps on the same episodes against round 1 (z " in said and "the clone is kept" in said
    assert "on 5 fresh episodes the clone 60 against round 1's 52 and round 2's 42" in table.getvalue()
