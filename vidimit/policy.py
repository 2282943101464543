"""The CNN policy and class-balanced behaviour cloning on (expert frame stacks, actions).

The policy at step t sees the stack of preprocessed frames t-3..t (`vidimit.frames`) and is trained on
action t (the timing convention in `vidimit.types`). The actions may be inferred (learn) or true (the
BC baseline in `vidimit.baselines`): both go through the same `train_policy`, so the two can be compared.

Why the training choices (each measured by PLAYING, 20 episodes; figures and seeds in BENCHMARKS.md):
- The input is standardised (training mean/std, stored in the checkpoint): on raw x/255 the net did not
  learn at all on the low-contrast game frames.
- ...and can be made blind to what a video codec does to a frame (`frame_mean`, `noise_floor`): it learns on
  mp4 frames and plays on the env's own. mp4v darkens Catcher's flat dark sky by ~1.8 grey levels and bands its
  gradient by +-1; after the mean image that was a shift of every input pixel by ~0.45 std, and the clone
  pressed nothing in the env (0.45 of the expert's 31.65) although it agreed with the expert on 99.5% of the
  video frames. Each frame's own mean level is subtracted (a uniform offset cancels exactly) and deviations from
  the mean image under 3 grey levels are shrunk to 0 (the codec's banding; the sprites differ by 50-200):
  the env-frame agreement rose from 78% to 99.5% and the return to 12.2, as a clone trained on the env's own
  frames (12.6). **Off by default**: on Flapper (whose frames have a large spread and whose codec gap was
  small) `make demo`'s learn with both on returned 101.58 against 124.07 with them off, same main, same seed
  (refine kept round 1 instead of round 3). `--set policy__frame_mean=True policy__noise_floor=3` turns them on.
- Flaps are rare (~7% of steps): balanced class weights give the rare class its recall, but a balanced
  classifier over-predicts it (without the fix below it flapped 2.3x as often as the expert and returned
  18% of the expert's return instead of 99%, same data and seed). So after training the decision is
  *calibrated*: a per-class bias on the logits makes the predicted action frequencies on the training
  frames match the label frequencies. It uses only the training labels (no env, no reward, no truth).
- A cosine-decaying learning rate: BC from the true actions (20 epochs, before the shift) returned 103 / 91 / 99
  (training seeds 0 / 1 / 2; expert 125) against 67 / 66 with 10 epochs at a constant rate.
- The last model is kept, not the one at the best held-out balanced accuracy (`early_stop` off), and the
  foreground is shifted by up to +-4 px (80x80) in both axes (`shift_px` 4): the static scene stays put (the mean
  image is subtracted, the rest shifted, the mean image added back), so the agent and what it must react to move
  together. Measured as BC from the TRUE actions, 50 evaluation episodes from seed 1000 (BENCHMARKS.md,
  "Session 8"): on Catcher 5.82 / 6.32 / 10.26 -> 15.44 / 16.26 / 20.82 at training seeds 0 / 1 / 2 (with 40
  videos instead of 10 the old settings gave 16.42 / 10.54); on Flapper 102.22 / 109.52 -> 111.86 / 107.69 at
  seeds 0 / 1. Each alone is not enough: the shift with early stopping gave Flapper 92.88 / 96.50, early stopping
  off without the shift Catcher 11.20 / 10.54 and Flapper 111.71 / 97.69. Early stopping had kept Catcher's step
  280-490 and Flapper's 840-1,610 of 2,820: the held-out accuracy never ranked policies by play. Brightness
  jitter slowed learning; weight averaging (EMA) did not help play; `history_drop` and dropout were within the
  noise on Catcher.
- 40 epochs, not 20: with the shift the net starts to learn later, and at some training seeds 20 epochs stop it
  half-trained. learn's Flapper clone at seed 0 (its own inferred actions, 100% right) played 45.40 (48 of 50
  episodes crashed; training balanced accuracy 0.84), the same clone with 40 epochs 117.50 (6 crashes); BC from
  the true actions 113.08 -> 117.38 (Flapper seed 2), 15.44 -> 19.86 (Catcher seed 0). Training takes twice as
  long (~4-5 min on one core).
- What holds Catcher's clone back is the data, not the network's precision: in the expert's videos a still paddle
  is on target except the step after a catch or a spawn, so the clone learns "start on an event, else copy the
  stack's motion" and in its own play stands still beside a far object. Positions as numbers (spatial-softmax
  keypoints), CoordConv, weighting the steps where the action changes, an auxiliary head on the next actions and
  single-frame training did not lift the play; labels in the clone's own states (DAgger by the scripted expert, an
  upper bound) did, 12.6 -> 20.4 in 3 rounds (BENCHMARKS.md, "Why Catcher's clone stands still").
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vidimit.errors import InputError
from vidimit.frames import FRAME_SIZE, PREPROCESS_VERSION, STACK

if TYPE_CHECKING:
    import torch
    from torch import nn

POLICY_FORMAT = "vidimit-policy"
POLICY_FORMAT_VERSION = 1

LogFn = Callable[[str, int, float], None]


@dataclass(frozen=True)
class PolicyConfig:
    """Behaviour-cloning settings. Defaults train on 10 videos x 1000 steps in ~2-4 minutes on one CPU thread."""

    channels: tuple[int, int, int] = (16, 32, 32)  # Nature-DQN shape (8x8/4, 4x4/2, 3x3/1), narrower
    hidden: int = 256  # fully connected layer after the convolutions
    dropout: float = 0.0  # before the output layer
    pixel_mean: bool = True  # standardise by the training frames' mean IMAGE (else their mean value)
    frame_mean: bool = False  # also subtract each frame's own mean level: a global brightness offset cancels
    noise_floor: float = 0.0  # grey levels: deviations from the mean image smaller than this are shrunk to 0 (3)
    epochs: int = 40  # passes over the training samples (40: the foreground shift makes 20 too few; docstring)
    batch_size: int = 64
    lr: float = 1e-3  # Adam
    weight_decay: float = 1e-5
    label_smoothing: float = 0.0
    class_balance: float = 1.0  # class weight = (N / (K n_c)) ** class_balance; 0 = unweighted, 1 = balanced
    calibrate: bool = True  # bias the logits so predicted action frequencies match the labels' (training frames)
    shift_px: int = 4  # max random shift (80x80 px) of a stack's foreground, both axes; 0 = off
    shift_y_px: int | None = None  # vertical max shift if different from shift_px
    history_drop: float = 0.0  # probability that a training stack shows its newest frame in all 4 places
    brightness: float = 0.0  # random contrast factor in [1-b, 1+b] and offset in [-b, b] * 255; 0 = off
    val_fraction: float = 0.1  # fraction of videos held out for early stopping (at least one if >= 2 videos)
    evals_per_epoch: int = 2  # held-out evaluations per epoch; the best one (balanced accuracy) is kept
    early_stop: bool = False  # keep the model at the best held-out evaluation (else the last one)
    ema: float = 0.0  # Polyak averaging of the weights per step (e.g. 0.995); the average is what is kept; 0 = off
    cosine: bool = True  # cosine decay of the learning rate to 0 over the run
    # train this many nets (seeds: `member_seed`) and average their logits. 1: with 3 (BENCHMARKS.md, session 5)
    # BC from Flapper's true actions rose (seed 0: 102.2 -> 112.2), but learn's clone did not (104.5 -> 103.2),
    # refine gained less from it (115.8 -> 105.3) and learn took 1.8x as long
    ensemble: int = 1
    refit_all: bool = False  # after choosing the number of steps on held-out videos, retrain on all of them
    # fine-tuning only (train_policy's init): also match the init net's logits on every batch, KL(init || net) x
    # this weight. What the hard labels of a fine-tuning do not say (how sure the clone was, its second choice) is
    # kept from the net it starts from; at a state whose label differs, the optimum of c CE + w KL puts
    # >= c / (c + w) on the label (c its class weight), so it wins where w <= c. 0 = off (refine's `anchor` sets it)
    distill: float = 0.0
    threads: int = 1  # torch CPU threads: 1 is as fast as 2 when the other core is busy, and reproducible


@dataclass(frozen=True)
class TrainStats:
    """What `train_policy` measured (for summaries and tests)."""

    n_train: int
    n_val: int
    label_rates: tuple[float, ...]  # action frequencies of the training labels
    class_weights: tuple[float, ...]
    best_step: int
    best_val_balanced_accuracy: float  # NaN without held-out data
    train_balanced_accuracy: float  # after calibration, on un-augmented training samples
    predicted_rates: tuple[float, ...]  # after calibration, on the training samples
    bias: tuple[float, ...]
    steps: int
    seconds: float


@functools.cache
def _net_classes() -> dict[str, type]:
    """The policy's torch modules, defined on first use so that importing this module (and `PolicyConfig`, which
    `vidimit.learn` needs) does not import torch."""
    import torch
    from torch import nn

    class CnnPolicy(nn.Module):
        """[B, 4, 80, 80] uint8 frame stacks -> logits [B, n_actions].

        The input is standardised with the training frames' mean and std (kept as buffers, so they travel
        with the checkpoint): game frames are low in contrast (std ~30 of 255), and on raw x/255 the net
        did not learn at all in 8 epochs, while standardised it fit within one.
        """

        def __init__(self, n_actions: int, channels: Sequence[int] = (16, 32, 32), hidden: int = 256,
                     dropout: float = 0.0, frame_mean: bool = False, noise_floor: float = 0.0):
            super().__init__()
            c1, c2, c3 = (int(c) for c in channels)
            self.n_actions = int(n_actions)
            self.frame_mean = bool(frame_mean)
            self.noise_floor = float(noise_floor) / 255.0
            self.features = nn.Sequential(
                nn.Conv2d(STACK, c1, 8, stride=4), nn.ReLU(),
                nn.Conv2d(c1, c2, 4, stride=2), nn.ReLU(),
                nn.Conv2d(c2, c3, 3, stride=1), nn.ReLU(),
                nn.Flatten(),
            )
            with torch.no_grad():
                n_flat = self.features(torch.zeros(1, STACK, FRAME_SIZE, FRAME_SIZE)).shape[1]
            self.head = nn.Sequential(
                nn.Linear(n_flat, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, self.n_actions)
            )
            # of x / 255 over the training frames: the mean image [80, 80] (or its scalar mean) and the std
            self.register_buffer("in_mean", torch.full((FRAME_SIZE, FRAME_SIZE), 0.5))
            self.register_buffer("in_std", torch.tensor(0.25))

        def set_input_stats(self, frames_u8: np.ndarray, per_pixel: bool = True) -> None:
            """Per pixel, the mean image removes the static backdrop (sky, clouds, skyline): what is left is
            what moves (the bird, the pipes), with the same contrast whatever is behind it."""
            mean, std = frame_stats(frames_u8, per_pixel, frame_mean=self.frame_mean,
                                    noise_floor=self.noise_floor * 255.0)
            self.in_mean.copy_(torch.from_numpy(mean.astype(np.float32)))
            self.in_std.fill_(max(std, 1e-3))

        def standardise(self, stacks: torch.Tensor) -> torch.Tensor:
            """What the convolutions see: uint8 stacks (or float ones already divided by 255) less the mean image,
            less each frame's own mean level (`frame_mean`), small deviations shrunk (`noise_floor`), over the std."""
            x = stacks.float() / 255.0 if stacks.dtype == torch.uint8 else stacks
            r = x - self.in_mean
            if self.frame_mean:
                r = r - r.mean(dim=(2, 3), keepdim=True)
            if self.noise_floor > 0:
                r = torch.sign(r) * torch.relu(r.abs() - self.noise_floor)
            return r / self.in_std

        def forward(self, stacks: torch.Tensor) -> torch.Tensor:
            """uint8 stacks, or float stacks already divided by 255 (augmented batches)."""
            return self.head(self.features(self.standardise(stacks)))


    class CnnEnsemble(nn.Module):
        """Several `CnnPolicy` nets whose logits are averaged: the same interface as one net."""

        def __init__(self, members: Sequence[CnnPolicy]):
            super().__init__()
            self.members = nn.ModuleList(members)
            self.n_actions = members[0].n_actions
            self._fused: tuple[torch.Tensor, ...] | None = None

        def train(self, mode: bool = True) -> CnnEnsemble:
            """The weights change in training and in load_state_dict: the fused copy is made again after either.
            (Weights edited in place by hand need a .train() / .eval() to be seen in no-grad play.)"""
            self._fused = None
            return super().train(mode)

        def load_state_dict(self, *args: Any, **kwargs: Any) -> Any:
            self._fused = None
            return super().load_state_dict(*args, **kwargs)

        def __getstate__(self) -> dict[str, Any]:
            """Pickled (to a worker process) without the fused copy: the worker fuses its own on first use."""
            return {**super().__getstate__(), "_fused": None}

        def _fuse(self) -> tuple[torch.Tensor, ...] | None:
            """The members' weights as one net (grouped convolutions, batched linear layers): in play a step
            calls the ensemble once, and one net's dozen ops instead of K times as many make it cost about what
            one member costs (the convolutions are tiny; per-op overhead dominates on a CPU thread). None where
            the members standardise differently (then they run one by one)."""
            ms = list(self.members)
            m0 = ms[0]
            if any(m.frame_mean != m0.frame_mean or m.noise_floor != m0.noise_floor
                   or not torch.equal(m.in_mean, m0.in_mean) or not torch.equal(m.in_std, m0.in_std)
                   or m.head[2].p != 0.0 for m in ms):
                return None
            convs = [[mod for mod in m.features if isinstance(mod, nn.Conv2d)] for m in ms]
            self._strides = tuple(int(c.stride[0]) for c in convs[0])  # the members' own, not a copy of them
            fused = []
            for j in range(len(convs[0])):
                fused.append(torch.cat([c[j].weight for c in convs]).detach())
                fused.append(torch.cat([c[j].bias for c in convs]).detach())
            fused.append(torch.stack([m.head[0].weight.t() for m in ms]).detach())  # [K, n_flat, hidden]
            fused.append(torch.stack([m.head[0].bias for m in ms]).detach()[:, None, :])
            fused.append(torch.stack([m.head[3].weight.t() for m in ms]).detach())  # [K, hidden, n_actions]
            fused.append(torch.stack([m.head[3].bias for m in ms]).detach()[:, None, :])
            return tuple(fused)

        def forward(self, stacks: torch.Tensor) -> torch.Tensor:
            if not (self.training or torch.is_grad_enabled()):
                if self._fused is None:
                    self._fused = self._fuse() or ()
                if self._fused:
                    return self._fused_forward(stacks)
            return torch.stack([m(stacks) for m in self.members]).mean(dim=0)

        def _fused_forward(self, stacks: torch.Tensor) -> torch.Tensor:
            F = torch.nn.functional
            w1, b1, w2, b2, w3, b3, h1, hb1, h2, hb2 = self._fused
            s1, s2, s3 = self._strides
            K = len(self.members)
            x = self.members[0].standardise(stacks)
            x = F.relu(F.conv2d(x, w1, b1, stride=s1))  # the input is shared: member k's maps are block k
            x = F.relu(F.conv2d(x, w2, b2, stride=s2, groups=K))
            x = F.relu(F.conv2d(x, w3, b3, stride=s3, groups=K))
            x = x.reshape(x.shape[0], K, -1).transpose(0, 1)  # [K, B, n_flat], member k's features in order
            x = F.relu(torch.baddbmm(hb1, x, h1))
            return torch.baddbmm(hb2, x, h2).mean(dim=0)

    for cls in (CnnPolicy, CnnEnsemble):
        cls.__qualname__ = cls.__name__  # vidimit.policy.CnnPolicy, as if defined at the top
    return {"CnnPolicy": CnnPolicy, "CnnEnsemble": CnnEnsemble}


