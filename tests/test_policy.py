"""vidimit.policy: class weights, calibration, the stack/action timing, learning, determinism, checkpoints."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest
import torch

from vidimit.errors import InputError
from vidimit.frames import PREPROCESS_VERSION, stack_frames
from vidimit.policy import (
    CnnPolicy,
    PolicyConfig,
    TrainedPolicy,
    _Samples,
    average_policies,
    balanced_accuracy,
    calibrate_bias,
    class_weights,
    load_policy,
    member_seed,
    save_policy,
    train_policy,
)

TINY = PolicyConfig(channels=(4, 8, 8), hidden=16, dropout=0.0, epochs=3, batch_size=32, shift_px=1,
                    brightness=0.05, evals_per_epoch=1, ensemble=1)  # one net: these tests are about its mechanics


def _square_task(n_videos: int = 3, T: int = 120, seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Action t is 1 exactly when frame t (the newest in stack t) shows a bright square; ~20% ones."""
    rng = np.random.default_rng(seed)
    frames, actions = [], []
    for _ in range(n_videos):
        f = rng.integers(20, 60, size=(T + 1, 80, 80), dtype=np.uint8)
        a = (rng.random(T) < 0.2).astype(np.int64)
        for t in np.nonzero(a)[0]:
            y, x = rng.integers(10, 50, size=2)
            f[t, y:y + 20, x:x + 20] = 230
        frames.append(f)
        actions.append(a)
    return frames, actions


def test_class_weights_known_answer() -> None:
    w = class_weights(np.array([0, 0, 0, 1]), 2)
    np.testing.assert_allclose(w, [4 / (2 * 3), 4 / (2 * 1)], rtol=1e-6)
    # each present class then carries the same total weight
    assert w[0] * 3 == pytest.approx(w[1] * 1)
    # an absent class gets 0, the two present ones share the balance
    np.testing.assert_allclose(class_weights(np.array([0, 2, 2, 2]), 3), [2.0, 0.0, 4 / 6], rtol=1e-6)
    # power 0 = unweighted
    np.testing.assert_allclose(class_weights(np.array([0, 0, 0, 1]), 2, power=0.0), [1.0, 1.0])


def test_balanced_accuracy_known_answer() -> None:
    labels = np.array([0, 0, 0, 0, 1, 1])
    pred = np.array([0, 0, 0, 1, 1, 0])
    assert balanced_accuracy(pred, labels, 2) == pytest.approx((3 / 4 + 1 / 2) / 2)


def test_calibrate_bias_matches_target_rate() -> None:
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(1000, 2)).astype(np.float32)
    b = calibrate_bias(logits, np.array([0.9, 0.1]))
    assert np.mean((logits + b).argmax(1) == 1) == pytest.approx(0.1, abs=1e-3)
    logits3 = rng.normal(size=(2000, 3)).astype(np.float32)
    b3 = calibrate_bias(logits3, np.array([0.7, 0.2, 0.1]))
    rates = np.bincount((logits3 + b3).argmax(1), minlength=3) / 2000
    np.testing.assert_allclose(rates, [0.7, 0.2, 0.1], atol=0.01)


def test_stack_t_ends_at_frame_t_and_pairs_with_action_t() -> None:
    # frame t has value t: the stack for action t must be frames t-3..t, the first frame repeated before 0
    T = 10
    frames = np.repeat(np.arange(T + 1, dtype=np.uint8)[:, None, None], 80, 1).repeat(80, 2)
    actions = np.arange(T) % 2
    valid = np.ones(T, bool)
    valid[5] = False
    s = _Samples([frames], [actions], [valid], 2)
    stacks = s.stacks(np.arange(len(s.labels)))[:, :, 0, 0]
    kept = [t for t in range(T) if t != 5]
    np.testing.assert_array_equal(stacks[:, -1], kept)
    np.testing.assert_array_equal(stacks[0], [0, 0, 0, 0])
    np.testing.assert_array_equal(stacks[3], [0, 1, 2, 3])
    np.testing.assert_array_equal(s.labels, actions[kept])
    # the same stacks as vidimit.frames.stack_frames, which the env side mirrors with FrameStacker
    np.testing.assert_array_equal(s.stacks(np.arange(len(kept))), stack_frames(frames)[kept])


