"""Refine: improve the cloned CNN policy by playing the env, with no reward and no actions (issue 10).

Behaviour cloning from 10 videos is a ceiling: the clone meets states the expert never showed (it drifted a
little low, a little late) and does not know what to do there. Refine lets the clone play and learns from that
play, using only what `learn` already has: the expert frames and their inferred actions, the env's rendered
frames, the env's own episode ends (terminated = it failed, truncated = it reached the time limit) and, where a
method needs them, the detector on the env's frames, phi, the predictor, the heuristic reward (eq. 1) and the
dynamics f. It never reads the env's reward, its `info`, or truth/.

Methods (`RefineConfig.method`; figures with seeds in BENCHMARKS.md):
- "self_imitation", filtered self-imitation: the policy plays `play_episodes` episodes with a
  little exploration (with probability `explore` a step takes a random other action); the steps that were not
  followed by the episode's termination within `horizon` steps are kept as (frame stack, action taken), and the
  policy is fine-tuned on the expert's samples plus every round's kept steps. A random action that did not
  lead to a crash is evidence for it; a stretch that ended in one is left out.
- "dagger", model-based DAgger: the policy plays; each state it visits is labelled with the action the model
  says the expert would take there, argmin_a |f(phi_t, a) - predictor's next phi| (the inference of
  vidimit.inference, with the predictor's expert-like next phi in place of an observed one; an f with an action
  history (input lag) is given the actions the policy took before, as in play they are known); labels whose
  margin is under `dagger_min_margin` are left out; the data are aggregated and the policy fine-tuned on them.
- "branch" (the default), self-imitation with counterfactual branches at the failures: the policy plays
  `play_episodes` greedy episodes; refine keeps a copy of the env (`copy.deepcopy`) every `branch_stride` steps, and
  where an episode ends in its termination at step T, each kept step t of the last `horizon` is replayed from its
  copy with each other action (in the policy's own order of preference) and the policy then plays on; an action
  after which the episode survives to T + `horizon` (or to its limit) is kept as the label of state t: there it did
  better than what the policy did. Going back from T, branching stops at the first step after a label from which
  no action survives (`branch_span` "last"): the labels are the failure's last chances. The policy is fine-tuned
  on the expert's samples, the greedy play's steps that self-imitation keeps, and every round's branch labels
  (each counted `branch_weight` times: a clone fails in few places). The labels carry what neither the videos nor
  the clone have (which action avoids a failure, from the env's own episode end); the kept play anchors the
  policy's own states around them (the labels alone, without it, lowered Catcher's clone: BENCHMARKS.md,
  "Session 10"). An env that cannot be deep-copied is replayed from its seed
  with the actions taken (those steps count in the budget); one whose replay does not reproduce the episode's frames
  is not branched (`branch_skipped` in the round's row).

Selection: every candidate (the clone first, then one per round) plays the same `select_episodes` greedy
episodes, on seeds of their own (`selection_seeds`: from `seed_base` up, never an evaluation seed below it),
and the one with the longest mean episode is kept (ties: the higher mean estimated reward; ties again: the
earlier one, so the clone unless something beat it), but only if its lengths beat the best so far's on the
same seeds by `promote_z` standard errors of the paired difference: the best of several candidates scored on
20 noisy episodes is often only the luckiest. After the rounds the last candidate, which no score chose, gets one
planned comparison with the kept one and replaces it if it beats it by `final_z`. Rounds fine-tune the best
policy so far (`play_from`). Episode length
is what a failure-ends-the-episode game rewards and the only outcome refine may see; the estimated reward
(how expert-like the motion is) ranks candidates that all reach the time limit.

Confirmation (`confirm_episodes`, 20 by default; 0 = off): after the rounds, the best-looking candidate that was not
kept (by its selection score) and the kept one play `confirm_episodes` FRESH seeds (`confirm_seeds`), and the
runner-up replaces the kept one if its lengths there beat the kept one's by `confirm_z` standard errors of the
paired difference. The fresh seeds carry neither the winner's curse of the selection episodes nor the kept one's
luck on them (a clone that drew easy selection seeds keeps every round out); only one comparison is made, so no
threshold has to cover five. It plays as many pairs as the remaining budget allows (worst case), and is skipped
below 5. On since session 25: with the grey-level correction, Flapper seed 0's round 1 beat the clone on the 20
selection episodes (982.25 against 869.6 steps, z +2.02) and played 699.6 on 18 fresh ones, where round 2 played
965.4 (z +3.62): round 2 is kept, 120.80 on the 50 evaluation episodes against round 1's 111.98. At seeds 1 / 2 it
keeps the clone, as before, and at Catcher seed 0 it swaps round 4 (27.72) for round 5 (28.48); it costs
~30,000-38,000 env steps (BENCHMARKS.md, "Session 25"; off, at three seeds of both games in session 16, it had
changed nothing). Where neither the kept one nor the runner-up is the clone (both are rounds), the clone plays the
same fresh seeds too (`confirm_clone`, since session 27; only if 5 triples fit the budget, else the two-way
confirmation) and replaces the one the runner-up's comparison chose if it beats THAT one there by `confirm_z`: the
selection seeds' luck, or a looser final_z, can keep a round that plays below the clone, and this is the one
comparison that can take it back (BENCHMARKS.md, "Session 27").

Lives (`marks`): a game that ends on its last life shows refine only that one failure; vidimit.marks finds
the lives the frames draw (from the env's own episode ends, knowing nothing of the game), and each life lost
before the end is treated as a failure too.

Budget: `env_steps` counts every env step refine takes (play and selection). A round starts only if its
worst case (all its episodes to the limit) still fits, so refine never exceeds it, except that while the kept
policy still fails often (in `extend_failures` of the episodes that did not choose it) the budget grows, up to
`extend_to` x env_steps (RefineConfig).

Where episodes play: one process, or worker processes (`refine_policy(engine=..., env_maker=...)`, learn's
--workers). Each episode is one `run_episode(EpisodeTask)`, which depends on its task alone: its seed, its
exploration stream (`episode_rng`), its own copy of the signals, and its own env (a worker makes one from the
EnvMaker and keeps it; an env's `reset(seed=...)` is trusted to set it wholly, which replaying from a seed assumes
too). A "branch" episode is branched in the same call, where its env copies are (they do not travel), as a
BranchTrace that the round then charges to the budget in episode order: the result is the one-process result.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vidimit.errors import InputError
from vidimit.frames import STACK, FrameStacker, preprocess
from vidimit.marks import Band, episode_marks, find_band
from vidimit.policy import TrainedPolicy, train_policy
from vidimit.reward import RewardConfig, heuristic_reward, reward_dims

METHODS = ("self_imitation", "dagger", "branch")
PLAYERS = ("best", "latest")
SPANS = ("last", "all")
TESTS = ("sign_flip", "z")
# one training seed's block of episode seeds, from RefineConfig.seed_base + _SEED_BLOCK * (seed % 1000): selection
# at +0, round r's play at +_PLAY_OFFSET + r * play_episodes, the confirmation at +_CONFIRM_OFFSET
_SEED_BLOCK = 10_000
_PLAY_OFFSET = 1_000
_CONFIRM_OFFSET = 5_000
LogFn = Callable[[str, int, float], None]


@dataclass(frozen=True)
class RefineConfig:
    """Refine settings. The defaults fit the issue's budgets: <= 170,000 env steps (with the explorer's 20,000-30,000,
    under 200,000 in all) and ~5-6 min on 2 CPU cores for 1000-step episodes; shorter episodes cost less.

    method "branch", not "self_imitation" (session 10, every candidate evaluated on 50 episodes at the same three
    training seeds; BENCHMARKS.md, "Session 10"): on Catcher its rounds beat the clone (round 4: 21.82 / 24.02 /
    23.24 against 16.66 / 18.78 / 16.90) where self-imitation's did not, and refine kept round 3 at seed 0 (21.94);
    on Flapper its rounds play about as self-imitation's (below the clone), and refine keeps the clone.

    rounds 15: the budget, not the count, ends refine (170,000 env steps fit 3 rounds of Flapper and 4 of Catcher,
    as with the earlier 5), so `--refine-steps N` alone buys more rounds: on Catcher rounds keep improving past the
    4th (seed 1 with 400,000 steps: round 4 24.02, round 9 27.24, round 10 25.08 on 50 episodes against the clone's
    18.78; BENCHMARKS.md, "Session 11"). Rounds that play worse on refine's own episodes are not kept.

    env_steps: the whole env-step budget of refine (play + selection); 0 turns refine off.
    rounds: at most this many play-and-fine-tune rounds (fewer when the budget runs out).
    play_episodes / select_episodes: episodes per round that are played for data / to score a candidate.
    signal_episodes: the first this many selection episodes also run the detector and the predictor for the
    estimated reward (the tie-break and a curve; the detector costs more than the policy and the env together).
    explore: per-step probability of a random other action while playing for data (never in selection; not in
    "branch", whose play is greedy unless branch_noise: its failures to branch from are the policy's own).
    branch_noise: "branch"'s play takes a random other action with this probability per step; the explored steps
    are never imitated, and that play no longer counts as the policy's failures (extend_to). The thought (noise
    injection, as in DART): a greedy Flapper clone fails in 2-4 of 20 episodes, so a round finds 0-13 labels, and
    random actions make failures common, whose branches label recoveries. 0, measured (session 18; BENCHMARKS.md,
    "Session 18"; session 15's clones, seeds and budget): with 0.005 Flapper's rounds find 30-57 labels each and
    play worse (seed 0: 81.19-101.37 against the clone's 117.50; refine keeps the clone / round 2 120.75 / round 5
    117.36 against the clones' 117.50 / 122.99 / 122.39), Catcher keeps 27.62 / 27.92 / 27.26 against 29.64 /
    28.34 / 28.60: recoveries from states greedy play never reaches, counted branch_weight times, pull the policy
    off its own.
    horizon: K, the steps before a termination that self-imitation drops (the fatal mistake lies in them); for
    "branch", the steps before a termination that are branched from, and how far past it a branch must survive.
    branch_stride / branch_weight: "branch"'s steps between two env copies, and the weight of each of its labels.
    branch_span: which of a failure's branch points are labelled. "last": going back from the failure, the points
    are branched until, after one that got a label, one where no action survives: only the failure's last chances,
    the run of rescuable steps that ends at the latest one. "all": every point of the `horizon` (before session 15).
    A rescue that lies before a point where nothing helps is a change of the whole route, not a correction (a flap
    20 steps before Flapper's crash): of the clone's labels at Flapper seed 0, 31% were the scripted expert's
    action with "all" and 50% with "last", with Catcher's 87% unchanged (all but 4 of 218 labels kept); fewer
    branches also leave more of the budget to play (BENCHMARKS.md, "Session 15").
    epochs: fine-tuning passes per round over the training samples (expert + kept); lr: its Adam rate, cosine.
    max_episode_steps: cap on an episode; None = the env's time limit, or the longest expert video if it has none.
    seed_base: play and selection episodes use seeds from here up (evaluation uses seeds below it).
    confirm_episodes / confirm_z: the confirmation of the runner-up on fresh seeds (module docstring); 0 = off.
    confirm_clone: where the kept one and the runner-up are both rounds, the clone plays the confirmation's seeds
    too and is kept if it beats the one chosen there by confirm_z. It shares the budget (a third of it each, so at
    Flapper seed 0 12 pairs instead of 18). Measured in session 27 (BENCHMARKS.md, "Session 27") on session 25 /
    26's runs: it changes no kept policy (Flapper seed 0 keeps round 2 under "z", clone 903.9 against its 948.2 on
    12 fresh episodes; under "sign_flip" round 3 stays, clone 895.2 against 876.6 on 11, z +0.23, although it
    plays 6.58 below the clone on 200 episodes: 11 pairs cannot see that either; Catcher seeds 0-2 keep the same
    rounds, the clone 512-579 steps against their 946-965, for 10,200-11,600 env steps more). On by default as a
    guard that can only fall back to the clone; off for a run made before it.
    play_from: "best", each round plays and fine-tunes the best policy so far; "latest", the newest candidate
    (DAgger's on-policy data, whether or not it was promoted).
    final_z: after the rounds, the last candidate (the one fine-tuned on the most play, chosen before any score)
    replaces the kept one if its lengths beat the kept one's on the selection seeds by this many standard errors of
    the paired difference; 0 = off. One comparison planned in advance, so it needs no margin against the luckiest
    of several. 1 (session 11; BENCHMARKS.md, "Session 11"): on session 10's candidates (every one evaluated on 50
    episodes) it keeps Catcher's round 4 at seeds 1 / 2 (24.02 / 23.24 against the clones' 18.78 / 16.90; selection
    z +1.70 / +1.40, under promote_z), changes nothing at Catcher seed 0 and Flapper seeds 0 / 2, and at Flapper
    seed 1 keeps round 3 (119.30 against the clone's 122.99, z +1.64).
    extend_to / extend_failures: when a round no longer fits env_steps but the kept policy still ends at least
    extend_failures of its episodes in the env's termination, refine goes on, up to extend_to x env_steps, for as
    long as that stays true; a policy that rarely fails stops at env_steps. "Its episodes" are every one it played
    that did not choose it: the clone's selection and play episodes, a promoted candidate's play on fresh seeds
    (until it has played, the estimate before it stands); its own selection lengths are the luckiest of several
    and flatter it. A clone that fails often has the most left to learn from play, and a budget sized for one
    that rarely fails stops it early: Catcher's clones end 16-18 of 20 selection episodes in failure and its rounds
    were still climbing at 400,000 steps (BENCHMARKS.md, "Session 11"), where Flapper's clones fail in 10-15% of
    their episodes and its rounds do not beat them (sessions 8-12), so Flapper keeps its <= 200,000 env steps.
    1/3, not 1/2: Catcher's refined policies fail in 40-70% of their episodes, so 20 of them can dip under 1/2 by
    chance and stop refine (seed 2's round 7 play: 9 of 20). BENCHMARKS.md, "Session 13".
    marks: look for a lives counter in the frames (vidimit.marks: rows of the input that change for good at the
    end of the failed episodes, and the same number of times before it, each in 80% of them) and treat each life
    lost before the end like the termination: the `horizon` steps before it are not imitated, and "branch"
    branches there (a branch survives if no life is lost within `horizon` steps past the mark). Refine sees a game
    with lives only at its last one, so without this the steps that lost the earlier ones are imitated as good
    play. On (session 14;
    BENCHMARKS.md, "Session 14"): Catcher at 170,000 steps, seeds 0 / 1 / 2, 25.40 / 24.34 / 25.50 against
    22.96 / 21.28 / 23.96 without it (the clones 18.58 / 18.38 / 17.58, 50 episodes); no effect where none is found
    (Flapper: no band, refine bit-identical).
    play_share: at most this x the expert's samples of the kept play (not the branch labels) in each fine-tuning,
    thinned at random (`cap_play`); 0 = all of it, which grows with every round (Flapper: ~18,000 a round against
    the expert's 10,000). 0, measured (session 16; BENCHMARKS.md, "Session 16"): with 1 the rounds play worse on
    both games, at the same clones, seeds and budget (170,000, extend_to 1): Flapper's ten rounds average 113.98
    against 118.92 (seed 0: 114.59 / 105.99 / 99.63 / 101.03 against 122.23 / 112.67 / 113.49), Catcher keeps
    29.76 / 18.38 (the clone) / 17.58 (the clone) against 29.64 / 28.34 / 28.60. Our reading (untested further): the
    policy's own play anchors it against the pull of the few heavy labels, which grows as the play is thinned.
    anchor: each fine-tuning also matches the logits of the net it starts from (KL(init || net) x anchor on every
    batch; PolicyConfig.distill), the issue's "penalty that keeps it close to the clone": the hard labels of the
    kept play (the policy's own greedy choices) make a net ever surer, and how sure the clone was, which no hard
    label carries, drifts; with the KL term it is kept, while a branch label, which contradicts the net, still
    wins at its state where anchor <= its class weight (PolicyConfig.distill). 0, measured (session 17;
    BENCHMARKS.md, "Session 17"; same clones, seeds and budget as session 15): with 1 Flapper's rounds average
    120.47 against 118.92 (within noise; seed 0's round 1 124.09, but 5 crashes in its 20 selection episodes
    against the clone's 3, so the clone is kept), and what refine keeps only gets worse: Flapper seed 1 promotes
    round 3 by final_z (119.88 against the clone's 122.99), Catcher keeps 27.80 / 26.62 / 29.70 against 29.64 /
    28.34 / 28.60 (at seeds 0 / 1 one round fewer fits the budget).
    anchor_at: where anchor holds. "all": every sample. "play": every sample but the branch labels, so a label
    changes the net at its own state while the KL term holds the behaviour of the net the round starts from
    everywhere else: one round's full fine-tuning moves a Flapper policy by +-9 whatever its labels (session 27),
    and this is the fine-tuning that changes least away from the failures. "all", measured (session 28;
    BENCHMARKS.md, "Session 28", anchor 5): on Flapper the anchored rounds play closer to their clone (the first
    round's fine-tuning, two training seeds: 122.77 / 121.45 and 120.76 / 116.84 at clones of 121.83 and 115.56,
    where the full one gives 111.98 / 114.82 and 120.25 / 114.63), but what refine keeps is within noise of the
    default (seeds 0 / 1 / 2: 122.77 / 120.53 / 115.56 against 120.80 / 120.98 / 115.56), and on Catcher, whose
    rounds must move the clone far, it climbs more slowly and keeps less at every seed (27.30 / 27.10 / 27.78
    against 28.48 / 28.50 / 29.46).
    promote_z: a candidate replaces the best so far only if its episode lengths beat the best's on the same
    selection seeds by this many standard errors of the paired difference (`paired_z`); 0 = the better
    Score.key() alone. 2, against the winner's curse of 20 noisy episodes: on Catcher it keeps the clone where
    no candidate is clearly better (refined >= clone at seeds 0/1/2; the plain rule kept lucky rounds that
    evaluated below the clone at seeds 0 and 2), and on Flapper it plays as the plain rule did (seed 1: 115.20
    against 115.01, seeds 0 and 2 the same rounds kept). BENCHMARKS.md, "Session 6". Candidates whose lengths
    tie are not told apart by it.
    test: how promote_z, final_z and confirm_z are judged. "z": the paired z reaches them. "sign_flip": the exact
    one-sided p of a paired sign-flip test (`paired_p`) is at most the normal tail each z stands for (`z_level`:
    z 2 -> 0.023, 1 -> 0.159, 0.5 -> 0.309); most Flapper selection pairs tie at the time limit, and there the
    normal tail overstates a few unequal pairs (5 of 7 in favour: z +2.02, exact p 0.031). "z", measured (session
    26; BENCHMARKS.md, "Session 26"): on Flapper seed 0 "sign_flip" refuses round 1 (the promotion the confirmation
    undid), but then promotes round 3 by final_z (z 1.71, p 0.094), which the confirmation, judging only the
    runner-up, keeps: 108.99 (55 crashes) on 200 fresh episodes against "z"'s round 2 119.44 (20) and the clone's
    115.57 (30). Every comparison's p is in refine.json either way.
    """

    method: str = "branch"
    env_steps: int = 170_000
    rounds: int = 15
    play_episodes: int = 20
    select_episodes: int = 20
    signal_episodes: int = 5  # of the selection episodes, those that also measure the estimated reward
    explore: float = 0.03
    horizon: int = 30
    epochs: float = 2.0
    lr: float = 3e-4
    aggregate: bool = True  # train on every round's play (else only the latest round's)
    dagger_min_margin: float = 0.5  # phi units, as inference confidence
    branch_stride: int = 2  # "branch": steps between two env copies (branch points) in play
    branch_weight: int = 10  # "branch": how many times each branch label counts in the fine-tuning
    branch_span: str = "last"  # "branch": "last" = only the last run of rescuable steps before a failure; "all"
    max_episode_steps: int | None = None
    seed_base: int = 100_000
    promote_z: float = 2.0
    confirm_episodes: int = 20  # 0 = off; else at most this many fresh paired episodes (see the module docstring)
    confirm_z: float = 0.5
    confirm_clone: bool = True  # the clone plays the confirmation too when both others are rounds (docstring)
    threads: int = 1
    play_from: str = "best"  # "best": each round plays and fine-tunes the best so far; "latest": the newest candidate
    final_z: float = 1.0  # > 0: after the rounds the last candidate replaces the kept one if it beats it by this z
    extend_to: float = 3.0  # the budget may grow to this x env_steps while the kept policy fails often; 1 = off
    extend_failures: float = 1 / 3  # "often": at least this fraction of its episodes end in termination
    marks: bool = True  # find a lives counter in the frames (vidimit.marks); treat each lost life as a failure
    play_share: float = 0.0  # > 0: the kept play's samples in a fine-tuning, at most this x the expert's; 0 = all
    anchor: float = 0.0  # > 0: each fine-tuning also matches the net it starts from (KL, this weight); 0 = off
    anchor_at: str = "all"  # where anchor holds: "all" samples, or "play" (all but the branch labels; docstring)
    branch_noise: float = 0.0  # "branch": per-step probability of a random other action in play; 0 = greedy
    test: str = "z"  # how promote_z / final_z / confirm_z are judged: "z" (the normal z) or "sign_flip" (exact p)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InputError(f"refine method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.branch_span not in SPANS:
            raise InputError(f"refine branch_span must be one of {', '.join(SPANS)}, got {self.branch_span!r}")
        if self.test not in TESTS:
            raise InputError(f"refine test must be one of {', '.join(TESTS)}, got {self.test!r}")
        if self.play_from not in PLAYERS:
            raise InputError(f"refine play_from must be one of {', '.join(PLAYERS)}, got {self.play_from!r}")
        if self.env_steps < 0:
            raise InputError(f"--refine-steps must be >= 0, got {self.env_steps}")
        if self.rounds < 0 or self.play_episodes < 1 or self.select_episodes < 1:
            raise InputError("refine needs rounds >= 0, play_episodes >= 1 and select_episodes >= 1")
        if not 0.0 <= self.explore < 1.0:
            raise InputError(f"refine explore must be in [0, 1), got {self.explore}")
        if self.horizon < 0 or self.epochs <= 0 or self.lr <= 0:
            raise InputError("refine needs horizon >= 0, epochs > 0 and lr > 0")
        if self.final_z < 0:
            raise InputError(f"refine final_z must be >= 0 (0 = off), got {self.final_z}")
        if self.extend_to < 1:
            raise InputError(f"refine extend_to must be >= 1 (1 = off), got {self.extend_to}")
        if not 0 < self.extend_failures <= 1:
            raise InputError(f"refine extend_failures must be in (0, 1], got {self.extend_failures}")
        if self.promote_z < 0:
            raise InputError(f"refine promote_z must be >= 0, got {self.promote_z}")
        if not 0.0 <= self.branch_noise < 1.0:
            raise InputError(f"refine branch_noise must be in [0, 1) (0 = greedy play), got {self.branch_noise}")
        if self.anchor < 0:
            raise InputError(f"refine anchor must be >= 0 (0 = off), got {self.anchor}")
        if self.anchor_at not in ("all", "play"):
            raise InputError(f"refine anchor_at must be 'all' or 'play', got {self.anchor_at!r}")
        if self.play_share < 0:
            raise InputError(f"refine play_share must be >= 0 (0 = no cap), got {self.play_share}")
        if self.branch_stride < 1 or self.branch_weight < 1:
            raise InputError("refine needs branch_stride >= 1 and branch_weight >= 1")
        if self.confirm_episodes < 0:
            raise InputError(f"refine confirm_episodes must be >= 0, got {self.confirm_episodes}")
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise InputError(f"refine max_episode_steps must be >= 1, got {self.max_episode_steps}")
        # the seed layout of one training seed's block (selection_seeds, play_seeds, confirm_seeds): the three
        # kinds of episodes must not share a seed, or a candidate would be scored on what it was trained on
        if self.select_episodes > _PLAY_OFFSET:
            raise InputError(f"refine select_episodes must be <= {_PLAY_OFFSET}, got {self.select_episodes}")
        if (self.rounds + 1) * self.play_episodes > _CONFIRM_OFFSET - _PLAY_OFFSET:
            raise InputError(f"refine needs (rounds + 1) x play_episodes <= {_CONFIRM_OFFSET - _PLAY_OFFSET}, "
                             f"got ({self.rounds} + 1) x {self.play_episodes}")
        if self.confirm_episodes > _SEED_BLOCK - _CONFIRM_OFFSET:
            raise InputError(f"refine confirm_episodes must be <= {_SEED_BLOCK - _CONFIRM_OFFSET}, "
                             f"got {self.confirm_episodes}")


@dataclass
class Signals:
    """What refine may observe beyond the frames: the detector on the env's frames, phi, the predictor and eq. 1,
    and (for DAgger) the dynamics f. The same chain as `vidimit.explorer.EstimatedRewardEnv`, one frame at a time.

    detector: vidimit.detectors Detector; online_phi: vidimit.phi.OnlinePhi; predictor: vidimit.predictor.Predictor
    (context "frame"); phi_names: phi's component names; dynamics: vidimit.dynamics.Dynamics or None.
    """

    detector: Any
    online_phi: Any
    predictor: Any
    phi_names: tuple[str, ...]
    reward: RewardConfig = field(default_factory=RewardConfig)
    dynamics: Any = None

    def __post_init__(self) -> None:
        self._dims = reward_dims(self.phi_names, self.reward)

    def reset(self, frame_rgb: np.ndarray, frame80: np.ndarray) -> None:
        """The episode's first frame: phi_0 and the predictor's phi_1."""
        self.detector.reset()
        self.online_phi.reset()
        self.predictor.reset()
        self._observe(frame_rgb, first=True)
        self.pred_next = self.predictor.step(self.phi, frame80)

    def _observe(self, frame_rgb: np.ndarray, first: bool) -> bool:
        det = self.detector.detect(frame_rgb)
        self.phi = np.asarray(self.online_phi.update(det), np.float32)
        found = bool(det.found)
        self.filled = bool(getattr(self.online_phi, "last_filled", not found)) or first
        return found

    def label(self, prev_actions: Sequence[int] = ()) -> tuple[int, float]:
        """(the action f says leads from phi_t closest to the predictor's expert-like phi_{t+1}, its margin);
        margin -1 where phi_t is gap-filled (no label). prev_actions: the actions taken before, a_{t-1} first; an f
        with an action history (input lag) reads the last `history` of them (-1 = before the episode's start)."""
        if self.dynamics is None:
            raise ValueError("Signals.label needs the dynamics f")
        H = int(getattr(self.dynamics, "history", 0))
        prev = None
        if H:
            p = [int(a) for a in list(prev_actions)[:H]]
            prev = np.asarray([p + [-1] * (H - len(p))], np.int64)
        pred = self.dynamics.predict_all(self.phi[None], prev)[0]  # [n_actions, D]
        err = np.linalg.norm(pred - self.pred_next[None, :], axis=1)
        order = np.argsort(err, kind="stable")
        margin = float(err[order[1]] - err[order[0]]) if len(err) > 1 else float("inf")
        return int(order[0]), (-1.0 if self.filled else margin)

    def step(self, frame_rgb: np.ndarray, frame80: np.ndarray) -> float:
        """Frame t+1 arrived: r_t of eq. 1 (0 where the detector missed the agent), then the next prediction."""
        found = self._observe(frame_rgb, first=False)
        d = self._dims
        r = float(heuristic_reward(self.pred_next[d], self.phi[d], self.reward)) if found else 0.0
        self.pred_next = self.predictor.step(self.phi, frame80)
        return r


@dataclass(frozen=True)
class Episode:
    """One played episode. frames80: [T+1, 80, 80] uint8 (frame t before action t); actions: [T] taken;
    est_reward: [T] eq. 1 (None without signals); labels / margins: [T] DAgger labels (None unless asked)."""

    seed: int
    frames80: np.ndarray | None
    actions: np.ndarray
    terminated: bool
    est_reward: np.ndarray | None = None
    labels: np.ndarray | None = None
    margins: np.ndarray | None = None
    snapshots: tuple[tuple[int, Any], ...] = ()  # (t, a copy of the env before action t), the latest ones
    marks: tuple[int, ...] = ()  # frames where a life went out before the end (vidimit.marks): failures too
    explored: np.ndarray | None = None  # [T] bool: the steps whose action was the random one (explore > 0)
    mark_snapshots: tuple[tuple[int, tuple[tuple[int, Any], ...]], ...] = ()  # (mark, the snapshots before it)

    @property
    def length(self) -> int:
        return len(self.actions)

    def kept(self, horizon: int) -> np.ndarray:
        """[T] bool: the steps not followed by a failure (the termination, or a mark) within `horizon` steps."""
        keep = np.ones(self.length, bool)
        if self.terminated:
            keep[max(0, self.length - horizon):] = False
        for m in self.marks:  # frame m shows the loss: actions m - horizon .. m - 1 led to it
            keep[max(0, m - horizon):m] = False
        return keep


def render_frame(env: Any) -> np.ndarray:
    """The env's rgb_array frame as uint8 [H, W, 3] (as vidimit.explorer.render_rgb)."""
    from vidimit.explorer import render_rgb

    return render_rgb(env, getattr(getattr(env, "spec", None), "id", "") or "")


def play_episode(policy: TrainedPolicy, env: Any, seed: int, max_steps: int, explore: float = 0.0,
                 rng: np.random.Generator | None = None, signals: Signals | None = None, dagger: bool = False,
                 keep_frames: bool = True, budget: int | None = None, snapshot_every: int = 0,
                 snapshot_keep: int = 0, band: Band | None = None) -> Episode:
    """One episode from `env.reset(seed=seed)`: greedy on the policy's calibrated logits, except that with
    probability `explore` a step takes a uniformly random other action. Reads only the rendered frames and the
    env's terminated / truncated flags (its reward and info are discarded). `budget`: stop after this many steps
    even if the episode goes on (it then counts as not terminated). snapshot_every > 0: keep a copy of the env
    (before the step's action) every that many steps, the latest `snapshot_keep` of them ("branch"); none where
    the env cannot be deep-copied. band: a lives counter (vidimit.marks): the episode's marks are found, and with
    snapshots, the snapshots before each mark are kept too (needs keep_frames)."""
    n = int(policy.n_actions)
    env.reset(seed=int(seed))
    frame = render_frame(env)
    stacker = FrameStacker()
    stack = stacker.reset(frame)
    frames = [stack[-1]] if keep_frames else None
    if signals is not None:
        signals.reset(frame, stack[-1])
    actions, rewards, labels, margins, explored = [], [], [], [], []
    terminated = False
    limit = max_steps if budget is None else min(max_steps, budget)
    snaps: deque[tuple[int, Any]] = deque(maxlen=max(1, snapshot_keep))
    copyable = snapshot_every > 0
    at_change: dict[int, tuple[tuple[int, Any], ...]] = {}  # the snapshots when the band changed (a mark, maybe)
    while len(actions) < limit:
        if copyable and len(actions) % snapshot_every == 0:
            snap = env_copy(env)
            copyable = snap is not None
            if copyable:
                snaps.append((len(actions), snap))
        a = int(policy.act_batch(stack[None])[0])
        flip = explore > 0 and rng is not None and rng.random() < explore
        if flip:
            a = int((a + rng.integers(1, n)) % n)  # a random OTHER action
        explored.append(flip)
        if dagger and signals is not None:
            lab, m = signals.label(actions[::-1])
            labels.append(lab)
            margins.append(m)
        _, _reward, term, trunc, _info = env.step(a)  # the env's reward and info are never used
        actions.append(a)
        frame = render_frame(env)
        stack = stacker.push(frame)
        if frames is not None:
            frames.append(stack[-1])
            if band is not None and copyable and band.changed(frames[-2], frames[-1]):
                at_change[len(actions)] = tuple(snaps)
        if signals is not None:
            rewards.append(signals.step(frame, stack[-1]))
        if term or trunc:
            terminated = bool(term)
            break
    f80 = None if frames is None else np.stack(frames)
    marks = episode_marks(f80, terminated, band) if f80 is not None else ()
    return Episode(
        seed=int(seed), frames80=f80, actions=np.asarray(actions, np.int64),
        terminated=terminated, est_reward=np.asarray(rewards, np.float32) if signals is not None else None,
        labels=np.asarray(labels, np.int64) if dagger and signals is not None else None,
        margins=np.asarray(margins, np.float32) if dagger and signals is not None else None,
        snapshots=tuple(snaps) if copyable else (), marks=marks, explored=np.asarray(explored, bool),
        mark_snapshots=tuple((m, at_change[m]) for m in marks if m in at_change and copyable),
    )


def env_copy(env: Any) -> Any | None:
    """A copy of the env to branch from: vidimit's games and most pure-Python envs deep-copy (their random
    generator with them); None where the env holds something that cannot be copied (then branches replay)."""
    try:
        return copy.deepcopy(env)
    except Exception:  # any failure to copy means: replay from the seed instead
        return None


def stack_at(frames80: np.ndarray, t: int) -> np.ndarray:
    """The policy's input at step t of a played episode: frames t-3..t, the first repeated before the start."""
    idx = np.clip(np.arange(t - STACK + 1, t + 1), 0, None)
    return np.ascontiguousarray(frames80[idx])


def _play_on(policy: TrainedPolicy, env: Any, stack: np.ndarray, first: int, steps: int,
             band: Band | None = None) -> tuple[bool, int]:
    """From the env's current state (the policy's input `stack`): take `first`, then greedy play for at most
    `steps` steps in all. -> (it did not end in the env's termination, nor lose a life where `band` is given (its
    band changed from the stack's last frame), steps taken)."""
    stacker = FrameStacker.from_stack(stack)
    ref = stack[-1]
    a = int(first)
    for k in range(steps):
        _, _reward, term, trunc, _info = env.step(a)  # the env's reward and info are never used
        if term:
            return False, k + 1
        if trunc and band is None:  # no frame needed: nothing is played after the time limit
            return True, k + 1
        st = stacker.push(render_frame(env))
        if band is not None and band.changed(ref, st[-1]):  # a life lost on the last step counts too
            return False, k + 1
        if trunc:
            return True, k + 1
        a = int(policy.act_batch(st[None])[0])
    return True, steps


@dataclass
class BranchTrace:
    """One episode's branching as it went, so a budget can be applied afterwards: `cut(budget)` is exactly what
    branching with that budget gives (`branch_labels`), for any budget up to the one the trace was made with.
    An episode branched in a worker process (refine's rounds over vidimit.parallel) does not know what the
    episodes before it spend; the parent cuts the traces in episode order, as one process would have branched
    them. checks: at each budget check, (the steps the next try needs in all, labels before it, spent before it,
    counts before it); a branching stopped by its budget ends on the check that stopped it."""

    labels: list[tuple[int, int]]
    spent: int
    counts: dict[str, int]
    checks: list[tuple[int, int, int, dict[str, int]]]

    def cut(self, budget: int) -> tuple[list[tuple[int, int]], int, dict[str, int]]:
        for need, n, spent, counts in self.checks:
            if need > budget:
                return self.labels[:n], spent, dict(counts)
        return list(self.labels), self.spent, dict(self.counts)


def branch_labels(policy: TrainedPolicy, env: Any, episode: Episode, limit: int, horizon: int, stride: int,
                  budget: int, band: Band | None = None, span: str = "last"
                  ) -> tuple[list[tuple[int, int]], int, dict[str, int]]:
    """The "branch" labels of one played episode (module docstring): [(t, the action that survived)], the env
    steps spent (never more than `budget`), and counts (branched steps, tries, skipped for a replay that did not
    match, marks branched); `branch_trace` cut at `budget`."""
    return branch_trace(policy, env, episode, limit, horizon, stride, budget, band, span).cut(budget)


def branch_trace(policy: TrainedPolicy, env: Any, episode: Episode, limit: int, horizon: int, stride: int,
                 budget: int | None = None, band: Band | None = None, span: str = "last") -> BranchTrace:
    """Branch one played episode (`branch_labels`), stopping at the first try that `budget` (None: none) cannot pay for,
    and recording every budget check (BranchTrace). At the episode's termination, works from `episode.snapshots`,
    else by replaying `env` from the episode's seed with the actions it took. With a `band`, each of the
    episode's marks (a life lost, vidimit.marks) is branched as well, from the snapshots kept before it (in an
    env that cannot be copied, replayed from the seed like a termination: mid-episode, so each try costs the
    steps up to it), an action surviving if the band does not change again within `horizon` steps past the mark.
    span "last": going back from the failure, branching stops at the first branch point after a labelled one where no
    action survives: the labels are the last run of rescuable steps (the failure's last chances), not the earlier,
    separate rescues that change the whole route (RefineConfig.branch_span); "all": every branch point."""
    counts = {"points": 0, "tries": 0, "skipped": 0, "marks": 0}
    labels: list[tuple[int, int]] = []
    checks: list[tuple[int, int, int, dict[str, int]]] = []
    spent = 0
    if episode.frames80 is None:
        return BranchTrace(labels, spent, counts, checks)
    T = episode.length
    events: list[tuple[int, dict[int, Any], Band | None]] = []  # (the failure's frame, snapshots, band to watch)
    if episode.terminated:
        events.append((T, dict(episode.snapshots), None))
    if band is not None:
        if episode.snapshots:
            events += [(m, dict(sn), band) for m, sn in sorted(episode.mark_snapshots, reverse=True)]
        else:  # the env could not be copied: every mark is replayed from the seed
            events += [(m, {}, band) for m in sorted(episode.marks, reverse=True)]
    for fail_t, snaps, watch in events:
        end = min(limit, fail_t + horizon)
        points = [t for t in range(max(0, fail_t - horizon), fail_t) if t % stride == 0]
        if watch is not None:
            counts["marks"] += 1
            if snaps:  # only the points whose copies were kept before the mark (none kept: all are replayed)
                points = [t for t in points if t in snaps]
        found = False  # this failure has a label
        for t in reversed(points):  # from the last chance back
            stack = stack_at(episode.frames80, t)
            order = np.argsort(-policy.logits(stack[None])[0], kind="stable")
            alts = [int(a) for a in order if int(a) != int(episode.actions[t])]
            counts["points"] += 1
            saved = False
            for alt in alts:
                replay = 0 if t in snaps else t
                need = spent + replay + (end - t)
                checks.append((need, len(labels), spent, dict(counts)))
                if budget is not None and need > budget:
                    return BranchTrace(labels, spent, counts, checks)
                if t in snaps:
                    branch = copy.deepcopy(snaps[t])
                else:
                    branch = env
                    branch.reset(seed=int(episode.seed))
                    for a in episode.actions[:t]:
                        branch.step(int(a))
                    spent += t
                    if not np.array_equal(preprocess(render_frame(branch)), episode.frames80[t]):
                        counts["skipped"] += 1  # the env does not replay: no branch can be trusted
                        return BranchTrace(labels, spent, counts, checks)
                counts["tries"] += 1
                survived, n = _play_on(policy, branch, stack, alt, end - t, watch)
                spent += n
                if survived:
                    labels.append((t, alt))
                    saved = True
                    break
            if saved:
                found = True
            elif found and span == "last":  # the run of last chances is over
                break
    return BranchTrace(labels, spent, counts, checks)


@dataclass(frozen=True)
class EnvMaker:
    """How to make the env (vidimit.explorer.make_env's id and kwargs): what a worker process gets instead of the
    env object (a pygame env may not pickle, and one that does is megabytes: Flapper's 8 MB), to make its own once."""

    env_id: str
    env_kwargs: tuple[tuple[str, Any], ...] = ()

    def make(self) -> Any:
        from vidimit.explorer import make_env

        return make_env(self.env_id, dict(self.env_kwargs))


_WORKER_ENVS: dict[str, Any] = {}  # in a worker process: EnvMaker -> its env, made by the first task that needs it


def _task_env(env: Any) -> Any:
    if not isinstance(env, EnvMaker):
        return env  # in this process: the caller's env
    key = repr(env)
    if key not in _WORKER_ENVS:
        _WORKER_ENVS[key] = env.make()
    return _WORKER_ENVS[key]


def _worker_env(maker: EnvMaker) -> None:
    """Refine's probe (vidimit.parallel.fails_there): the worker makes its env now and keeps it for the episodes."""
    _task_env(maker)


@dataclass(frozen=True)
class EpisodeTask:
    """One of refine's episodes, as one call of `run_episode` (in this process or a worker): everything it
    depends on is in it, its exploration stream by its key (`episode_rng`), so where it runs cannot change it.
    That holds for an env that `reset(seed=...)` sets wholly, which replaying from a seed assumes as well
    (a branch whose replay does not match is not trusted: `branch_skipped`). branch: (horizon, stride, span,
    the most env steps its branching may spend) for "branch"'s play, None for none."""

    policy: TrainedPolicy
    env: Any  # the env (in this process) or an EnvMaker (a worker's own env)
    seed: int
    max_steps: int
    explore: float = 0.0
    rng_key: tuple[int, int, int] | None = None
    signals: Signals | None = None
    dagger: bool = False
    keep_frames: bool = True
    band: Band | None = None
    branch: tuple[int, int, str, int] | None = None


@dataclass(frozen=True)
class Played:
    """`run_episode`'s result: the episode without its env copies (they stay where it was played), whether it had
    them (branches started from copies, not replays), and its branching (None without)."""

    episode: Episode
    copied: bool
    trace: BranchTrace | None


def run_episode(task: EpisodeTask) -> Played:
    """Play one episode and, for "branch", branch it at once, where its env copies are."""
    env = _task_env(task.env)
    rng = episode_rng(*task.rng_key) if task.rng_key is not None else None
    # The episode observes with its own copy of the signals as refine got them: a detector learns across episodes
    # (the template detector's model of static scenery), so a shared one would make an episode's estimated reward
    # depend on the episodes played before it in the same process, and so on where it plays.
    signals = copy.deepcopy(task.signals)
    trace = None
    if task.branch is not None:
        horizon, stride, span, budget = task.branch
        e = play_episode(task.policy, env, task.seed, task.max_steps, task.explore, rng, snapshot_every=stride,
                         snapshot_keep=horizon // stride + 1, band=task.band)
        # this episode's own steps are spent before any branch of the round
        trace = branch_trace(task.policy, env, e, task.max_steps, horizon, stride, max(0, budget - e.length),
                             task.band, span)
    else:
        e = play_episode(task.policy, env, task.seed, task.max_steps, task.explore, rng, signals,
                         dagger=task.dagger, keep_frames=task.keep_frames, band=task.band)
    return Played(dataclasses.replace(e, snapshots=(), mark_snapshots=()), bool(e.snapshots), trace)


def _branch_new_marks(played: list[Played], eps: list[Episode], tasks: Sequence[EpisodeTask], env: Any,
                      band: Band) -> list[Played]:
    """A round's play that first showed the lives (`band`) was branched at its failures only. An episode played
    without env copies is branched anew here, marks included, by replaying `env` from its seed, as branching after
    the band is known does; one with copies keeps its branching, since it has no copies taken at the marks."""
    out = list(played)
    for k, (e, p, task) in enumerate(zip(eps, played, tasks, strict=True)):
        if e.marks and not p.copied and task.branch is not None:
            horizon, stride, span, bound = task.branch
            out[k] = dataclasses.replace(p, trace=branch_trace(task.policy, env, e, task.max_steps, horizon, stride,
                                                               max(0, bound - e.length), band, span))
    return out


def run_episodes(tasks: Sequence[EpisodeTask], engine: Any = None,
                 each: Callable[[Played], None] | None = None) -> list[Played]:
    """`run_episode` over the tasks, in their order, on `engine` (vidimit.parallel; None: in this process);
    each(played) as each one finishes (refine's progress bar)."""
    from vidimit.parallel import pmap

    return pmap(run_episode, tasks, engine, progress=False,
                each=None if each is None else lambda _i, p: each(p))


def _seed_block(cfg: RefineConfig, seed: int) -> int:
    return cfg.seed_base + _SEED_BLOCK * (int(seed) % 1000)


def selection_seeds(cfg: RefineConfig, seed: int) -> list[int]:
    """The seeds every candidate is scored on: the same for all candidates of a run, disjoint from play's."""
    base = _seed_block(cfg, seed)
    return [base + i for i in range(cfg.select_episodes)]


def episode_rng(seed: int, r: int, i: int) -> np.random.Generator:
    """Round r's play episode i draws its exploration from its own stream, so episodes do not depend on each
    other's length."""
    return np.random.default_rng([int(seed) % (2**32), r, i])


def cap_rng(seed: int, r: int) -> np.random.Generator:
    """Round r's thinning of the kept play (`cap_play`), on a stream no play episode has: numpy's SeedSequence reads
    a 3-word key as [seed, r, i, 0], so a fourth word that is not 0 sets it apart from all of them (the key was
    [seed, r, 7], play episode 7's, which mattered once both draw: branch_noise > 0 with play_share > 0)."""
    return np.random.default_rng([int(seed) % (2**32), r, 1, 0xCA9])


def cap_play(valid: Sequence[np.ndarray], is_label: Sequence[bool], cap: int,
             rng: np.random.Generator) -> list[np.ndarray]:
    """The kept masks with the played samples (not the branch labels) thinned at random to at most `cap`.

    Rounds aggregate their play, so by the third round a Flapper fine-tuning sees ~6x more of the policy's own
    greedy steps than of the expert's; a cap keeps the expert's share whatever the round. The thought was that
    the play drowns the videos and the labels; measured, the rounds play worse with the cap on both games
    (RefineConfig.play_share), so it is off by default.
    """
    out = [np.asarray(v, bool).copy() for v in valid]
    play = [i for i, lab in enumerate(is_label) if not lab]
    counts = [int(out[i].sum()) for i in play]
    total = sum(counts)
    if total <= cap:
        return out
    keep = np.zeros(total, bool)
    keep[rng.choice(total, size=max(0, cap), replace=False)] = True
    at = 0
    for i, c in zip(play, counts, strict=True):
        idx = np.nonzero(out[i])[0]
        out[i][idx[~keep[at:at + c]]] = False
        at += c
    return out


def play_seeds(cfg: RefineConfig, seed: int, round_: int) -> list[int]:
    base = _seed_block(cfg, seed) + _PLAY_OFFSET + round_ * cfg.play_episodes
    return [base + i for i in range(cfg.play_episodes)]


CONFIRM_MIN = 5  # fewer fresh pairs than this cannot tell two candidates apart: the confirmation is skipped


def confirm_pairs(cfg: RefineConfig, left: int, limit: int, players: int) -> int:
    """How many fresh seeds the confirmation can play with `players` policies on each, all to the limit (worst
    case), within the `left` env steps of the budget, up to confirm_episodes."""
    return min(cfg.confirm_episodes, max(0, left) // (players * limit))


def confirm_seeds(cfg: RefineConfig, seed: int) -> list[int]:
    """The confirmation's fresh seeds: disjoint from selection's and from every round's play."""
    base = _seed_block(cfg, seed) + _CONFIRM_OFFSET
    return [base + i for i in range(cfg.confirm_episodes)]


@dataclass(frozen=True)
class Score:
    """A candidate's selection episodes: what refine may judge a policy by."""

    mean_length: float
    terminated: int  # episodes ended by the env's termination (a crash in a game that ends on failure)
    est_reward: float  # mean eq. 1 reward per step (NaN without signals)
    env_steps: int
    lengths: tuple[int, ...] = ()  # per selection episode, in seed order: every candidate plays the same seeds,
    # so a later analysis can compare two candidates episode by episode (paired), not only by their means

    def key(self) -> tuple[float, float]:
        return (self.mean_length, -np.inf if np.isnan(self.est_reward) else self.est_reward)


def paired_z(a: Sequence[float], b: Sequence[float]) -> float:
    """How many standard errors the mean of a - b (paired: the same seeds) lies above 0; +inf where every
    difference is the same positive number, 0 where a equals b."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if len(d) == 0 or not d.any():
        return 0.0
    se = float(d.std(ddof=1)) / np.sqrt(len(d)) if len(d) > 1 else 0.0
    if se == 0.0:
        return float(np.inf) if d.mean() > 0 else float(-np.inf)
    return float(d.mean() / se)


def paired_p(a: Sequence[int], b: Sequence[int]) -> float:
    """The exact one-sided p of a paired sign-flip (permutation) test that a beats b: the chance, were each pair's
    two episodes exchangeable, that randomly signed |a - b| sum to at least the observed sum(a - b). Pairs that tie
    drop out. Exact where the normal tail of `paired_z` is not: Flapper's selection pairs mostly tie at the time
    limit, so a few unequal ones decide, and 4 of 4 in favour give z +2.18 (normal tail 0.015) but p 1/16.
    Episode lengths are integers; the sum's null distribution is built exactly, by whichever is smaller: every one
    of the 2^k signed sums (few unequal pairs), or its histogram by convolution, one pair at a time (many pairs of
    short episodes)."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if not np.all(d == np.round(d)):
        raise ValueError("paired_p needs integer differences (episode lengths)")
    v = np.abs(d[d != 0]).astype(np.int64)
    obs = int(d.sum())
    if len(v) == 0:
        return 1.0
    off = int(v.sum())
    if 2 ** len(v) <= 2 * off + 1:
        sums = np.zeros(1, np.int64)
        for x in v:
            sums = np.concatenate([sums + x, sums - x])
        return float(np.mean(sums >= obs))
    dist = np.zeros(2 * off + 1)
    dist[off] = 1.0
    for x in v:  # each pair adds +x or -x with probability 1/2
        nxt = np.zeros_like(dist)
        nxt[x:] += 0.5 * dist[:len(dist) - x]
        nxt[:len(dist) - x] += 0.5 * dist[x:]
        dist = nxt
    return float(min(1.0, dist[off + obs:].sum()))


def z_level(z: float) -> float:
    """The one-sided normal tail of z: the p that "z standard errors" stands for (z 2 -> 0.0228)."""
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def compared(a: Sequence[int], b: Sequence[int]) -> dict[str, float]:
    """Lengths a against b on the same seeds: {"z": paired_z, "p": paired_p}, what refine records of a comparison
    and what `clears` judges, so the record is what was judged."""
    return {"z": paired_z(a, b), "p": paired_p(a, b)}


def clears(c: dict[str, float], need: float, test: str) -> bool:
    """Whether a comparison (`compared`) beats by `need` (a z); "sign_flip": its exact p at most the level
    z_level(need) stands for; "z": its paired z at least need (the normal tail overstates few unequal pairs)."""
    if test == "z":
        return c["z"] >= need
    return c["p"] <= z_level(need)


def judged(c: dict[str, Any], need: float, test: str) -> str:
    """One comparison (a dict with its "z" and "p") and what it needed, for a message."""
    if test == "z":
        return f"z {c['z']:.2f}, needs {need:g}"
    return f"z {c['z']:.2f}, exact p {c['p']:.3f}, needs p <= {z_level(need):.3f} (z {need:g})"


def promotes(cand: Score, best: Score, cfg: RefineConfig, z: float | None = None,
             c: dict[str, float] | None = None) -> bool:
    """Whether a candidate replaces the best so far: a better Score.key(), and with a margin z > 0 (default
    cfg.promote_z; the final check passes cfg.final_z) also paired episode lengths that clear it (`clears`, by
    cfg.test). c: `compared(cand.lengths, best.lengths)` where the caller has recorded it already."""
    need = cfg.promote_z if z is None else z
    if not cand.key() > best.key():
        return False
    return need <= 0 or clears(compared(cand.lengths, best.lengths) if c is None else c, need, cfg.test)


def score_policy(policy: TrainedPolicy, env: Any, seeds: Sequence[int], max_steps: int,
                 signals: Signals | None = None, signal_episodes: int | None = None,
                 played: list[tuple[np.ndarray, bool]] | None = None, engine: Any = None,
                 each: Callable[[Played], None] | None = None) -> Score:
    """Greedy play on `seeds` -> Score; the estimated reward over the first `signal_episodes` (None: all).
    played: where given, each episode's (frames80, terminated) is appended to it (to find a lives counter).
    env: the env, or an EnvMaker where `engine` spreads the episodes over worker processes (`run_episodes`)."""
    n_sig = len(seeds) if signal_episodes is None else signal_episodes
    tasks = [EpisodeTask(policy, env, int(s), max_steps, signals=signals if i < n_sig else None,
                         keep_frames=played is not None) for i, s in enumerate(seeds)]
    eps = [p.episode for p in run_episodes(tasks, engine, each)]
    if played is not None:
        played += [(e.frames80, e.terminated) for e in eps]
    rewards = [e.est_reward for e in eps if e.est_reward is not None and len(e.est_reward)]
    est = float(np.mean(np.concatenate(rewards))) if rewards else float("nan")
    lengths = tuple(int(e.length) for e in eps)
    return Score(mean_length=float(np.mean(lengths)), terminated=sum(e.terminated for e in eps), est_reward=est,
                 env_steps=sum(lengths), lengths=lengths)


@dataclass(frozen=True)
class RefineResult:
    """policy: the best candidate (the clone itself when nothing beat it); best_round: 0 = the clone.
    rounds: one dict per scored candidate (round, env_steps so far, mean_length, terminated, est_reward, ...)."""

    policy: TrainedPolicy
    best_round: int
    env_steps: int
    rounds: list[dict[str, Any]]
    seconds: float
    train_seconds: float
    play_seconds: float
    episode_limit: int = 0  # the cap on one episode that refine used
    candidates: list[TrainedPolicy] = field(default_factory=list)  # every scored candidate, rounds' order
    confirmation: dict[str, Any] | None = None  # the runner-up against the kept one on fresh seeds, if it ran
    final: dict[str, Any] | None = None  # the last candidate against the kept one (final_z > 0), if it ran
    budget: int = 0  # the env-step budget refine ended with: env_steps, or more if it was extended
    extended: dict[str, Any] | None = None  # when the budget grew (to `budget`): the round, the kept one's failures
    band: Band | None = None  # the lives counter refine found in the frames (cfg.marks), if any
    played_in: str = "in process"  # where the episodes played (vidimit.parallel.Engine.describe)

    @property
    def improved(self) -> bool:
        return self.best_round > 0


def episode_limit(env: Any, expert_frames: Sequence[np.ndarray], cfg: RefineConfig) -> int:
    """The cap on one episode: cfg's, else the env's time limit, else the longest expert video."""
    if cfg.max_episode_steps is not None:
        return int(cfg.max_episode_steps)
    spec_limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    if spec_limit:
        return int(spec_limit)
    return max(len(f) - 1 for f in expert_frames)


def refine_policy(policy: TrainedPolicy, env: Any, expert_frames: Sequence[np.ndarray],
                  expert_actions: Sequence[np.ndarray], expert_valid: Sequence[np.ndarray] | None,
                  cfg: RefineConfig = RefineConfig(), seed: int = 0, *, signals: Signals | None = None,
                  log: LogFn | None = None, on_best: Callable[[TrainedPolicy, dict[str, Any]], None] | None = None,
                  progress: bool = True, device: str = "cpu", say: Callable[[str], None] | None = None,
                  engine: Any = None, env_maker: EnvMaker | None = None) -> RefineResult:
    """Improve the cloned `policy` by playing `env` (module docstring); returns the best candidate.
    device: where the fine-tuning trains (vidimit.policy.train_policy); play is on the CPU.

    env: a gymnasium env made with render_mode="rgb_array" (reset with refine's own seeds each episode).
    expert_frames / expert_actions / expert_valid: what the clone was trained on (train_policy's arguments).
    signals: the detector / predictor chain (needed by "dagger"; else only for the estimated-reward signal).
    log(metric, env_steps, value): the refine curve (`refine/...`) against refine's env steps.
    on_best(policy, row): called whenever a candidate becomes the best (the clone first), so a caller can save it
    at once and a Ctrl-C leaves the best so far. say(line): told when the budget grows (extend_to) and when a lives
    counter is found (marks), as it happens.
    engine / env_maker: with an engine of several workers (vidimit.parallel) and the recipe of `env`, the play
    and selection episodes run over worker processes, each making its own env from env_maker (`run_episodes`);
    the fine-tunings stay here. The result does not depend on the engine.
    Same seed, same machine -> the same result.
    """
    import torch
    from tqdm import tqdm

    from vidimit.explorer import unknown_in_workers
    from vidimit.parallel import fails_there, held, picklable

    t0 = time.perf_counter()
    if cfg.method == "dagger" and (signals is None or signals.dynamics is None):
        raise ValueError("refine method 'dagger' needs signals with the dynamics f")
    n = int(policy.n_actions)
    env_n = getattr(getattr(env, "action_space", None), "n", None)
    if env_n is not None and int(env_n) != n:
        raise InputError(f"the env has {env_n} actions, the policy {n}")
    limit = episode_limit(env, expert_frames, cfg)
    ft_cfg = dataclasses.replace(policy.cfg, epochs=cfg.epochs, lr=cfg.lr, val_fraction=0.0, early_stop=False,
                                 threads=cfg.threads, distill=cfg.anchor)
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(max(1, int(cfg.threads)))
    sel = selection_seeds(cfg, seed)
    rows: list[dict[str, Any]] = []
    steps = 0
    train_s = 0.0
    play_s = 0.0
    bar = tqdm(total=cfg.env_steps, desc="refine", unit="step", disable=not progress, leave=False, mininterval=0.5)
    src, eng = env, None  # where episodes play: here, on `env`; or over the engine's workers, each on its own env
    if env_maker is not None and engine is not None and (engine.ray or engine.workers > 1):
        if picklable((policy, signals)):
            src, eng = env_maker, engine
        elif say is not None:  # slower, not wrong: the same episodes, one after the other
            say(f"its episodes play in this process, not on {engine.describe()}: the policy or the detector / "
                "predictor chain cannot be sent to another process (it does not pickle)")
    where = "in process" if eng is None else eng.describe()

    def tick(p: Played) -> None:
        bar.update(p.episode.length)

    band: Band | None = None

    def look_for_band(played: Sequence[tuple[np.ndarray, bool]], where: str) -> None:
        nonlocal band
        band = find_band(played)
        if band is not None and say is not None:
            times = "once" if band.marks == 1 else f"{band.marks} times"
            say(f"the frames count {band.marks + 1} lives: rows {band.top}-{band.bottom - 1} of the policy's 80x80 "
                f"input change for good at the end of the failed episodes and {times} before it ({where}), so "
                "refine treats each life lost as a failure (refine__marks=False turns this off)")

    def scored(cand: TrainedPolicy, round_: int, extra: dict[str, Any]) -> tuple[Score, dict[str, Any]]:
        nonlocal steps, play_s
        tp = time.perf_counter()
        played: list[tuple[np.ndarray, bool]] | None = [] if cfg.marks and round_ == 0 else None  # the clone's
        sc = score_policy(cand, src, sel, limit, signals, cfg.signal_episodes, played, eng, tick)
        if played:
            look_for_band(played, "the clone's selection episodes")
        play_s += time.perf_counter() - tp
        steps += sc.env_steps
        row = {"round": round_, "env_steps": steps, "mean_length": sc.mean_length, "terminated": sc.terminated,
               "est_reward": None if np.isnan(sc.est_reward) else sc.est_reward, "lengths": list(sc.lengths),
               **extra}
        rows.append(row)
        if log is not None:
            log("refine/mean_length", steps, sc.mean_length)
            log("refine/terminated_fraction", steps, sc.terminated / len(sel))
            if not np.isnan(sc.est_reward):
                log("refine/estimated_reward", steps, sc.est_reward)
        return sc, row

    budget = int(cfg.env_steps)
    ceiling = max(budget, int(cfg.env_steps * cfg.extend_to))
    extended: dict[str, Any] | None = None


    pool = ExitStack()
    try:
        pool.enter_context(held(eng))  # one pool of workers for all of refine's episodes
        if cfg.env_steps < len(sel) * limit:  # not even the clone's score fits: refine is off
            return RefineResult(policy, 0, 0, [], time.perf_counter() - t0, 0.0, 0.0, limit, budget=budget,
                                played_in=where)
        if eng is not None and (err := fails_there(_worker_env, env_maker, eng)) is not None:
            src, eng, where = env, None, "in process"  # slower, not wrong: the same episodes, one after the other
            if say is not None:
                say(f"its episodes play in this process: {unknown_in_workers(env_maker.env_id, err)}")
        best, best_round = policy, 0
        best_score, row = scored(policy, 0, {})
        # How often the kept policy fails, from every episode it played that did not choose it: the clone's
        # selection and play episodes; a promoted candidate's play (fresh seeds), and until it has played, the
        # estimate before it. Its own selection episodes chose it and flatter it (Catcher seed 0: 6 of 20 there,
        # 26 of 50 in the evaluation).
        fails = (best_score.terminated, len(sel))  # (terminated, episodes)
        fails_of = 0  # the round of the policy whose episodes `fails` counts
        cands = [policy]
        scores = [best_score]
        row["best"] = True
        if on_best is not None:
            on_best(best, row)
        if log is not None:
            log("refine/best_mean_length", steps, best_score.mean_length)
        kept_frames: list[np.ndarray] = []
        kept_actions: list[np.ndarray] = []
        kept_valid: list[np.ndarray] = []
        kept_label: list[bool] = []  # per kept entry: a branch label (never capped) rather than played steps
        for r in range(1, cfg.rounds + 1):
            worst_case = (cfg.play_episodes + len(sel)) * limit
            if steps + worst_case > cfg.env_steps:  # past the base budget: only while the kept policy fails often
                if fails[0] < cfg.extend_failures * fails[1]:
                    break
                if extended is None and steps + worst_case <= ceiling:
                    budget = ceiling
                    extended = {"round": r, "env_steps": steps, "terminated": fails[0], "episodes": fails[1]}
                    bar.total = budget
                    bar.refresh()
                    if say is not None:
                        say(f"the kept policy (round {best_round}, 0 = the clone) still ends {fails[0]} of "
                            f"{fails[1]} episodes in failure (those that did not choose it), so refine goes on past "
                            f"{cfg.env_steps:,} env steps, up to {budget:,} while that lasts (refine__extend_to=1 "
                            "turns this off)")
            if steps + worst_case > budget:
                break
            # Play for data: the best policy so far (or the newest candidate), a little exploration, this round's seeds.
            player = cands[-1] if cfg.play_from == "latest" else best
            tp = time.perf_counter()
            dagger = cfg.method == "dagger"
            branching = cfg.method == "branch"
            noisy = branching and cfg.branch_noise > 0  # its play is then no measure of how often the policy fails
            extra: dict[str, Any] = {}
            reserve = len(sel) * limit  # the round's candidate must still be scored
            tasks = []
            for i, s in enumerate(play_seeds(cfg, seed, r)):
                if branching:  # greedy unless branch_noise: the failures to branch from are the policy's own
                    tasks.append(EpisodeTask(player, src, s, limit, cfg.branch_noise, (seed, r, i), band=band,
                                             branch=(cfg.horizon, cfg.branch_stride, cfg.branch_span,
                                                     max(0, budget - steps - reserve))))
                else:
                    tasks.append(EpisodeTask(player, src, s, limit, cfg.explore, (seed, r, i),
                                             signals if dagger else None, dagger=dagger, band=band))
            played_eps = run_episodes(tasks, eng, tick)
            eps = [p.episode for p in played_eps]
            steps += sum(e.length for e in eps)
            if cfg.marks and band is None:  # none found yet: this round's play may show one (its marks, no branches)
                look_for_band([(e.frames80, e.terminated) for e in eps], f"round {r}'s play")
                if band is not None:
                    eps = [dataclasses.replace(e, marks=episode_marks(e.frames80, e.terminated, band)) for e in eps]
                    if branching:  # the round was branched before the band was known, so not at its marks
                        played_eps = _branch_new_marks(played_eps, eps, tasks, env, band)
            if branching:
                b_frames, b_actions, b_valid = [], [], []
                tally: Counter[str] = Counter()
                for e, p in zip(eps, played_eps, strict=True):  # in episode order, as one process branches them
                    assert p.trace is not None
                    labs, spent, counts = p.trace.cut(max(0, budget - steps - reserve))
                    steps += spent
                    bar.update(spent)
                    tally.update(counts)
                    for t, a in labs:  # each label a tiny episode: its stack, the label on the last frame
                        b_frames += [stack_at(e.frames80, t)] * cfg.branch_weight
                        b_actions += [np.full(STACK, a, np.int64)] * cfg.branch_weight
                        b_valid += [np.arange(STACK) == STACK - 1] * cfg.branch_weight
                n_labels = len(b_frames) // cfg.branch_weight
                extra = {"branch_failures": sum(e.terminated for e in eps), "branch_points": tally["points"],
                         "branch_tries": tally["tries"], "branch_labels": n_labels, "branch_skipped": tally["skipped"],
                         "branch_replayed": sum((e.terminated or bool(e.marks)) and not p.copied
                                                for e, p in zip(eps, played_eps, strict=True))}
                if band is not None:
                    extra["branch_marks"] = tally["marks"]
                if log is not None:
                    log("refine/branch_labels", steps, n_labels)
            if band is not None:
                extra["marks"] = sum(len(e.marks) for e in eps)
                if log is not None:
                    log("refine/lives_lost", steps, extra["marks"])
            play_s += time.perf_counter() - tp
            if player is best and not noisy:  # fresh seeds that chose nothing: how often the kept policy fails
                new = (sum(e.terminated for e in eps), len(eps))
                fails = (fails[0] + new[0], fails[1] + new[1]) if fails_of == best_round else new
                fails_of = best_round
            play_len = float(np.mean([e.length for e in eps]))
            new_frames = [e.frames80 for e in eps]
            if branching:  # self-imitation of the greedy play, plus the branch labels at its failures
                new_frames += b_frames
                new_actions = [e.actions for e in eps] + b_actions
                new_valid = [e.kept(cfg.horizon) & ~e.explored for e in eps] + b_valid  # its own choices only
                agree = float("nan")
            elif dagger:
                new_actions = [e.labels for e in eps]
                new_valid = [e.margins >= cfg.dagger_min_margin for e in eps]
                agree = float(np.mean(np.concatenate([e.labels == e.actions for e in eps])))
            else:
                new_actions = [e.actions for e in eps]
                new_valid = [e.kept(cfg.horizon) for e in eps]
                agree = float("nan")
            n_played = len(eps)
            del eps, played_eps  # the played frames are no longer needed
            if not cfg.aggregate:
                kept_frames, kept_actions, kept_valid, kept_label = [], [], [], []
            kept_frames += new_frames
            kept_actions += new_actions
            kept_valid += new_valid
            kept_label += [i >= n_played for i in range(len(new_frames))]  # the branch labels follow the episodes
            n_kept = int(sum(v.sum() for v in new_valid))
            if log is not None:
                log("refine/play_mean_length", steps, play_len)
                log("refine/kept_steps", steps, n_kept)
                if dagger:
                    log("refine/dagger_agreement", steps, agree)
            # Fine-tune the best policy so far on the expert's samples and the kept play.
            tt = time.perf_counter()
            ev = list(expert_valid) if expert_valid is not None else [np.ones(len(a), bool) for a in expert_actions]
            frames = [*expert_frames, *kept_frames]
            actions = [*expert_actions, *kept_actions]
            train_valid = kept_valid
            if cfg.play_share > 0:
                cap = int(cfg.play_share * sum(int(v.sum()) for v in ev))
                train_valid = cap_play(kept_valid, kept_label, cap, cap_rng(seed, r))
            valid = [*ev, *train_valid]
            if sum(int(v.sum()) for v in kept_valid) == 0:
                cand = player  # nothing to learn from this round's play
            else:
                free = None
                if cfg.anchor > 0 and cfg.anchor_at == "play":  # the labels are there to change the net
                    free = [False] * len(expert_frames) + kept_label
                cand = train_policy(frames, actions, valid, n, ft_cfg, seed=int(seed) * 100 + r, log=log,
                                    init=player, log_prefix="refine_policy", step0=(r - 1) * 100_000, device=device,
                                    unanchored=free)
            train_s += time.perf_counter() - tt
            sc, row = scored(cand, r, {"play_mean_length": play_len, "kept_steps": n_kept, **extra})
            cands.append(cand)
            scores.append(sc)
            vs = compared(sc.lengths, best_score.lengths)
            row["vs_best"] = {"round": best_round, **vs}  # the comparison promote_z judges
            if promotes(sc, best_score, cfg, c=vs):
                best, best_score, best_round = cand, sc, r
                row["best"] = True
                if on_best is not None:
                    on_best(best, row)
            if log is not None:
                log("refine/best_mean_length", steps, best_score.mean_length)
        final = None
        last = len(cands) - 1
        if cfg.final_z > 0 and last > 0 and best_round != last:
            vs = compared(scores[last].lengths, best_score.lengths)
            promoted = promotes(scores[last], best_score, cfg, z=cfg.final_z, c=vs)
            final = {"round": last, "kept_before": best_round, **vs, "promoted": promoted}
            if log is not None:
                log("refine/final_z", steps, final["z"])
            if promoted:
                best, best_score, best_round = cands[last], scores[last], last
                rows[last]["best"] = True
                if on_best is not None:
                    on_best(best, rows[last])
                if log is not None:
                    log("refine/best_mean_length", steps, best_score.mean_length)
        confirmation = None
        others = [i for i in range(len(cands)) if i != best_round]
        ru = max(others, key=lambda i: (scores[i].key(), -i)) if others else 0  # ties: the earlier one
        # the clone plays too where neither the kept one nor the runner-up is the clone, if 5 triples fit
        with_clone = cfg.confirm_clone and 0 not in (ru, best_round) and \
            confirm_pairs(cfg, budget - steps, limit, 3) >= CONFIRM_MIN
        n_pairs = confirm_pairs(cfg, budget - steps, limit, 3 if with_clone else 2)
        if cfg.confirm_episodes > 0 and len(cands) > 1 and n_pairs >= CONFIRM_MIN:
            seeds = confirm_seeds(cfg, seed)[:n_pairs]
            tp = time.perf_counter()
            a = score_policy(cands[ru], src, seeds, limit, engine=eng, each=tick)
            b = score_policy(best, src, seeds, limit, engine=eng, each=tick)
            c0 = score_policy(cands[0], src, seeds, limit, engine=eng, each=tick) if with_clone else None
            play_s += time.perf_counter() - tp
            steps += a.env_steps + b.env_steps + (c0.env_steps if c0 is not None else 0)
            cmp = compared(a.lengths, b.lengths)
            promoted = clears(cmp, cfg.confirm_z, cfg.test)
            confirmation = {"runner_up": ru, "kept_before": best_round, "episodes": len(seeds),
                            "runner_up_mean_length": a.mean_length, "kept_mean_length": b.mean_length,
                            "runner_up_lengths": list(a.lengths), "kept_lengths": list(b.lengths), **cmp,
                            "promoted": promoted, "env_steps": steps}
            if log is not None:
                log("refine/confirm_z", steps, cmp["z"])
            if promoted:
                best, best_round = cands[ru], ru
            if c0 is not None:  # the guard: no round is kept that the clone beats on the fresh seeds
                kept = a if promoted else b
                cc = compared(c0.lengths, kept.lengths)
                back = clears(cc, cfg.confirm_z, cfg.test)
                confirmation["clone"] = {"against": best_round, "mean_length": c0.mean_length,
                                         "lengths": list(c0.lengths), **cc, "promoted": back}
                if log is not None:
                    log("refine/confirm_clone_z", steps, cc["z"])
                if back:
                    best, best_round = cands[0], 0
            confirmation["chosen"] = best_round
            if best_round != confirmation["kept_before"]:
                rows[best_round]["best"] = True
                if on_best is not None:
                    on_best(best, rows[best_round])
            if log is not None:
                log("refine/best_mean_length", steps, rows[best_round]["mean_length"])
    finally:
        pool.close()
        bar.close()
        torch.set_num_threads(prev_threads)
    return RefineResult(best, best_round, steps, rows, time.perf_counter() - t0, train_s, play_s, limit, cands,
                        confirmation, final, budget, extended, band, where)