def __getattr__(name: str) -> Any:
    """`vidimit.policy.CnnPolicy` and `.CnnEnsemble`: the torch modules of `_net_classes`."""
    if name in ("CnnPolicy", "CnnEnsemble"):
        return _net_classes()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def build_model(n_actions: int, cfg: PolicyConfig) -> nn.Module:
    """The (untrained) network `cfg` describes: one CnnPolicy, or a CnnEnsemble of cfg.ensemble of them."""
    classes = _net_classes()
    nets = [classes["CnnPolicy"](n_actions, cfg.channels, cfg.hidden, cfg.dropout, cfg.frame_mean, cfg.noise_floor)
            for _ in range(max(1, int(cfg.ensemble)))]
    return nets[0] if len(nets) == 1 else classes["CnnEnsemble"](nets)


class TrainedPolicy:
    """A trained `CnnPolicy` plus its calibrated logit bias: what evaluation and the CLI use."""

    def __init__(self, model: nn.Module, bias: np.ndarray | None = None, cfg: PolicyConfig | None = None,
                 stats: TrainStats | None = None):
        self.model = model.eval()
        self.n_actions = model.n_actions
        self.bias = np.zeros(self.n_actions, np.float32) if bias is None else np.asarray(bias, np.float32)
        self.cfg = cfg or PolicyConfig()
        self.stats = stats
        import torch

        self._bias_t = torch.from_numpy(self.bias.copy())

    def to(self, device: str) -> TrainedPolicy:
        """Act on `device` ("cpu" or "cuda"; evaluate --device): the net and its bias move, frames follow them."""
        self.model.to(device)
        self._bias_t = self._bias_t.to(device)
        return self

    def logits(self, stacks_u8: np.ndarray) -> np.ndarray:
        """[B, 4, 80, 80] uint8 -> calibrated logits [B, n_actions] (float32)."""
        import torch

        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(stacks_u8)).to(self._bias_t.device)
            return (self.model(x) + self._bias_t).cpu().numpy()

    def probs(self, stacks_u8: np.ndarray) -> np.ndarray:
        """Softmax over the calibrated logits, [B, n_actions]."""
        z = self.logits(stacks_u8)
        z = np.exp(z - z.max(axis=1, keepdims=True))
        return z / z.sum(axis=1, keepdims=True)

    def act_batch(self, stacks_u8: np.ndarray) -> np.ndarray:
        return self.logits(stacks_u8).argmax(axis=1).astype(np.int64)

    def act(self, stack_u8: np.ndarray, rng: np.random.Generator | None = None) -> int:
        """[4, 80, 80] uint8 -> action: the most probable one, or a sample from the softmax when given `rng`."""
        if stack_u8.shape != (STACK, FRAME_SIZE, FRAME_SIZE):
            raise ValueError(f"expected a stack [{STACK}, {FRAME_SIZE}, {FRAME_SIZE}], got {stack_u8.shape}")
        if rng is None:
            return int(self.act_batch(stack_u8[None])[0])
        p = self.probs(stack_u8[None])[0].astype(np.float64)
        return int(rng.choice(self.n_actions, p=p / p.sum()))