def test_train_policy_learns_separable_task() -> None:
    frames, actions = _square_task()
    pol = train_policy(frames, actions, None, 2, PolicyConfig(**{**TINY.__dict__, "epochs": 10}), seed=0)
    f_test, a_test = _square_task(n_videos=1, seed=7)
    pred = pol.act_batch(stack_frames(f_test[0])[: len(a_test[0])])
    assert balanced_accuracy(pred, a_test[0], 2) > 0.95
    assert pol.stats is not None and pol.stats.n_val > 0
    # calibration: the predicted flap rate on the training frames matches the labels'
    assert pol.stats.predicted_rates[1] == pytest.approx(pol.stats.label_rates[1], abs=0.01)
    # act() on one stack agrees with the batch call
    assert pol.act(stack_frames(f_test[0])[3]) == pred[3]


def test_train_policy_deterministic() -> None:
    frames, actions = _square_task(n_videos=2, T=60)
    cfg = TINY.__class__(**{**TINY.__dict__, "epochs": 1})
    a = train_policy(frames, actions, None, 2, cfg, seed=3)
    b = train_policy(frames, actions, None, 2, cfg, seed=3)
    x = stack_frames(frames[0])[:60]
    np.testing.assert_array_equal(a.logits(x), b.logits(x))
    c = train_policy(frames, actions, None, 2, cfg, seed=4)
    assert not np.array_equal(a.logits(x), c.logits(x))


