"""`--detector auto`: learn what the agent looks like by playing the env, then detect it like any sprite.

The agent is the part of the picture that the actions move. So: reset the env with a seed, play a random
prefix, and from there play several *branches* that differ only in their actions from then on (each
branch replays the same seed and prefix: gymnasium envs are reproducible from their seed, which is
checked). At every later step all branches show the same scene (same seed, same time) except where the
actions made a difference, so the per-pixel median over the branches is the scene without the agent (a
clean plate, even over a scrolling background), and each branch's difference from it is its agent. The
largest such blob of every branch frame is cut out of the env's own frame (alpha = the blob, holes filled),
and the cuts are reduced to a few templates: the most upright-looking cut first (a sprite is drawn
axis-aligned, so its least rotated pose has the smallest bounding box), then every cut that the detector
built so far does not already find (another animation frame, a pose its rotation search does not cover),
its most upright pose first. The result is an ordinary detector on those sprites
(`template.sprite_detector`): template matching with rotation, or the shape detector for a one-colour
sprite; the rest of the pipeline cannot tell it from `template:` with PNGs.

Nothing here knows the game. Seeded and reproducible: the same env, kwargs and seed give the same sprites.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vidimit.detectors.base import Detector
from vidimit.errors import InputError


@dataclass(frozen=True)
class AutoConfig:
    """How much to play (defaults: a few seconds on one core for a 288x512 game)."""

    episodes: int = 3  # env seeds seed, seed+1, ...
    branch_points: int = 5  # per episode, spread over the first `prefix_max` steps
    branches: int = 5  # rollouts that share a prefix, then each play their own random actions
    horizon: int = 10  # steps each branch plays after the branch point
    prefix_max: int = 50
    hold_max: int = 4  # a random action is held for 1..hold_max steps (a press that lasts moves things further)
    diff_threshold: int = 40  # max channel difference from the clean plate that makes a pixel the agent's
    min_area_px: int = 6  # blobs smaller than this are noise
    max_templates: int = 6
    checks: int = 60  # cuts (spread over all) that the greedy template choice tests


@dataclass
class AutoResult:
    """What the builder learned: the detector, the sprites it cut (RGBA), and figures for a person to check."""

    detector: Detector
    sprites: list[np.ndarray]
    cuts: list[np.ndarray] = field(default_factory=list)  # a sample of the raw cuts (RGBA), for the contact sheet
    info: dict[str, Any] = field(default_factory=dict)


_CACHE: dict[tuple[str, str, int, AutoConfig], tuple[list[np.ndarray], list[np.ndarray], dict[str, Any]]] = {}


def _render(env: Any, env_id: str) -> np.ndarray:
    frame = env.render()
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3:
        got = f"array {frame.shape}" if isinstance(frame, np.ndarray) else type(frame).__name__
        raise InputError(f"--detector auto: env {env_id!r} cannot render rgb_array frames (render() gave {got})")
    return np.ascontiguousarray(frame if frame.dtype == np.uint8 else np.clip(frame, 0, 255).astype(np.uint8))


def _rollout(env: Any, env_id: str, seed: int, actions: list[int], keep_from: int) -> list[np.ndarray | None]:
    """Frames after each action from index `keep_from` on (None once the episode has ended)."""
    env.reset(seed=seed)
    out: list[np.ndarray | None] = []
    done = False
    for t, a in enumerate(actions):
        if not done:
            _, _, term, trunc, _ = env.step(a)
            done = bool(term or trunc)
        if t >= keep_from:
            out.append(None if done else _render(env, env_id))
    return out


def _random_actions(rng: np.random.Generator, n_actions: int, length: int, hold_max: int) -> list[int]:
    out: list[int] = []
    while len(out) < length:
        out += [int(rng.integers(n_actions))] * int(rng.integers(1, hold_max + 1))
    return out[:length]


def _cut(frame: np.ndarray, labels: np.ndarray, stats: np.ndarray, i: int) -> np.ndarray:
    """Blob i of `labels` cut from `frame` as RGBA (alpha = the blob with its holes filled), with a 1-px margin."""
    import cv2

    x, y, w, h = (int(v) for v in stats[i, :4])
    H, W = frame.shape[:2]
    x0, y0, x1, y1 = max(0, x - 1), max(0, y - 1), min(W, x + w + 1), min(H, y + h + 1)
    m = (labels[y0:y1, x0:x1] == i).astype(np.uint8)
    flood = np.pad(m, 1)  # holes: what the outside cannot reach
    cv2.floodFill(flood, None, (0, 0), 2)
    m = (flood[1:-1, 1:-1] != 2).astype(np.uint8)
    rgba = np.zeros((y1 - y0, x1 - x0, 4), np.uint8)
    rgba[..., :3] = frame[y0:y1, x0:x1]
    rgba[..., 3] = m * 255
    return rgba


def collect_cuts(env_id: str, env_kwargs: dict[str, Any] | None, seed: int,
                 cfg: AutoConfig) -> tuple[list[tuple[np.ndarray, bool, np.ndarray, tuple[float, float]]], dict]:
    """Play the branches; returns the cuts [(rgba, touches the frame's edge, branch frame, blob centre)] and figures."""
    import cv2
    import gymnasium as gym

    from vidimit.envs import make_env

    try:
        env = make_env(env_id, **dict(env_kwargs or {}))
    except Exception as e:  # an env that cannot be made is the user's input: say which and why
        raise InputError(f"--detector auto: cannot make env {env_id!r}: {e}") from None
    if not isinstance(env.action_space, gym.spaces.Discrete):
        env.close()
        raise InputError(f"--detector auto: env {env_id!r} has action space {env.action_space}; auto plays "
                         "Discrete actions")
    n_actions = int(env.action_space.n)
    rng = np.random.default_rng([seed, 0xA070])
    cuts = []
    groups = plates = 0
    pieces = uneven = 0  # comparisons given up: the agent's difference in fragments / of differing sizes
    try:
        probe = _random_actions(rng, n_actions, 8, cfg.hold_max)
        a, b = _rollout(env, env_id, seed, probe, 0), _rollout(env, env_id, seed, probe, 0)
        same = all((x is None) == (y is None) and (x is None or np.array_equal(x, y))
                   for x, y in zip(a, b, strict=True))
        if not same:
            raise InputError(f"--detector auto: env {env_id!r} does not replay the same frames from the same seed "
                             "and actions, which auto needs; pass --detector template:PNG")
        for e in range(cfg.episodes):
            s = seed + e
            base = _random_actions(rng, n_actions, cfg.prefix_max + cfg.horizon, cfg.hold_max)
            for p in np.linspace(2, cfg.prefix_max, cfg.branch_points).round().astype(int):
                groups += 1
                runs = []
                for _ in range(cfg.branches):
                    acts = base[:p] + _random_actions(rng, n_actions, cfg.horizon, cfg.hold_max)
                    runs.append(_rollout(env, env_id, s, acts, p))
                for h in range(1, cfg.horizon):
                    alive = [r[h] for r in runs if r[h] is not None]
                    if len(alive) < 3:
                        break
                    stack = np.stack(alive)
                    plate = np.median(stack, axis=0).astype(np.int16)
                    plates += 1
                    step_cuts = []
                    for f in alive:
                        fg = (np.abs(f.astype(np.int16) - plate).max(axis=2) > cfg.diff_threshold).astype(np.uint8)
                        n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
                        if n < 2:
                            break
                        areas = stats[1:, cv2.CC_STAT_AREA]
                        i = 1 + int(np.argmax(areas))
                        if areas[i - 1] < cfg.min_area_px or (areas >= 0.25 * areas[i - 1]).sum() > 1:
                            pieces += int(areas[i - 1] >= cfg.min_area_px)
                            break  # nothing, or fragments: branches whose agents overlap spoil the plate here
                        x, y, w, hh = (int(v) for v in stats[i, :4])
                        edge = x == 0 or y == 0 or x + w >= f.shape[1] or y + hh >= f.shape[0]
                        step_cuts.append((_cut(f, labels, stats, i), edge, f, (x + (w - 1) / 2, y + (hh - 1) / 2),
                                          int(areas[i - 1])))
                    else:
                        # the same sprite in every branch (at another place): the areas agree, unless agents overlap
                        sizes = np.array([c[4] for c in step_cuts])
                        if np.all(np.abs(sizes - np.median(sizes)) <= 0.06 * np.median(sizes)):
                            cuts += [c[:4] for c in step_cuts]
                        else:
                            uneven += 1
    finally:
        env.close()
    return cuts, {"groups": groups, "plates": plates, "cuts": len(cuts), "n_actions": n_actions, "pieces": pieces,
                  "uneven": uneven}


def _choose(cuts: list[tuple[np.ndarray, bool, np.ndarray, tuple[float, float]]], cfg: AutoConfig,
            name: str) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Reduce the cuts to templates (see the module doc)."""
    from vidimit.detectors.template import sprite_detector

    inner = [c for c in cuts if not c[1]] or cuts
    area = np.array([int((c[0][..., 3] > 0).sum()) for c in inner])
    typical = float(np.median(area))
    agent = [c for c, a in zip(inner, area, strict=True) if 0.8 * typical <= a <= 1.25 * typical]
    if not agent:
        raise InputError("--detector auto: found no consistent moving blob to cut; pass --detector template:PNG")
    # most upright-looking first: the smallest bounding box, among whole cuts (a cut can miss pixels where the sprite
    # has the background's colour; rotation keeps the area)
    whole = np.array([int((c[0][..., 3] > 0).sum()) >= 0.97 * typical for c in agent])
    box = np.array([c[0].shape[0] * c[0].shape[1] for c in agent]) + np.where(whole, 0, 1 << 30)
    order = np.argsort(box, kind="stable")
    sprites = [agent[int(order[0])][0]]
    step = max(1, len(order) // cfg.checks)
    tested = 0
    for k in order[1::step]:
        if len(sprites) >= cfg.max_templates:
            break
        rgba, _, frame, (cx, cy) = agent[int(k)]
        tested += 1
        # covered if one of the templates alone (with its rotation search) finds it where it is; one at a time,
        # as a fresh detector's whole-frame search starts from its first sprite
        for sp in sprites:
            d = sprite_detector([sp], name).detect(frame)
            if d.found and d.score >= 0.7 and np.hypot(d.x - cx, d.y - cy) <= 2.5:
                break
        else:
            sprites.append(rgba)
    return sprites, {"agent_cuts": len(agent), "typical_area_px": typical, "tested": tested}


def build_auto(env_id: str, env_kwargs: dict[str, Any] | None = None, seed: int = 0,
               cfg: AutoConfig | None = None, name: str = "auto") -> AutoResult:
    """Play `env_id` and return a detector for its agent with the sprites it cut (see the module doc).

    Cached per (env, kwargs, seed, config) within a process: learn builds one detector for the videos and one for
    the explorer, and both must be the same.
    """
    cfg = cfg or AutoConfig()
    key = (str(env_id), repr(sorted(dict(env_kwargs or {}).items())), int(seed), cfg)
    if key not in _CACHE:
        cuts, info = collect_cuts(env_id, env_kwargs, seed, cfg)
        if not cuts:
            if info["pieces"] + info["uneven"] > 0:  # something moved, but never as one whole sprite
                raise InputError(
                    f"--detector auto: in env {env_id!r} the actions moved things, but in {info['plates']} comparisons "
                    f"never as one whole sprite ({info['pieces']} in pieces, {info['uneven']} of differing sizes: "
                    f"an agent that moves less than its own size in {cfg.horizon} steps, or that changes shape); "
                    "pass --detector template:PNG (the agent, its alpha its shape)")
            raise InputError(f"--detector auto: nothing in env {env_id!r} moved differently with different actions "
                             f"in {info['plates']} comparisons; pass --detector template:PNG")
        sprites, more = _choose(cuts, cfg, name)
        step = max(1, len(cuts) // 48)
        _CACHE[key] = (sprites, [c[0] for c in cuts[::step]][:48], {**info, **more, "templates": len(sprites)})
    sprites, sample, info = _CACHE[key]
    from vidimit.detectors.template import sprite_detector

    det = sprite_detector([s.copy() for s in sprites], name)
    det.cuts = sample  # type: ignore[attr-defined]  (for save_templates' contact sheet)
    return AutoResult(det, [s.copy() for s in sprites], sample, dict(info))


def save_templates(detector: Any, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write a detector's sprites (sprite_0.png ...) into `out_dir` and, for one that auto built, a contact sheet of
    the raw cuts into out_dir/cuts/, atomically; returns the paths written. `template:DIR` reads the sprites back
    (not the sheet: it is in a subfolder). `detector` may also be an AutoResult."""
    import cv2

    from vidimit.runs import atomic_write_bytes

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    sprites, cuts = list(getattr(detector, "sprites", [])), list(getattr(detector, "cuts", []))
    for i, s in enumerate(sprites):
        ok, buf = cv2.imencode(".png", cv2.cvtColor(s, cv2.COLOR_RGBA2BGRA))
        if not ok:
            raise InputError(f"--save-templates {out}: could not encode sprite {i} as PNG")
        atomic_write_bytes(out / f"sprite_{i}.png", buf.tobytes())
        written.append(out / f"sprite_{i}.png")
    if cuts:  # every cut on a checkerboard (transparency visible), 8 to a row, enlarged x4
        cell = max(max(c.shape[0], c.shape[1]) for c in cuts) + 2
        rows = -(-len(cuts) // 8)
        sheet = np.full((rows * cell, 8 * cell, 3), 255, np.uint8)
        yy, xx = np.mgrid[0:cell, 0:cell]
        checker = np.where(((yy // 4 + xx // 4) % 2)[..., None] == 0, 200, 150).astype(np.uint8)
        for k, c in enumerate(cuts):
            r, q = divmod(k, 8)
            tile = np.repeat(checker, 3, axis=2).copy()
            a = c[..., 3:4].astype(np.float32) / 255
            h, w = c.shape[:2]
            tile[1:1 + h, 1:1 + w] = (tile[1:1 + h, 1:1 + w] * (1 - a) + c[..., :3] * a).astype(np.uint8)
            sheet[r * cell:(r + 1) * cell, q * cell:(q + 1) * cell] = tile
        sheet = cv2.resize(sheet, (sheet.shape[1] * 4, sheet.shape[0] * 4), interpolation=cv2.INTER_NEAREST)
        ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        if ok:
            (out / "cuts").mkdir(exist_ok=True)
            atomic_write_bytes(out / "cuts" / "contact_sheet.png", buf.tobytes())
            written.append(out / "cuts" / "contact_sheet.png")
    return written