def at_env_levels(policy: TrainedPolicy, offset: int) -> TrainedPolicy:
    """The policy, trained on video frames `offset` grey levels darker than its env renders them
    (vidimit.frames.level_offset), made to see the env's frames as it saw the videos: its input mean moves by the
    offset, in place (returned for chaining). On its input mean, not the frames: training stays what it was (the
    frames it learns from are the videos'), and the one net plays at the env's levels. With its frames' mean
    removed (`frame_mean`) the offset cancels anyway."""
    import torch

    if offset:
        with torch.no_grad():
            for m in policy.model.modules():
                if isinstance(getattr(m, "in_mean", None), torch.Tensor):
                    m.in_mean += float(offset) / 255.0
    return policy


def class_weights(labels: np.ndarray, n_actions: int, power: float = 1.0) -> np.ndarray:
    """Weights (N / (K n_c)) ** power for the K classes present; 0 for absent ones.

    With power 1 each present class carries the same total weight in the loss, whatever its frequency.
    """
    counts = np.bincount(np.asarray(labels, np.int64), minlength=n_actions).astype(np.float64)
    present = counts > 0
    w = np.zeros(n_actions, np.float64)
    w[present] = (counts.sum() / (present.sum() * counts[present])) ** power
    return w.astype(np.float32)