def test_train_policy_fine_tunes_from_init_and_leaves_it_alone() -> None:
    """`init` (vidimit.refine): training starts from the given net, its input standardisation included; the
    given policy is not changed. A near-zero learning rate keeps the weights; new data with another background
    would have moved a fresh net's input mean."""
    frames, actions = _square_task(n_videos=2, T=60)
    cfg = TINY.__class__(**{**TINY.__dict__, "epochs": 1, "shift_px": 0, "brightness": 0.0})
    base = train_policy(frames, actions, None, 2, cfg, seed=3)
    before = {k: v.clone() for k, v in base.model.state_dict().items()}
    brighter = [f // 2 + 100 for f in frames]
    still = TINY.__class__(**{**cfg.__dict__, "lr": 1e-12, "val_fraction": 0.0})
    ft = train_policy(brighter, actions, None, 2, still, seed=5, init=base)
    for k, v in ft.model.state_dict().items():
        torch.testing.assert_close(v, before[k], atol=1e-6, rtol=0)  # started from init (and barely moved)
        assert torch.equal(base.model.state_dict()[k], before[k])  # init itself untouched
    fresh = train_policy(brighter, actions, None, 2, still, seed=5)
    assert not torch.equal(fresh.model.in_mean, base.model.in_mean)
    logged: list[str] = []
    train_policy(frames, actions, None, 2, still, seed=5, init=base, log=lambda m, s, v: logged.append(m),
                 log_prefix="refine_policy")
    assert logged and all(m.startswith("refine_policy/") for m in logged)


def test_distill_keeps_a_fine_tuning_near_its_init_and_its_labels_still_win() -> None:
    """`distill` (refine's `anchor`): fine-tuned on the init's own choices (as refine's kept play is), hard labels
    alone drive the logits far from the init's (ever surer); with the KL term they stay near them, on the same data
    and seed. Where the new labels contradict the init (weight 1), the fine-tuned net still follows them."""
    frames, actions = _square_task(n_videos=2, T=80)
    cfg = dataclasses.replace(TINY, epochs=6, shift_px=0, brightness=0.0, val_fraction=0.0)
    base = train_policy(frames, actions, None, 2, cfg, seed=3)
    x = np.concatenate([stack_frames(f)[:80] for f in frames])
    own = [base.act_batch(stack_frames(f)[:80]) for f in frames]

    def drift(p: object) -> float:
        return float(np.abs((p.logits(x) - p.bias) - (base.logits(x) - base.bias)).mean())

    ft = {w: train_policy(frames, own, None, 2, dataclasses.replace(cfg, epochs=10, distill=w), seed=5, init=base)
          for w in (0.0, 1.0)}
    assert drift(ft[1.0]) < 0.5 * drift(ft[0.0])
    flipped = [1 - a for a in actions]
    against = train_policy(frames, flipped, None, 2, dataclasses.replace(cfg, epochs=20, distill=1.0), seed=5,
                           init=base)
    assert float((against.act_batch(x) == np.concatenate(flipped)).mean()) > 0.9
    # without init there is nothing to match: distill changes nothing
    a = train_policy(frames, actions, None, 2, dataclasses.replace(cfg, epochs=1), seed=4)
    b = train_policy(frames, actions, None, 2, dataclasses.replace(cfg, epochs=1, distill=1.0), seed=4)
    np.testing.assert_array_equal(a.logits(x), b.logits(x))


def test_distill_spares_the_videos_it_is_told_to_spare() -> None:
    """`unanchored` (refine's anchor_at="play"): a KL weight far above the class weights holds a fine-tuning to its
    init everywhere, so labels that contradict the init lose; spared from the KL term, the same labels win at their
    own states while the rest stays the init's. Sparing every video is no distill at all."""
    frames, actions = _square_task(n_videos=1, T=80)
    cfg = dataclasses.replace(TINY, epochs=20, lr=3e-3, shift_px=0, brightness=0.0, val_fraction=0.0,
                              calibrate=False)  # the logits alone decide: no bias calibrated on the new labels
    base = train_policy(frames, actions, None, 2, cfg, seed=3)
    x0 = stack_frames(frames[0])[:80]
    own = base.act_batch(x0)
    # the labels' states: frames the base never saw (a mid-grey square), labelled against the base's own choice,
    # each counted 5 times (as refine counts its branch labels)
    rng = np.random.default_rng(7)
    marked = rng.integers(20, 60, size=(21, 80, 80), dtype=np.uint8)
    for t in range(21):
        y, x = rng.integers(10, 50, size=2)
        marked[t, y:y + 20, x:x + 20] = 140
    xm = stack_frames(marked)[:20]
    against = 1 - base.act_batch(xm)
    data = ([frames[0]] + [marked] * 5, [own] + [against] * 5)
    strong = dataclasses.replace(cfg, epochs=30, distill=30.0)
    held = train_policy(*data, None, 2, strong, seed=5, init=base)
    spared = train_policy(*data, None, 2, strong, seed=5, init=base, unanchored=[False] + [True] * 5)
    assert float((held.act_batch(xm) == against).mean()) <= 0.1
    assert float((spared.act_batch(xm) == against).mean()) >= 0.9
    assert float((spared.act_batch(x0) == own).mean()) >= 0.95
    one = dataclasses.replace(cfg, epochs=1)
    a = train_policy(*data, None, 2, dataclasses.replace(one, distill=30.0), seed=4, init=base, unanchored=[True] * 6)
    b = train_policy(*data, None, 2, one, seed=4, init=base)
    np.testing.assert_array_equal(a.logits(x0), b.logits(x0))
    with pytest.raises(ValueError, match="one unanchored flag per video"):
        train_policy(*data, None, 2, one, seed=4, init=base, unanchored=[True])


def test_average_policies_means_the_weights_and_calibrates_the_bias() -> None:
    """refine's weight average: the mean of each weight, input standardisation kept, the decision bias calibrated
    on the given samples so the averaged net picks each action as often as their labels do; ensembles refused."""
    frames, actions = _square_task(n_videos=2, T=60)
    cfg = TINY.__class__(**{**TINY.__dict__, "epochs": 1})
    a = train_policy(frames, actions, None, 2, cfg, seed=3)
    b = train_policy(frames, actions, None, 2, cfg, seed=3, init=a)  # fine-tuned from a, as refine's rounds are
    avg = average_policies([a, b], frames, actions, None)
    sa, sb, sm = a.model.state_dict(), b.model.state_dict(), avg.model.state_dict()
    moved = [k for k in sa if torch.is_floating_point(sa[k]) and not torch.equal(sa[k], sb[k])]
    assert moved  # the two nets differ, so the mean is a third net
    for k in sa:
        torch.testing.assert_close(sm[k], (sa[k] + sb[k]) / 2, atol=1e-6, rtol=0)
    x = stack_frames(frames[0])[:60]
    rate = float(np.mean(np.concatenate(actions)))
    stacks = np.concatenate([stack_frames(f)[: len(a_)] for f, a_ in zip(frames, actions, strict=True)])
    assert float(np.mean(avg.act_batch(stacks))) == pytest.approx(rate, abs=0.02)
    one = average_policies([a], frames, actions, None)  # one member: its own net, calibrated on these samples
    np.testing.assert_allclose(one.model(torch.from_numpy(x)).detach().numpy(),
                               a.model(torch.from_numpy(x)).detach().numpy(), atol=1e-6)
    assert sa["in_mean"].data_ptr() != sm["in_mean"].data_ptr()  # a copy: the members are left alone
    ens = train_policy(frames, actions, None, 2, TINY.__class__(**{**cfg.__dict__, "ensemble": 2}), seed=3)
    with pytest.raises(ValueError, match="single nets"):
        average_policies([ens, ens], frames, actions, None)
    with pytest.raises(ValueError, match="at least one"):
        average_policies([], frames, actions, None)


def test_bad_training_input() -> None:
    frames, actions = _square_task(n_videos=1, T=20)
    with pytest.raises(ValueError, match="frames"):
        train_policy([frames[0][:5]], actions, None, 2, TINY, seed=0)
    with pytest.raises(ValueError, match="actions"):
        train_policy(frames, [actions[0] + 2], None, 2, TINY, seed=0)


def test_save_load_round_trip(tmp_path) -> None:
    torch.manual_seed(0)
    pol = TrainedPolicy(CnnPolicy(3, channels=(4, 8, 8), hidden=16), np.array([0.0, -0.5, 0.25]),
                        PolicyConfig(channels=(4, 8, 8), hidden=16, ensemble=3))
    path = tmp_path / "policy.pt"
    save_policy(path, pol, {"env_id": "vidimit/Flapper-v0", "env_kwargs": {"a": 1}})
    loaded, meta = load_policy(path)
    assert meta["env_id"] == "vidimit/Flapper-v0" and meta["env_kwargs"] == {"a": 1}
    assert meta["preprocess_version"] == PREPROCESS_VERSION
    x = np.random.default_rng(0).integers(0, 255, size=(5, 4, 80, 80), dtype=np.uint8)
    np.testing.assert_allclose(loaded.logits(x), pol.logits(x), rtol=1e-6)
    np.testing.assert_array_equal(loaded.bias, pol.bias)
    # the checkpoint describes the net it holds: one CnnPolicy, whatever its config's ensemble says
    assert loaded.cfg == dataclasses.replace(pol.cfg, ensemble=1) and pol.cfg.ensemble != 1
    assert [p.name for p in tmp_path.iterdir()] == ["policy.pt"]  # no temporary file left behind


def test_load_bad_checkpoints(tmp_path) -> None:
    with pytest.raises(InputError, match="no such"):
        load_policy(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a readable"):
        load_policy(bad)
    # a truncated real checkpoint
    pol = TrainedPolicy(CnnPolicy(2, channels=(4, 8, 8), hidden=16), cfg=PolicyConfig(channels=(4, 8, 8), hidden=16))
    good = tmp_path / "good.pt"
    save_policy(good, pol, {})
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InputError):
        load_policy(cut)
    # another torch file that is not a policy
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(InputError, match="not a vidimit policy"):
        load_policy(other)
    # made with another preprocessing version
    ckpt = torch.load(good, weights_only=True)
    ckpt["preprocess_version"] = PREPROCESS_VERSION + 1
    old = tmp_path / "old.pt"
    torch.save(ckpt, old)
    with pytest.raises(InputError, match="preprocessing version"):
        load_policy(old)
    # weights that do not fit the stored architecture
    ckpt = torch.load(good, weights_only=True)
    ckpt["config"]["hidden"] = 32
    wrong = tmp_path / "wrong.pt"
    torch.save(ckpt, wrong)
    with pytest.raises(InputError, match="incompatible"):
        load_policy(wrong)


def test_ensemble_averages_members_and_round_trips(tmp_path) -> None:
    frames, actions = _square_task(n_videos=2, T=60)
    cfg = PolicyConfig(**{**TINY.__dict__, "epochs": 1, "ensemble": 2})
    pol = train_policy(frames, actions, None, 2, cfg, seed=3)
    single = train_policy(frames, actions, None, 2, PolicyConfig(**{**cfg.__dict__, "ensemble": 1}), seed=3)
    x = stack_frames(frames[0])[:60]
    # two training seeds' ensembles share no member (seed + k had seeds 0 and 1 share two of three)
    assert not {member_seed(0, k) for k in range(3)} & {member_seed(1, k) for k in range(3)}
    # member 0 is the single net of the same seed; the ensemble's raw logits are the members' mean
    members = pol.model.members
    np.testing.assert_allclose(members[0](torch.from_numpy(x)).detach().numpy(),
                               single.model(torch.from_numpy(x)).detach().numpy(), rtol=1e-5, atol=1e-6)
    mean = torch.stack([m(torch.from_numpy(x)) for m in members]).mean(0).detach().numpy()
    np.testing.assert_allclose(pol.logits(x), mean + pol.bias, rtol=1e-5, atol=1e-5)
    save_policy(tmp_path / "ens.pt", pol, {})
    loaded, _ = load_policy(tmp_path / "ens.pt")
    np.testing.assert_allclose(loaded.logits(x), pol.logits(x), rtol=1e-6)
    # play runs the members fused into one net; weights loaded into a net that has played are seen at once
    other = train_policy(frames, actions, None, 2, cfg, seed=11)
    before = other.logits(x)
    assert not np.allclose(before - other.bias, pol.logits(x) - pol.bias, atol=1e-4)
    other.model.load_state_dict(pol.model.state_dict())
    np.testing.assert_allclose(other.logits(x) - other.bias, pol.logits(x) - pol.bias, rtol=1e-5, atol=1e-6)
    # and a policy that has played still travels to evaluate's worker processes
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(pol)).logits(x), pol.logits(x))


