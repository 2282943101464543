"""The env's own detector: template matching on the sprites the env declares, for any env that declares them.

An env opts in by giving its class (or instance) a static `agent_sprites(variant: str = "") -> list[RGBA]`:
the agent's animation frames as RGBA uint8 [h, w, 4], alpha = mask, as `template:` would load them from PNGs.
`variant` picks a look the env can be made with (e.g. a colour theme; "" = the default; ValueError if
unknown). Nothing here knows which game it is: the built-in envs are found through their registered entry
points like any other, and the detector is the same `TemplateDetector` a user's PNGs would build.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

import numpy as np

from vidimit.detectors.base import Detector
from vidimit.detectors.template import TemplateConfig, sprite_detector
from vidimit.errors import InputError


def env_class(env_id: str) -> Any:
    """The class (or factory) a gymnasium id's registration makes, without making an env; None if unknown."""
    import gymnasium

    import vidimit.envs  # noqa: F401  (registers vidimit's envs)
    from vidimit.envs import resolve_env_id

    env_id = resolve_env_id(env_id)
    module, sep, name = env_id.rpartition(":")
    if sep:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError:
            return None
        env_id = name
    try:
        entry = gymnasium.spec(env_id).entry_point
    except gymnasium.error.Error:
        return None
    if callable(entry):
        return entry
    mod, _, attr = str(entry).partition(":")
    try:
        return getattr(importlib.import_module(mod), attr)
    except (ModuleNotFoundError, AttributeError):
        return None


def declared_sprites(env_id: str) -> Callable[[str], list[np.ndarray]] | None:
    """The env's `agent_sprites` function, or None when the env declares no sprites."""
    fn = getattr(env_class(env_id), "agent_sprites", None)
    return fn if callable(fn) else None


def make_env_detector(env_id: str, variant: str = "", name: str | None = None,
                      cfg: TemplateConfig | None = None) -> Detector:
    """The detector for `env_id`'s declared sprites (`template.sprite_detector`: template matching, or the shape
    detector for a one-colour sprite); InputError if it declares none or not this variant."""
    fn = declared_sprites(env_id)
    if fn is None:
        raise InputError(f"env {env_id!r} declares no agent sprites (agent_sprites); pass --detector "
                         "template:PATH[,PATH...]")
    try:
        sprites = [np.ascontiguousarray(s, np.uint8) for s in fn(variant)]
    except ValueError as e:
        raise InputError(f"bad detector spec {name or env_id!r}: {e}") from None
    return sprite_detector(sprites, name or f"env:{env_id}", cfg)