def balanced_accuracy(pred: np.ndarray, labels: np.ndarray, n_actions: int) -> float:
    """Mean recall over the classes present in `labels` (NaN when empty)."""
    recalls = [float(np.mean(pred[labels == c] == c)) for c in range(n_actions) if np.any(labels == c)]
    return float(np.mean(recalls)) if recalls else float("nan")


def calibrate_bias(logits: np.ndarray, target_rates: np.ndarray, iters: int = 200) -> np.ndarray:
    """A bias b [K] such that argmax(logits + b) picks each class about as often as `target_rates` says.

    Two classes: an exact quantile of the logit difference. More: a multiplicative fixed point.
    Classes with target 0 keep bias 0 (the training labels never chose them).
    """
    N, K = logits.shape
    target = np.asarray(target_rates, np.float64)
    b = np.zeros(K, np.float64)
    if N == 0:
        return b.astype(np.float32)
    if K == 2:
        if target[1] <= 0 or target[1] >= 1:
            return b.astype(np.float32)
        d = np.sort((logits[:, 1] - logits[:, 0]).astype(np.float64))
        k = round(float(target[1]) * N)  # pick 1 on the k largest differences
        k = min(max(k, 1), N - 1)
        thr = 0.5 * (d[N - k - 1] + d[N - k])  # between the (N-k)th and (N-k+1)th smallest
        return np.array([0.0, -thr], np.float32)
    for _ in range(iters):
        pred = np.bincount((logits + b).argmax(axis=1), minlength=K) / N
        step = np.log((target + 1e-3) / (pred + 1e-3))
        if np.max(np.abs(pred - target)) < 0.5 / N:
            break
        b += 0.5 * step
    return b.astype(np.float32)


def frame_stats(frames_u8: Any, per_pixel: bool = True, chunk: int = 2048, frame_mean: bool = False,
                noise_floor: float = 0.0) -> tuple[np.ndarray, float]:
    """(mean image [80, 80] float64, std of the frames about it) of [N, 80, 80] uint8 frames in /255 units, read a
    chunk at a time: a float64 copy of every frame would be 8x the frames (1.7 GB of them at 100 videos). The mean
    adds the frames one after another as numpy's mean over axis 0 does, so it is the same number.
    frame_mean / noise_floor (grey levels): the std of what the net sees, each frame's own mean level removed and
    small deviations shrunk, as `CnnPolicy.standardise` does."""
    n = len(frames_u8)
    acc = np.zeros((FRAME_SIZE, FRAME_SIZE), np.float64)
    for i in range(0, n, chunk):
        for f in np.asarray(frames_u8[i:i + chunk], np.float64) / 255.0:
            acc += f
    mean = acc / n if per_pixel else np.full(acc.shape, acc.sum() / (n * acc.size))
    s1 = s2 = 0.0
    for i in range(0, n, chunk):
        d = np.asarray(frames_u8[i:i + chunk], np.float64) / 255.0 - mean
        if frame_mean:
            d = d - d.mean(axis=(1, 2), keepdims=True)
        if noise_floor > 0:
            d = np.sign(d) * np.maximum(np.abs(d) - noise_floor / 255.0, 0.0)
        s1, s2 = s1 + float(d.sum()), s2 + float(np.square(d).sum())
    m = n * acc.size
    return mean, float(np.sqrt(max(s2 / m - (s1 / m) ** 2, 0.0)))