def _env_and_mp4_frames80(env_id: str, tmp_path, steps: int = 80) -> tuple[np.ndarray, np.ndarray]:
    """`steps` expert steps of a built-in game: the env's frames and the same frames through an mp4, at 80x80."""
    import vidimit.envs  # noqa: F401  (registers the envs)
    from vidimit.envs import make_env
    from vidimit.envs.experts import get_expert
    from vidimit.frames import preprocess
    from vidimit.record import run_episode
    from vidimit.video import VideoWriter, open_video

    env = make_env(env_id)
    frames: list[np.ndarray] = []
    path = tmp_path / "ep.mp4"
    writer = None

    def keep(f: np.ndarray) -> None:
        nonlocal writer
        if writer is None:
            writer = VideoWriter(path, 30, (f.shape[1], f.shape[0]))
        frames.append(f.copy())
        writer.write(f)

    run_episode(env, get_expert(env_id, env), seed=5, max_steps=steps, on_frame=keep)
    writer.close()
    env.close()
    video = open_video(path).read_all()
    return np.stack([preprocess(f) for f in frames]), np.stack([preprocess(f) for f in video])


@pytest.mark.parametrize("env_id, max_ratio", [("vidimit/Catcher-v0", 0.5), ("vidimit/Flapper-v0", 0.9)])
def test_frame_mean_and_noise_floor_blind_the_input_to_the_codec(env_id, max_ratio, tmp_path) -> None:
    """The policy is trained on mp4 frames and plays on the env's frames. mp4v shifts Catcher's flat dark sky by
    ~1.8 grey levels and bands its gradient by +-1, which the mean-image standardisation turned into a shift of
    every input pixel (the clone pressed nothing in the env; BENCHMARKS.md). With `frame_mean` and `noise_floor`
    the standardised input of a video frame is closer to that of the env frame of the same state on both games
    (Catcher: 0.25 -> 0.04 of the input's spread; Flapper, whose frames have a large spread, was close already: 0.051
    -> 0.040), and a uniform brightness offset changes nothing at all."""
    env80, vid80 = _env_and_mp4_frames80(env_id, tmp_path)
    stacks_env = torch.from_numpy(stack_frames(env80))
    stacks_vid = torch.from_numpy(stack_frames(vid80))

    def gap(**kw: object) -> float:
        net = CnnPolicy(2, (4, 8, 8), 16, **kw)
        net.set_input_stats(vid80)  # as in training: the videos' statistics
        with torch.no_grad():
            e, v = net.standardise(stacks_env), net.standardise(stacks_vid)
        return float((e - v).std() / e.std())

    plain, robust = gap(), gap(frame_mean=True, noise_floor=3.0)  # the defaults, and blind to the codec
    assert robust < max_ratio * plain
    net = CnnPolicy(2, (4, 8, 8), 16, frame_mean=True, noise_floor=0.0)
    net.set_input_stats(vid80)
    with torch.no_grad():
        brighter = torch.from_numpy(np.clip(stack_frames(vid80).astype(int) + 3, 0, 255).astype(np.uint8))
        unclipped = torch.from_numpy(stack_frames(vid80) <= 252).all(dim=(1, 2, 3))  # no pixel saturated by +3
        assert unclipped.any()
        torch.testing.assert_close(net(brighter)[unclipped], net(stacks_vid)[unclipped], atol=1e-4, rtol=0)
        plain_net = CnnPolicy(2, (4, 8, 8), 16, frame_mean=False, noise_floor=0.0)
        plain_net.set_input_stats(vid80)
        assert not torch.allclose(plain_net(brighter)[unclipped], plain_net(stacks_vid)[unclipped], atol=1e-4)


