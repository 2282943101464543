"""Why the cloned Catcher policy plays NOOP: retrain it from a finished run's inferred actions with a setting, play.

    .venv/bin/python bench/bench_catcher_policy.py --run runs/bench-game-catcher-s0 --set brightness=0.05

Loads RUN's expert videos (the 80x80 frames, as learn does) and RUN/inferred/, trains the CNN policy with
PolicyConfig(**--set) (same seed as the run), and plays 20 episodes of the run's env from seed 1000. Prints the
return and the action rates in play; with the default config this reproduces the run's own policy.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--set", nargs="*", default=[], metavar="K=V")
    ap.add_argument("--episodes", type=int, default=20)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from vidimit.baselines import load_frames80
    from vidimit.evaluate import evaluate
    from vidimit.policy import PolicyConfig, train_policy
    from vidimit.runs import parse_kv
    from vidimit.video import list_videos

    run = Path(a.run)
    cfg = json.loads((run / "config.json").read_text())
    videos = list_videos(cfg["videos"])
    frames = [load_frames80(v) for v in videos]
    inf = [np.load(run / "inferred" / f"{v.stem}.npz") for v in videos]
    pcfg = PolicyConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in parse_kv(a.set).items()})
    from vidimit.envs import make_env

    n = int(make_env(cfg["env_id"]).action_space.n)
    pol = train_policy(frames, [i["actions"] for i in inf], [i["valid"] for i in inf], n, pcfg, cfg["seed"])
    res = evaluate(pol, cfg["env_id"], {}, episodes=a.episodes, seed=1000, progress=False)
    print(f"{a.set or 'defaults'}: return {res.mean_return:.2f} +- {res.std_return:.2f}, action rates in play "
          f"{np.round(res.action_rates, 3).tolist()}, train bal. acc. {pol.stats.train_balanced_accuracy:.3f}")


if __name__ == "__main__":
    main()