class _Concat:
    """Several videos' [T_i, 80, 80] frame arrays end to end, indexed like their np.concatenate without making it:
    the arrays may be memory maps of the run's frame store (vidimit.store), and a concatenated copy would hold
    every video in RAM. Integer-array and slice indexing, as _Samples uses."""

    def __init__(self, parts: Sequence[np.ndarray]):
        self.parts = list(parts)
        self.starts = np.cumsum([0] + [len(p) for p in self.parts])
        self.shape = (int(self.starts[-1]), FRAME_SIZE, FRAME_SIZE)
        self.dtype = np.dtype(np.uint8)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx: Any) -> np.ndarray:
        if isinstance(idx, slice):
            idx = np.arange(len(self))[idx]
        idx = np.asarray(idx, np.int64)
        flat = idx.reshape(-1)
        out = np.empty((flat.size, FRAME_SIZE, FRAME_SIZE), np.uint8)
        part = np.searchsorted(self.starts, flat, side="right") - 1
        for k in np.unique(part):
            m = part == k
            out[m] = self.parts[k][flat[m] - self.starts[k]]
        return out.reshape((*idx.shape, FRAME_SIZE, FRAME_SIZE))


class _Samples:
    """All training samples as indices into one concatenated frame array (no [N, 4, 80, 80] copy)."""

    def __init__(self, frames80: Sequence[np.ndarray], actions: Sequence[np.ndarray],
                 valid: Sequence[np.ndarray] | None, n_actions: int):
        if len(frames80) != len(actions) or len(frames80) == 0:
            raise ValueError(f"need one action array per frame array, got {len(frames80)} and {len(actions)}")
        if valid is not None and len(valid) != len(actions):
            raise ValueError(f"need one valid mask per action array, got {len(valid)} and {len(actions)}")
        frames, stack_idx, labels, video = [], [], [], []
        offset = 0
        for i, (f, a) in enumerate(zip(frames80, actions, strict=True)):
            f = np.asarray(f)
            a = np.asarray(a)
            T = len(a)
            if f.dtype != np.uint8 or f.shape[1:] != (FRAME_SIZE, FRAME_SIZE) or len(f) not in (T, T + 1):
                raise ValueError(f"video {i}: frames {f.shape} {f.dtype} must be [T+1, {FRAME_SIZE}, {FRAME_SIZE}] "
                                 f"uint8 for {T} actions")
            if a.ndim != 1 or (T and (a.min() < 0 or a.max() >= n_actions)):
                raise ValueError(f"video {i}: actions must be [T] ints in [0, {n_actions})")
            keep = np.ones(T, bool) if valid is None else np.asarray(valid[i], bool)
            if keep.shape != (T,):
                raise ValueError(f"video {i}: valid {keep.shape} must be [{T}]")
            t = np.nonzero(keep)[0]
            # stack t = frames t-3..t, the first frame repeated before the start (as vidimit.frames does)
            idx = np.clip(t[:, None] + np.arange(-STACK + 1, 1)[None, :], 0, None) + offset
            frames.append(f[:T])
            stack_idx.append(idx)
            labels.append(a[t].astype(np.int64))
            video.append(np.full(len(t), i, np.int64))
            offset += T
        self.frames = _Concat(frames)  # no copy: frames may be memory maps (vidimit.store)
        self.stack_idx = np.concatenate(stack_idx)
        self.labels = np.concatenate(labels)
        self.video = np.concatenate(video)
        self.n_videos = len(frames80)

    def stacks(self, sel: np.ndarray) -> np.ndarray:
        return self.frames[self.stack_idx[sel]]


def _augment(x: np.ndarray, cfg: PolicyConfig, rng: np.random.Generator,
             background: np.ndarray | None = None) -> torch.Tensor:
    """Random shift (the same for the 4 frames of a stack) and brightness jitter; uint8 [B,4,80,80] -> float /255.

    background: the net's mean image [80, 80] (of x / 255). Given, the shift moves only what differs from it
    (the agent, the obstacles: the mean image is subtracted, the rest shifted with zeros coming in, the mean image
    added back), so the static scene stays where the net's standardisation expects it; a shifted backdrop would
    leave edges of the mean image in every sample that no real frame has.
    """
    import torch

    B = len(x)
    if cfg.history_drop > 0:
        drop = rng.random(B) < cfg.history_drop
        if drop.any():
            x = x.copy()
            x[drop] = x[drop][:, -1:]
    sx = int(cfg.shift_px)
    sy = int(cfg.shift_px if cfg.shift_y_px is None else cfg.shift_y_px)
    if (sx > 0 or sy > 0) and background is not None:
        bg = np.asarray(background, np.float32)
        r = x.astype(np.float32) / 255.0 - bg
        padded = np.pad(r, ((0, 0), (0, 0), (sy, sy), (sx, sx)))
        dy = rng.integers(0, 2 * sy + 1, size=B)
        dx = rng.integers(0, 2 * sx + 1, size=B)
        r = np.stack([padded[b, :, dy[b]:dy[b] + FRAME_SIZE, dx[b]:dx[b] + FRAME_SIZE] for b in range(B)])
        out = torch.from_numpy(np.ascontiguousarray(r + bg))
    else:
        if sx > 0 or sy > 0:
            padded = np.pad(x, ((0, 0), (0, 0), (sy, sy), (sx, sx)), mode="edge")
            dy = rng.integers(0, 2 * sy + 1, size=B)
            dx = rng.integers(0, 2 * sx + 1, size=B)
            x = np.stack([padded[b, :, dy[b]:dy[b] + FRAME_SIZE, dx[b]:dx[b] + FRAME_SIZE] for b in range(B)])
        out = torch.from_numpy(np.ascontiguousarray(x)).float() / 255.0
    if cfg.brightness > 0:
        scale = torch.from_numpy(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness, (B, 1, 1, 1)).astype(np.float32))
        shift = torch.from_numpy(rng.uniform(-cfg.brightness, cfg.brightness, (B, 1, 1, 1)).astype(np.float32))
        out = (out * scale + shift).clamp_(0.0, 1.0)
    return out


