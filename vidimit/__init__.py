"""vidimit: learn to act from expert videos that carry no action labels.

Implements "Model-based imitation learning from state trajectories": detect phi(s) in expert
videos, predict the expert's next phi with an LSTM, explore with a heuristic reward, fit dynamics
f(phi, a) -> phi', infer the expert's actions through f, and clone them into a CNN policy.
"""

import os as _os

# pygame must never open a window or an audio device on a headless machine; these must be set
# before pygame is first imported anywhere, so the package sets them on import.
_os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
_os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
_os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

__version__ = "0.1.0"
