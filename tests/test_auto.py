"""`--detector auto` (detectors/auto.py): the agent's look learned by playing the env, on Flapper (a rotating,
animated bird over a scrolling scene) and Catcher (a flat paddle the colour of the floor band), then detected in
expert videos against their truth; seeded, reproducible, written as PNGs that `template:` reads back."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vidimit.detectors import detect_video, make_detector
from vidimit.detectors.auto import build_auto
from vidimit.detectors.shape import ShapeDetector
from vidimit.detectors.template import TemplateDetector
from vidimit.errors import InputError
from vidimit.video import VideoWriter

FLAPPER, CATCHER = "vidimit/Flapper-v0", "vidimit/Catcher-v0"


def expert_video(env_id: str, path: Path, seed: int, steps: int) -> np.ndarray:
    """An expert episode of `env_id` written to `path`; returns the agent's true centre [T, 2]."""
    import vidimit.envs  # noqa: F401
    from vidimit.envs import make_env
    from vidimit.envs.experts import get_expert
    from vidimit.record import run_episode

    env = make_env(env_id)
    frames: list[np.ndarray] = []
    truth = run_episode(env, get_expert(env_id, env), seed, steps, on_frame=lambda f: frames.append(f))
    env.close()
    H, W = frames[0].shape[:2]
    with VideoWriter(path, 30, (W, H)) as w:
        for f in frames:
            w.write(f)
    key = ("bird_x", "bird_y") if env_id == FLAPPER else None
    return np.array([(i[key[0]], i[key[1]]) if key else i["pos_px"] for i in truth.infos], np.float32)


@pytest.mark.parametrize("env_id, kind, bar", [(FLAPPER, TemplateDetector, 0.995), (CATCHER, ShapeDetector, 0.99)])
def test_auto_finds_the_agent_of_two_games(tmp_path, env_id, kind, bar):
    """The sprites cut from the env's own frames: Flapper's bird comes with its wing frames (template matching with
    rotation), Catcher's paddle is one colour (the shape detector); both find the agent in an expert video within
    2 px of the truth in at least 99.5% / 99% of its frames."""
    result = build_auto(env_id, seed=0)
    assert isinstance(result.detector, kind) and result.detector.name == "auto"
    sprites = result.sprites
    if env_id == FLAPPER:
        assert 2 <= len(sprites) <= 6  # animation frames, not one cut per pose
        assert all(20 <= s.shape[0] <= 32 and 30 <= s.shape[1] <= 42 for s in sprites)  # a 35 x 25 bird
    else:
        assert len(sprites) == 1 and int((sprites[0][..., 3] > 0).sum()) == 64  # the 16 x 4 paddle, exactly
    pos = expert_video(env_id, tmp_path / "v.mp4", seed=4, steps=400)
    tr = detect_video(tmp_path / "v.mp4", result.detector, progress=False)
    err = np.linalg.norm(tr.pos_px - pos, axis=1)
    assert np.mean(err <= 2.0) >= bar, (np.mean(err <= 2.0), np.nanmedian(err))


def test_auto_is_seeded_and_reproducible():
    a = build_auto(CATCHER, seed=3, cfg=None)
    from vidimit.detectors import auto

    auto._CACHE.clear()  # rebuilt from scratch, not from the cache
    b = build_auto(CATCHER, seed=3)
    assert len(a.sprites) == len(b.sprites) and all(np.array_equal(x, y) for x, y in zip(a.sprites, b.sprites,
                                                                                          strict=True))
    assert a.info == b.info


def test_cli_detect_auto_saves_the_templates_it_learned(tmp_path):
    """`vidimit detect --detector auto --env ID --save-templates DIR`: the PNGs it writes are what it matched with
    (template:DIR finds the same track), and a contact sheet of the raw cuts sits in DIR/cuts/."""
    import cv2

    pos = expert_video(CATCHER, tmp_path / "c.mp4", seed=5, steps=200)

    def detect(*args):
        return subprocess.run([sys.executable, "-m", "vidimit.cli", "detect", str(tmp_path / "c.mp4"), *map(str, args),
                               "--quiet"], capture_output=True, text=True, timeout=300)

    r = detect("--detector", "auto", "--env", CATCHER, "--save-templates", tmp_path / "tpl", "--out",
               tmp_path / "auto.npz")
    assert r.returncode == 0, r.stderr
    pngs = sorted((tmp_path / "tpl").glob("*.png"))
    assert [p.name for p in pngs] == ["sprite_0.png"] and (tmp_path / "tpl" / "cuts" / "contact_sheet.png").is_file()
    img = cv2.imread(str(pngs[0]), cv2.IMREAD_UNCHANGED)
    assert img.shape[2] == 4 and int((img[..., 3] > 0).sum()) == 64
    r2 = detect("--detector", f"template:{tmp_path / 'tpl'}", "--out", tmp_path / "back.npz")
    assert r2.returncode == 0, r2.stderr
    a, b = np.load(tmp_path / "auto.npz"), np.load(tmp_path / "back.npz")
    assert str(a["detector"]) == "auto"
    np.testing.assert_allclose(a["pos_px"], b["pos_px"], atol=1e-4)
    assert np.mean(np.linalg.norm(a["pos_px"] - pos, axis=1) <= 2) >= 0.99
    r3 = detect("--detector", "colour:1,2,3", "--save-templates", tmp_path / "no", "--out", tmp_path / "x.npz")
    assert r3.returncode == 2 and "no sprite templates" in r3.stderr and len(r3.stderr.strip().splitlines()) == 1


def test_auto_is_the_default_for_an_env_without_declared_sprites_and_refuses_what_it_cannot_play():
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    det = make_detector(None, "classic_flappy:Classic-v0")  # tests/classic_flappy.py declares no sprites
    assert det.name == "auto" and isinstance(det, TemplateDetector) and len(det.sprites) >= 2
    assert make_detector(None, FLAPPER).name == "flapper"  # an env's own sprites still come first
    with pytest.raises(InputError, match="auto"):
        make_detector("auto", "NoSuchGame-v0")


def test_auto_says_why_it_found_no_agent():
    """Two ways auto cannot cut an agent, each its own line: gymnasium's CartPole, whose cart moves less than its
    own width in the branches' 10 steps (the branches' differences are slivers at its edges), and Catcher with
    buttons that do nothing (every branch shows the same frames)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import cartpole_user
    import gymnasium as gym

    from vidimit.envs.catcher import CatcherEnv

    with pytest.raises(InputError, match=r"moved things, but .* never as one whole sprite \(\d+ in pieces") as e:
        build_auto(cartpole_user.ENV_ID, seed=0)
    assert "template:PNG" in str(e.value) and "\n" not in str(e.value)

    class Dead(CatcherEnv):
        def step(self, action):
            return super().step(0)

    if "DeadCatcher-v0" not in gym.registry:
        gym.register("DeadCatcher-v0", entry_point=Dead, max_episode_steps=1000)
    with pytest.raises(InputError, match="nothing in env 'DeadCatcher-v0' moved differently"):
        build_auto("DeadCatcher-v0", seed=0)