def _predict_logits(model: nn.Module, samples: _Samples, sel: np.ndarray, batch: int = 512) -> np.ndarray:
    import torch

    model.eval()
    dev = next(model.parameters()).device
    with torch.no_grad():
        out = [model(torch.from_numpy(samples.stacks(sel[i:i + batch])).to(dev)).cpu().numpy()
               for i in range(0, len(sel), batch)]
    return np.concatenate(out) if out else np.zeros((0, model.n_actions), np.float32)


def _fit(samples: _Samples, train_sel: np.ndarray, val_sel: np.ndarray, n_actions: int, cfg: PolicyConfig,
         seed: int, weights: np.ndarray, log: LogFn | None, n_steps: int | None = None,
         init: nn.Module | None = None, step0: int = 0, device: str = "cpu",
         unanchored: np.ndarray | None = None) -> tuple[nn.Module, int, float, int]:
    """One training run. Returns (model at the best held-out evaluation, best step, best val bal. acc., steps).
    It trains on `device` and returns the model on the CPU (where evaluation and refine's play use it).

    init: start from a copy of this net, its input standardisation included (fine-tuning), instead of fresh weights.
    step0: offset of the logged steps (so fine-tuning rounds follow one another in metrics.jsonl).
    unanchored: per sample (of `samples`), True where the distill term does not apply (None: it applies everywhere).
    """
    import torch
    from torch import nn

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if init is not None:
        model = copy.deepcopy(init)
    else:
        model = build_model(n_actions, dataclasses.replace(cfg, ensemble=1))
        model.set_input_stats(samples.frames[::3], per_pixel=cfg.pixel_mean)
    dev = torch.device(device)
    model.to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    background = model.in_mean.detach().cpu().numpy().copy()
    ema_model = copy.deepcopy(model) if cfg.ema > 0 else None
    # the net to match (distill): a frozen copy of init, only ever run under no_grad
    teacher = copy.deepcopy(init).to(dev).eval() if init is not None and cfg.distill > 0 else None
    loss_fn = nn.CrossEntropyLoss(weight=torch.from_numpy(weights).to(dev), label_smoothing=cfg.label_smoothing)
    bs = int(cfg.batch_size)
    steps_per_epoch = max(1, math.ceil(len(train_sel) / bs))
    total = n_steps if n_steps is not None else steps_per_epoch * int(cfg.epochs)
    eval_every = max(1, steps_per_epoch // max(1, int(cfg.evals_per_epoch)))
    labels_t = torch.from_numpy(samples.labels).to(dev)
    anchored_t = None if unanchored is None else torch.from_numpy(~np.asarray(unanchored, bool)).to(dev)
    best_state, best_step, best_acc = None, 0, -1.0
    step = 0
    order = np.zeros(0, np.int64)
    pos = 0
    while step < total:
        if pos >= len(order):
            order = rng.permutation(train_sel)
            pos = 0
        sel = order[pos:pos + bs]
        pos += bs
        model.train()
        if cfg.cosine:
            for g in opt.param_groups:
                g["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / total))
        x = _augment(samples.stacks(sel), cfg, rng, background).to(dev)
        out = model(x)
        sel_t = torch.from_numpy(sel).to(dev)
        loss = loss_fn(out, labels_t[sel_t])
        if teacher is not None and anchored_t is None:
            with torch.no_grad():
                target = torch.log_softmax(teacher(x), dim=1)
            loss = loss + cfg.distill * nn.functional.kl_div(torch.log_softmax(out, dim=1), target,
                                                             reduction="batchmean", log_target=True)
        elif teacher is not None:  # only at the anchored samples, still per sample of the whole batch
            m = anchored_t[sel_t]
            if bool(m.any()):
                with torch.no_grad():
                    target = torch.log_softmax(teacher(x[m]), dim=1)
                kl = nn.functional.kl_div(torch.log_softmax(out[m], dim=1), target, reduction="sum",
                                          log_target=True)
                loss = loss + cfg.distill * kl / len(sel)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        if ema_model is not None:
            with torch.no_grad():
                for pe, pm in zip(ema_model.parameters(), model.parameters(), strict=True):
                    pe.mul_(cfg.ema).add_(pm, alpha=1 - cfg.ema)
        kept = ema_model if ema_model is not None else model
        if log is not None and (step % 20 == 0 or step == total):
            log("policy/loss", step0 + step, loss.item())
        if len(val_sel) and (step % eval_every == 0 or step == total):
            pred = _predict_logits(kept, samples, val_sel).argmax(axis=1)
            acc = balanced_accuracy(pred, samples.labels[val_sel], n_actions)
            if log is not None:
                log("policy/balanced_accuracy", step0 + step, acc)
            if acc >= best_acc:  # on a tie the later (longer trained) model
                best_state, best_step, best_acc = copy.deepcopy(kept.state_dict()), step, acc
    model = ema_model if ema_model is not None else model
    if best_state is not None and n_steps is None and cfg.early_stop:
        model.load_state_dict(best_state)
    else:
        best_step = step
    model.to("cpu").eval()
    return model, best_step, (best_acc if best_acc >= 0 else float("nan")), step


def member_seed(seed: int, k: int) -> int:
    """Member k's training seed: member 0 is the single net of `seed`; the others come from (seed, k), so the
    ensembles of two training seeds share no member (with seed + k, seeds 0 and 1 shared two of three nets and
    their runs were not independent)."""
    if k == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed) % 2**32, int(k)]).generate_state(1)[0])