def test_a_checkpoint_from_before_the_codec_settings_loads_as_it_was_trained(tmp_path) -> None:
    """A policy saved before `frame_mean` / `noise_floor` / `history_drop` existed has none of them in its config:
    it must load with the standardisation it was trained with (off), whatever the defaults become."""
    torch.manual_seed(0)
    cfg = PolicyConfig(channels=(4, 8, 8), hidden=16, frame_mean=False, noise_floor=0.0)
    pol = TrainedPolicy(CnnPolicy(2, channels=(4, 8, 8), hidden=16, frame_mean=False, noise_floor=0.0), cfg=cfg)
    path = tmp_path / "policy.pt"
    save_policy(path, pol, {})
    ckpt = torch.load(path, weights_only=True)
    for k in ("frame_mean", "noise_floor", "history_drop"):
        del ckpt["config"][k]
    torch.save(ckpt, path)
    loaded, _ = load_policy(path)
    assert not loaded.cfg.frame_mean and loaded.cfg.noise_floor == 0.0 and not loaded.model.frame_mean
    x = np.random.default_rng(0).integers(0, 255, size=(3, 4, 80, 80), dtype=np.uint8)
    np.testing.assert_allclose(loaded.logits(x), pol.logits(x), rtol=1e-6)


def test_augment_shifts_the_foreground_and_drops_history() -> None:
    """With the net's mean image given, a shift moves what differs from it and leaves the static scene in place;
    history_drop = 1 shows every stack's newest frame in all four places."""
    from vidimit.policy import _augment

    rng = np.random.default_rng(0)
    bg = rng.integers(20, 60, size=(80, 80)).astype(np.uint8)
    x = np.broadcast_to(bg, (8, 4, 80, 80)).copy()
    x[:, :, 40, 40] = 250  # one bright foreground pixel
    x[:, 0, 10, 10] = 200  # only in the oldest frame
    cfg = PolicyConfig(shift_px=3, shift_y_px=0)
    out = _augment(x, cfg, np.random.default_rng(1), background=bg / 255.0).numpy() * 255
    moved = 0
    for b in range(8):
        col = int(np.argmax(out[b, 1, 40] - bg[40]))
        # the pixel's difference from the mean image moved, onto the mean image at its new place
        assert abs(col - 40) <= 3 and out[b, 1, 40, col] == pytest.approx(250 - int(bg[40, 40]) + int(bg[40, col]),
                                                                          abs=1e-3)
        moved += col != 40
        rest = np.ones((80, 80), bool)
        rest[40, col] = False
        np.testing.assert_allclose(out[b, 1][rest], bg[rest], atol=1e-3)  # the scene did not move
    assert moved > 0
    dropped = _augment(x, PolicyConfig(history_drop=1.0), np.random.default_rng(1)).numpy()
    np.testing.assert_array_equal(dropped, np.broadcast_to(dropped[:, -1:], dropped.shape))
    assert dropped[:, 0, 10, 10].max() < 200 / 255  # the oldest frame's own pixel is gone
