"""`flapper[:THEME]`: the default detector for the built-in Flapper env.

It is the template detector given the env's own bird sprites (`vidimit.envs.flapper.bird_sprites`),
so the default and `template:` share one implementation and one set of accuracy figures. A colour
key was tried first and dropped: mp4v's chroma (subsampled and coarsely quantised) moves the bird's
yellow by more than the gap between it and the scene's colours, so keyed pixels came and went.
"""

from __future__ import annotations

from vidimit.detectors.template import TemplateConfig, TemplateDetector
from vidimit.errors import InputError


def make_flapper_detector(arg: str, cfg: TemplateConfig | None = None) -> TemplateDetector:
    """`flapper` or `flapper:THEME` (a preset name of vidimit.envs.flapper.THEMES, e.g. night)."""
    from vidimit.envs.flapper import THEMES, bird_sprites

    if arg and arg not in THEMES:
        raise InputError(f"bad detector spec 'flapper:{arg}': unknown theme; presets: {', '.join(THEMES)}")
    theme = THEMES[arg] if arg else None
    return TemplateDetector(bird_sprites(theme), cfg, name=f"flapper:{arg}" if arg else "flapper")