def train_policy(frames80: Sequence[np.ndarray], actions: Sequence[np.ndarray],
                 valid: Sequence[np.ndarray] | None, n_actions: int, cfg: PolicyConfig = PolicyConfig(),
                 seed: int = 0, device: str = "cpu", log: LogFn | None = None, init: TrainedPolicy | None = None,
                 log_prefix: str = "policy", step0: int = 0,
                 unanchored: Sequence[bool] | None = None) -> TrainedPolicy:
    """Behaviour cloning on expert videos: frames80[i] [T+1, 80, 80] uint8, actions[i] [T] int64.

    Samples where `valid[i]` is False (a gap-filled phi, an unsure inferred action) are left out.
    Same seed and thread count -> the same policy. device: where the net trains ("cuda" where CUDA exists, else
    the CPU); the policy comes back on the CPU.
    init: fine-tune this policy's network (vidimit.refine) instead of training fresh weights; its input
    standardisation is kept, so what it learned about the frames still applies, and the decision bias is
    calibrated anew on the new training labels. log_prefix / step0: where the curves go in metrics.jsonl.
    unanchored: per video, True where cfg.distill does not hold the net to `init` (refine's branch labels, which
    are there to change it); None = it holds everywhere.
    """
    import time

    import torch

    t0 = time.perf_counter()
    if n_actions < 2:
        raise ValueError(f"n_actions must be >= 2, got {n_actions}")
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(max(1, min(int(cfg.threads), prev_threads)))
    try:
        samples = _Samples(frames80, actions, valid, n_actions)
        if len(samples.labels) == 0:
            raise ValueError("no valid training samples")
        free = None
        if unanchored is not None:
            if len(unanchored) != samples.n_videos:
                raise ValueError(f"need one unanchored flag per video, got {len(unanchored)} for {samples.n_videos}")
            free = np.asarray(unanchored, bool)[samples.video]
        rng = np.random.default_rng(seed)
        n_val_videos = 0
        if cfg.val_fraction > 0 and samples.n_videos >= 2:
            n_val_videos = min(samples.n_videos - 1, max(1, round(cfg.val_fraction * samples.n_videos)))
        if n_val_videos:
            val_videos = rng.permutation(samples.n_videos)[:n_val_videos]
            is_val = np.isin(samples.video, val_videos)
        elif cfg.val_fraction > 0 and len(samples.labels) >= 20:
            # one video: hold out its last part (a contiguous block, so neighbours do not leak)
            is_val = np.arange(len(samples.labels)) >= round((1 - cfg.val_fraction) * len(samples.labels))
        else:
            is_val = np.zeros(len(samples.labels), bool)
        train_sel = np.nonzero(~is_val)[0]
        val_sel = np.nonzero(is_val)[0]
        weights = class_weights(samples.labels[train_sel], n_actions, cfg.class_balance)
        members, accs = [], []
        steps = 0
        inits: list[nn.Module | None] = [None] * max(1, int(cfg.ensemble))
        if init is not None:
            if init.n_actions != n_actions:
                raise ValueError(f"init policy has {init.n_actions} actions, the data {n_actions}")
            m = init.model
            inits = list(m.members) if isinstance(m, _net_classes()["CnnEnsemble"]) else [m]
        plog = None if log is None else (log if log_prefix == "policy" else _prefixed(log, log_prefix))
        for k, init_k in enumerate(inits):
            member, best_step, best_acc, n = _fit(samples, train_sel, val_sel, n_actions, cfg, member_seed(seed, k),
                                                  weights,
                                                  plog if k == 0 else None, init=init_k, step0=step0,
                                                  device="cuda" if device == "cuda" and torch.cuda.is_available()
                                                  else "cpu",
                                                  unanchored=free)
            members.append(member)
            accs.append(best_acc)
            steps += n
        model: nn.Module = members[0] if len(members) == 1 else _net_classes()["CnnEnsemble"](members)
        if len(members) > 1 and len(val_sel):
            best_acc = balanced_accuracy(_predict_logits(model, samples, val_sel).argmax(axis=1),
                                         samples.labels[val_sel], n_actions)
        if cfg.refit_all and len(val_sel) and len(members) == 1:  # (a single net only)
            all_sel = np.arange(len(samples.labels))
            weights = class_weights(samples.labels, n_actions, cfg.class_balance)
            n_steps = max(1, round(best_step * len(all_sel) / max(1, len(train_sel))))
            model, _, _, steps2 = _fit(samples, all_sel, np.zeros(0, np.int64), n_actions, cfg, seed + 1,
                                       weights, plog, n_steps=n_steps)
            steps += steps2
            train_sel = all_sel
        label_rates = np.bincount(samples.labels[train_sel], minlength=n_actions) / len(train_sel)
        logits = _predict_logits(model, samples, train_sel)
        bias = calibrate_bias(logits, label_rates) if cfg.calibrate else np.zeros(n_actions, np.float32)
        pred = (logits + bias).argmax(axis=1)
        pred_rates = np.bincount(pred, minlength=n_actions) / len(train_sel)
        train_acc = balanced_accuracy(pred, samples.labels[train_sel], n_actions)
        if plog is not None:
            plog("policy/train_balanced_accuracy", step0 + steps, train_acc)
        stats = TrainStats(
            n_train=len(train_sel), n_val=len(val_sel), label_rates=tuple(float(r) for r in label_rates),
            class_weights=tuple(float(w) for w in weights), best_step=int(best_step),
            best_val_balanced_accuracy=float(best_acc), train_balanced_accuracy=float(train_acc),
            predicted_rates=tuple(float(r) for r in pred_rates), bias=tuple(float(b) for b in bias),
            steps=int(steps), seconds=time.perf_counter() - t0,
        )
        return TrainedPolicy(model, bias, cfg, stats)
    finally:
        torch.set_num_threads(prev_threads)


