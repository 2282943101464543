"""Envs written the way users write them, not the way vidimit's are: a constructor that takes no `render_mode`
(it renders one way), and one whose `render()` gives no frame. Each wraps a built-in game (Flapper, Catcher), as
a module of the user's that vidimit imports by `--env module:Id`."""

from __future__ import annotations

import numpy as np
import pytest

from vidimit import cli
from vidimit.baselines import evaluate_expert
from vidimit.envs import CATCHER_ID, FLAPPER_ID

MODULE = '''
import gymnasium
from vidimit.envs import make_env
from vidimit.envs.experts import get_expert


class Game(gymnasium.Env):
    metadata = {{"render_fps": 30}}

    def __init__(self):  # no render_mode: it always renders frames (or, with FRAMES = False, nothing)
        self.inner = make_env("{inner}").unwrapped
        self.action_space, self.observation_space = self.inner.action_space, self.inner.observation_space

    def reset(self, *, seed=None, options=None):
        return self.inner.reset(seed=seed, options=options)

    def step(self, action):
        return self.inner.step(action)

    def render(self):
        return self.inner.render() if {frames} else None

    def expert(self):
        return get_expert("{inner}")


gymnasium.register("{name}-v0", entry_point=Game, max_episode_steps=1000)
'''
GAMES = {"flapper": FLAPPER_ID, "catcher": CATCHER_ID}


def _module(tmp_path, monkeypatch, name: str, inner: str, frames: bool) -> str:
    (tmp_path / f"{name}.py").write_text(MODULE.format(inner=inner, frames=frames, name=name))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))  # rollout workers import it too
    return f"{name}:{name}-v0"


@pytest.mark.parametrize("game", GAMES)
def test_an_env_without_render_mode_is_recorded_and_played(tmp_path, monkeypatch, capsys, game):
    env_id = _module(tmp_path, monkeypatch, f"users_{game}", GAMES[game], frames=True)
    out = tmp_path / "rec"
    rc = cli.main(["record", "--quiet", "--env", env_id, "--episodes", "1", "--seed", "2", "--max-steps", "60",
                   "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    ref = tmp_path / "ref"
    assert cli.main(["record", "--quiet", "--env", GAMES[game], "--episodes", "1", "--seed", "2", "--max-steps", "60",
                     "--out", str(ref)]) == 0
    a, b = (np.load(next((d / "truth").glob("*.npz"))) for d in (out, ref))
    assert a["actions"].tolist() == b["actions"].tolist() and np.array_equal(a["pos_px"], b["pos_px"])
    mine = evaluate_expert(env_id, episodes=2, seed=0, max_steps=80, progress=False)
    builtin = evaluate_expert(GAMES[game], episodes=2, seed=0, max_steps=80, progress=False)
    assert mine.returns.tolist() == builtin.returns.tolist() and mine.lengths.tolist() == builtin.lengths.tolist()


@pytest.mark.parametrize("game", GAMES)
def test_an_env_that_renders_no_frame_is_one_line(tmp_path, monkeypatch, capsys, game):
    env_id = _module(tmp_path, monkeypatch, f"blind_{game}", GAMES[game], frames=False)
    out = tmp_path / "rec"
    rc = cli.main(["record", "--quiet", "--env", env_id, "--episodes", "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "cannot render rgb_array frames (render() gave NoneType)" in err, err
    assert not out.exists()
