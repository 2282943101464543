"""The image budget of a recording: how many frames each stream (expert video, explorer, eval) may keep so the
file stays under `ViewerConfig.image_budget_mb` however long the run is. Scalars and overlays are never thinned.
"""

from __future__ import annotations


class FrameBudget:
    """Thinning for a stream of unknown length under a byte budget: full rate until the stream has used 70% of
    its share, then its stride is multiplied by 4 each time it has used half of what is left (phase k ends at
    budget * (1 - 0.3 / 2^k)). Phase k >= 1 spends 0.3 * budget / 2^k bytes at stride 4^k, twice the steps of
    phase k-1: frames keep coming to the end of any run (density ~ 1/steps) while an endless stream sums to at
    most `budget` (plus a frame). `budget` may shrink when another stream starts sharing the file."""

    def __init__(self, weight: float):
        self.weight = weight
        self.budget = 0.0
        self.active = False
        self.raw = 0.0  # JPEG bytes of the frames admitted (estimated at admission)
        self.used = 0.0  # their share of the file
        self.thin = 1
        self.warned = False
        self.encoded_bytes = 0  # actual JPEG sizes, from the encoder thread
        self.encoded_n = 0

    def threshold(self) -> float:
        k = (self.thin.bit_length() - 1) // 2  # thin = 4^k
        return self.budget * (1.0 - 0.3 / 2**k)

    def add(self, n_bytes: float, file_ratio: float = 1.0) -> bool:
        """Count an admitted frame's JPEG bytes; `file_ratio` (file bytes per JPEG byte, as measured so far) turns
        them into what the stream adds to the file. True when the frame rate was just lowered."""
        self.raw += n_bytes
        self.used = self.raw * file_ratio
        lowered = False
        while self.used > self.threshold() and self.thin < 4**40:
            self.thin *= 4
            lowered = True
        return lowered


def share_budget(streams: dict[str, FrameBudget], total_bytes: float) -> None:
    """Split what is left of the file's frame budget over the streams that have frames, by weight, on top of
    what each has used: the budgets always sum to the total, however late a stream starts. A learn run's file
    shares it between the expert video (3) and the explorer (1); a standalone evaluation gives it all to eval."""
    weights = sum(s.weight for s in streams.values() if s.active)
    left = max(0.0, total_bytes - sum(s.used for s in streams.values()))
    for s in streams.values():
        s.budget = s.used + left * s.weight / weights if s.active and weights else s.used