def average_policies(policies: Sequence[TrainedPolicy], frames80: Sequence[np.ndarray],
                     actions: Sequence[np.ndarray], valid: Sequence[np.ndarray] | None) -> TrainedPolicy:
    """One net whose weights are the mean of `policies`' (single nets of one architecture, fine-tuned from one
    clone, as refine's candidates are), its decision bias calibrated anew on these training samples.

    Why: nets trained on the same labels with different noise play within +-4 of each other (BENCHMARKS.md,
    "Session 9"), and a strong clone is one lucky draw among them; fine-tuned copies of one net stay in one basin,
    where the mean of their weights is a net too and averages that noise out (stochastic weight averaging)."""
    import torch

    if not policies:
        raise ValueError("average_policies needs at least one policy")
    if any(_n_members(p.model) != 1 for p in policies):
        raise ValueError("average_policies averages single nets, not ensembles")
    n = policies[0].n_actions
    states = [p.model.state_dict() for p in policies]
    if any(s.keys() != states[0].keys() or p.n_actions != n for s, p in zip(states, policies, strict=True)):
        raise ValueError("average_policies needs nets of one architecture")
    model = copy.deepcopy(policies[0].model)
    mean = {}
    for k, v in states[0].items():
        if torch.is_floating_point(v):
            mean[k] = torch.stack([s[k].to(torch.float64) for s in states]).mean(0).to(v.dtype)
        else:
            mean[k] = v.clone()
    model.load_state_dict(mean)
    model.eval()
    cfg = policies[0].cfg
    samples = _Samples(frames80, actions, valid, n)
    sel = np.arange(len(samples.labels))
    rates = np.bincount(samples.labels, minlength=n) / max(1, len(sel))
    if cfg.calibrate and len(sel):
        bias = calibrate_bias(_predict_logits(model, samples, sel), rates)
    else:
        bias = np.zeros(n, np.float32)
    return TrainedPolicy(model, bias, cfg, policies[0].stats)


def _prefixed(log: LogFn, prefix: str) -> LogFn:
    """`log` with the metrics' leading "policy/" replaced by `prefix/` (fine-tuning curves of another stage)."""
    def out(metric: str, step: int, value: float) -> None:
        log(prefix + metric[len("policy"):] if metric.startswith("policy/") else metric, step, value)

    return out


# What a checkpoint made before a setting existed was trained with (not the setting's default today).
_BEFORE_IT_EXISTED: dict[str, Any] = {"frame_mean": False, "noise_floor": 0.0, "history_drop": 0.0}


def _config_from_dict(d: dict[str, Any]) -> PolicyConfig:
    names = {f.name for f in dataclasses.fields(PolicyConfig)}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names}
    return PolicyConfig(**{**_BEFORE_IT_EXISTED, **kw})


def _n_members(model: nn.Module) -> int:
    members = getattr(model, "members", None)
    return len(members) if members is not None else 1


def save_policy(path: str | Path, trained: TrainedPolicy, meta: dict[str, Any]) -> None:
    """Write a checkpoint atomically. `meta` should hold env_id and env_kwargs (for `vidimit evaluate`)."""
    from vidimit.runs import atomic_torch_save

    m = dict(meta)
    m.setdefault("preprocess_version", PREPROCESS_VERSION)
    ckpt = {
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "preprocess_version": PREPROCESS_VERSION,
        "n_actions": trained.n_actions,
        "config": {**dataclasses.asdict(trained.cfg), "ensemble": _n_members(trained.model)},
        "bias": [float(b) for b in trained.bias],
        "state_dict": trained.model.state_dict(),
        "stats": dataclasses.asdict(trained.stats) if trained.stats is not None else None,
        "meta": m,
    }
    atomic_torch_save(path, ckpt)


def load_policy(path: str | Path) -> tuple[TrainedPolicy, dict[str, Any]]:
    """Read a checkpoint written by `save_policy` -> (policy, meta). InputError if missing, corrupt or incompatible."""
    from vidimit.runs import load_torch_checkpoint

    p = Path(path)
    ckpt = load_torch_checkpoint(p, POLICY_FORMAT, "policy")
    if ckpt.get("format_version") != POLICY_FORMAT_VERSION:
        raise InputError(f"{p}: policy format version {ckpt.get('format_version')} is not "
                         f"{POLICY_FORMAT_VERSION}; retrain it with this vidimit")
    if ckpt.get("preprocess_version") != PREPROCESS_VERSION:
        raise InputError(f"{p}: made with preprocessing version {ckpt.get('preprocess_version')}, this vidimit "
                         f"uses {PREPROCESS_VERSION}; retrain the policy")
    try:
        sd = dict(ckpt["state_dict"])
        # the net's shape is the state dict's (a checkpoint from before ensembles were the default says nothing)
        n_members = len({k.split(".")[1] for k in sd if k.startswith("members.")}) or 1
        cfg = dataclasses.replace(_config_from_dict(ckpt["config"]), ensemble=n_members)
        n_actions = int(ckpt["n_actions"])
        model = build_model(n_actions, cfg)
        for k in [k for k in sd if k.endswith("in_mean") and sd[k].ndim == 0]:  # from before the per-pixel mean
            sd[k] = sd[k].expand(FRAME_SIZE, FRAME_SIZE).clone()
        model.load_state_dict(sd)
        bias = np.asarray(ckpt["bias"], np.float32)
        if bias.shape != (n_actions,):
            raise ValueError(f"bias shape {bias.shape}")
        stats = TrainStats(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in ckpt["stats"].items()}) \
            if ckpt.get("stats") else None
    except Exception as e:
        raise InputError(f"{p}: incompatible policy checkpoint ({type(e).__name__}: {e})") from None
    return TrainedPolicy(model, bias, cfg, stats), dict(ckpt.get("meta") or {})
