"""vidimit's gymnasium envs, registered on import (so `gymnasium.make("vidimit.envs:vidimit/Flapper-v0")` works too).

`make_env` is the one place that turns a user's `--env` string into an env: it accepts any registered
gymnasium id, `module:EnvId` for third-party packages, and the short names in `ENV_ALIASES`, and it
turns gymnasium's errors into an `InputError` the CLI prints as one line.
"""

from __future__ import annotations

from typing import Any

import gymnasium

FLAPPER_ID = "vidimit/Flapper-v0"
FLAPPER_MAX_STEPS = 1000
CATCHER_ID = "vidimit/Catcher-v0"
CATCHER_MAX_STEPS = 1000

ENV_ALIASES = {"flapper": FLAPPER_ID, "catcher": CATCHER_ID}
DEFAULT_ENV_ID = FLAPPER_ID  # what `learn` and `detect` use without --env


def _register(env_id: str, entry_point: str, **kwargs: Any) -> None:
    if env_id not in gymnasium.registry:
        gymnasium.register(id=env_id, entry_point=entry_point, **kwargs)


_register(FLAPPER_ID, "vidimit.envs.flapper:FlapperEnv", max_episode_steps=FLAPPER_MAX_STEPS)
_register(CATCHER_ID, "vidimit.envs.catcher:CatcherEnv", max_episode_steps=CATCHER_MAX_STEPS)
# Other envs: add one `_register(...)` line and, if it has a short name, an ENV_ALIASES entry.


def resolve_env_id(env_id: str) -> str:
    """A short alias ("flapper") -> its gymnasium id; anything else is returned as given."""
    return ENV_ALIASES.get(env_id, env_id)


def make_env(env_id: str, render_mode: str | None = "rgb_array", **kwargs: Any) -> gymnasium.Env:
    """`gymnasium.make` with vidimit's envs registered and user-facing errors as `InputError`."""
    from vidimit.errors import InputError

    env_id = resolve_env_id(env_id)
    try:
        return gymnasium.make(env_id, render_mode=render_mode, **kwargs)
    except gymnasium.error.Error as e:  # NameNotFound, VersionNotFound, NamespaceNotFound, ...
        known = ", ".join([*sorted(ENV_ALIASES), FLAPPER_ID, CATCHER_ID])
        raise InputError(f"unknown env {env_id!r} ({e}); try one of: {known}, or module:EnvId") from None
    except ModuleNotFoundError as e:
        raise InputError(f"env {env_id!r}: cannot import module {e.name!r}") from None
    except TypeError as e:
        raise InputError(f"env {env_id!r}: bad env arguments {kwargs} ({e})") from None
    except (ValueError, AttributeError) as e:  # an env's own check of its arguments
        raise InputError(f"env {env_id!r}: cannot be made with {kwargs} ({e})") from None

# The obstacle avoider (issue 6, engineer E): 1 or 2 obstacles via `n_obstacles`.
OBSTACLES_ID = "vidimit/Obstacles-v0"
ENV_ALIASES["obstacles"] = OBSTACLES_ID
_register(OBSTACLES_ID, "vidimit.envs.obstacles:ObstaclesEnv", max_episode_steps=200)
