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


class ActionIndex(gymnasium.ActionWrapper):
    """vidimit's discrete actions are the indices 0..n-1 (the policy's logits, inferred/, truth/, evaluate's
    counts); an env whose `Discrete` space starts elsewhere (gymnasium's `Discrete(3, start=-1)`: left, stay,
    right) is given `start + i` for index i. `make_env` wraps such an env, so no stage has to know."""

    def __init__(self, env: gymnasium.Env):
        super().__init__(env)
        self.start = int(env.action_space.start)
        self.action_space = gymnasium.spaces.Discrete(int(env.action_space.n))

    def action(self, action: Any) -> Any:
        return type(self.env.action_space.start)(self.start + int(action))


def action_start(env: Any) -> int:
    """The env's own action for vidimit's action 0 (0 unless `make_env` wrapped it in `ActionIndex`)."""
    return env.start if isinstance(env, ActionIndex) else 0


def make_env(env_id: str, render_mode: str | None = "rgb_array", **kwargs: Any) -> gymnasium.Env:
    """`gymnasium.make` with vidimit's envs registered and user-facing errors as `InputError`; a `Discrete`
    action space that does not start at 0 is seen through `ActionIndex`, and an env whose constructor takes no
    `render_mode` is made without one (what its `render()` gives is checked where frames are read)."""
    from vidimit.errors import InputError

    env_id = resolve_env_id(env_id)
    try:
        try:
            env = gymnasium.make(env_id, render_mode=render_mode, **kwargs)
        except TypeError as e:
            if render_mode is None or "render_mode" not in str(e):
                raise
            # an env that takes no render_mode (it renders one way): made without it; render_rgb checks its frames
            env = gymnasium.make(env_id, **kwargs)
        space = env.action_space
        if isinstance(space, gymnasium.spaces.Discrete) and int(space.start) != 0:
            env = ActionIndex(env)
        return env
    except gymnasium.error.Error as e:  # NameNotFound, VersionNotFound, NamespaceNotFound, ...
        known = ", ".join([*sorted(ENV_ALIASES), FLAPPER_ID, CATCHER_ID])
        raise InputError(f"unknown env {env_id!r} ({e}); try one of: {known}, or module:EnvId") from None
    except ModuleNotFoundError as e:  # gymnasium re-raises the import's error without its name
        missing = e.name or getattr(e.__cause__, "name", None) or env_id.partition(":")[0]
        raise InputError(f"env {env_id!r}: no module named {missing!r}; is it on PYTHONPATH?") from None
    except ImportError as e:  # the module is there but its own imports fail
        raise InputError(f"env {env_id!r}: its module failed to import ({e})") from None
    except TypeError as e:
        raise InputError(f"env {env_id!r}: bad env arguments {kwargs} ({e})") from None
    except (ValueError, AttributeError) as e:  # an env's own check of its arguments
        raise InputError(f"env {env_id!r}: cannot be made with {kwargs} ({e})") from None

# The obstacle avoider (issue 6, engineer E): 1 or 2 obstacles via `n_obstacles`.
OBSTACLES_ID = "vidimit/Obstacles-v0"
ENV_ALIASES["obstacles"] = OBSTACLES_ID
_register(OBSTACLES_ID, "vidimit.envs.obstacles:ObstaclesEnv", max_episode_steps=200)
