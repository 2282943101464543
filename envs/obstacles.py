"""A 2D point agent under position control that must reach a target around circular obstacles.

The paper's "2D obstacle avoider" (section 3.2, figure 2a). The dynamics (phi' = phi + bounded step) are
the same for one and two obstacles, which is what lets a dynamics model learned on the one-obstacle task
be reused, frozen, on the two-obstacle task (one-shot transfer).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

ARENA_SIZE = 10.0  # the square arena is [0, ARENA_SIZE]^2, arbitrary length units
MAX_STEP = 0.25  # largest change of x (and of y) per step; the action is scaled by it
AGENT_RADIUS = 0.15
TARGET_RADIUS = 0.3  # arrival when the agent's centre is within this distance of the target
OBSTACLE_RADIUS = 0.8
START_MIN_DIST = 6.0  # agent and target start at least this far apart
OBSTACLE_CLEARANCE = 0.9  # free space beyond the collision radius kept around start, target, between obstacles
PROGRESS_REWARD = 10.0  # per unit of distance gained towards the target
COLLISION_REWARD = -100.0
ARRIVAL_REWARD = 100.0
MAX_EPISODE_STEPS = 200
RENDER_SIZE = 256  # rgb_array frames are RENDER_SIZE x RENDER_SIZE


class ObstaclesEnv(gym.Env):
    """Reach the target without touching the obstacles.

    ## Action space
    `Box(-1, 1, (2,), float32)`: the wanted change of the agent's (x, y), in units of `MAX_STEP`.
    Position control: the agent moves by `MAX_STEP * clip(action, -1, 1)` and is then clipped to the arena.

    ## Observation space
    `Box(float32)` of size `8 + 4 * n_obstacles`, in arena units (arena is `[0, ARENA_SIZE]^2`):

    | index               | meaning                                                |
    |---------------------|--------------------------------------------------------|
    | 0, 1                | agent x, y (this is phi: `PHI_SLICE`)                  |
    | 2, 3                | target x, y                                            |
    | 4 .. 4+2n-1         | obstacle centres x, y (each obstacle in turn)          |
    | 4+2n, 5+2n          | agent velocity: its change of position at the last step |
    | 6+2n, 7+2n          | target minus agent                                     |
    | 8+2n .. 8+4n-1      | each obstacle centre minus agent                       |

    All obstacles have radius `OBSTACLE_RADIUS`, the agent `AGENT_RADIUS`.

    ## Reward (used for evaluation only; vidimit never sees it unless an experiment says so)
    Per step: `PROGRESS_REWARD * (previous distance to target - new distance)`, plus `COLLISION_REWARD`
    when the agent touches an obstacle (distance between centres < `OBSTACLE_RADIUS + AGENT_RADIUS`), plus
    `ARRIVAL_REWARD` on arrival (distance to target < `TARGET_RADIUS`). A perfect straight run from a start
    at distance d earns about `PROGRESS_REWARD * d + ARRIVAL_REWARD`.

    ## Start
    Agent and target uniform in the arena (at least `START_MIN_DIST` apart, `OBSTACLE_CLEARANCE` from the
    walls); obstacles (at least `OBSTACLE_RADIUS + OBSTACLE_CLEARANCE + 0.5` from the walls) near the
    straight segment between them (at 1/2 of the way for one obstacle, at 0.3 and 0.7 for two, offset
    sideways by up to 0.6 radius) so that going straight collides, with at least
    `OBSTACLE_CLEARANCE` of free space around the start, the target and between obstacles.

    ## Episode end
    Terminated on arrival or collision; truncated after `MAX_EPISODE_STEPS` (registered as max_episode_steps).

    ## Arguments
    `n_obstacles` (1 or 2), `render_mode` (None or "rgb_array").
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, n_obstacles: int = 1, render_mode: str | None = None):
        if n_obstacles not in (1, 2):
            raise ValueError(f"n_obstacles must be 1 or 2, got {n_obstacles!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.n_obstacles = int(n_obstacles)
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        dim = 8 + 4 * self.n_obstacles
        self.observation_space = spaces.Box(-ARENA_SIZE, ARENA_SIZE, shape=(dim,), dtype=np.float32)
        self.agent = np.zeros(2)
        self.target = np.zeros(2)
        self.obstacles = np.zeros((self.n_obstacles, 2))
        self.velocity = np.zeros(2)
        self._surface = None

    # --- the state -------------------------------------------------------------------------------
    def _obs(self) -> np.ndarray:
        rel_obs = (self.obstacles - self.agent).ravel()
        obs = np.concatenate([self.agent, self.target, self.obstacles.ravel(), self.velocity,
                              self.target - self.agent, rel_obs])
        return obs.astype(np.float32)

    def _info(self) -> dict[str, Any]:
        return {
            "agent_pos": self.agent.copy(),
            "target_pos": self.target.copy(),
            "obstacles": self.obstacles.copy(),
            "distance": float(np.linalg.norm(self.target - self.agent)),
            "collided": self._collided(),
            "arrived": self._arrived(),
        }

    def _collided(self) -> bool:
        d = np.linalg.norm(self.obstacles - self.agent, axis=1)
        return bool(np.any(d < OBSTACLE_RADIUS + AGENT_RADIUS))

    def _arrived(self) -> bool:
        return bool(np.linalg.norm(self.target - self.agent) < TARGET_RADIUS)

    # --- gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        lo, hi = OBSTACLE_CLEARANCE, ARENA_SIZE - OBSTACLE_CLEARANCE
        while True:  # rejection sampling; succeeds within a few tries
            agent = rng.uniform(lo, hi, size=2)
            target = rng.uniform(lo, hi, size=2)
            seg = target - agent
            length = float(np.linalg.norm(seg))
            if length < START_MIN_DIST:
                continue
            normal = np.array([-seg[1], seg[0]]) / length
            fracs = [0.5] if self.n_obstacles == 1 else [0.3, 0.7]
            obstacles = np.array([agent + f * seg + normal * rng.uniform(-0.6, 0.6) * OBSTACLE_RADIUS
                                  for f in fracs])
            free = OBSTACLE_RADIUS + AGENT_RADIUS + OBSTACLE_CLEARANCE
            wall = OBSTACLE_RADIUS + OBSTACLE_CLEARANCE + 0.5  # room to go round on either side
            if np.any(obstacles < wall) or np.any(obstacles > ARENA_SIZE - wall):
                continue
            if np.any(np.linalg.norm(obstacles - agent, axis=1) < free):
                continue
            if np.any(np.linalg.norm(obstacles - target, axis=1) < free):
                continue
            if self.n_obstacles == 2 and np.linalg.norm(obstacles[0] - obstacles[1]) < 2 * free:
                continue
            break
        self.agent, self.target, self.obstacles = agent, target, obstacles
        self.velocity = np.zeros(2)
        if self.render_mode == "rgb_array":
            self.render()
        return self._obs(), self._info()

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        d_before = float(np.linalg.norm(self.target - self.agent))
        new = np.clip(self.agent + MAX_STEP * a, 0.0, ARENA_SIZE)
        self.velocity = new - self.agent
        self.agent = new
        d_after = float(np.linalg.norm(self.target - self.agent))
        reward = PROGRESS_REWARD * (d_before - d_after)
        collided, arrived = self._collided(), self._arrived()
        if collided:
            reward += COLLISION_REWARD
        elif arrived:
            reward += ARRIVAL_REWARD
        return self._obs(), float(reward), bool(collided or arrived), False, self._info()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        import pygame  # lazy: only rendering needs it (vidimit's import set SDL to headless)

        if self._surface is None:
            self._surface = pygame.Surface((RENDER_SIZE, RENDER_SIZE))
        s = RENDER_SIZE / ARENA_SIZE

        def px(p: np.ndarray) -> tuple[int, int]:  # y up in the arena, down on screen
            return round(p[0] * s), round((ARENA_SIZE - p[1]) * s)

        surf = self._surface
        surf.fill((245, 245, 240))
        for o in self.obstacles:
            pygame.draw.circle(surf, (90, 90, 100), px(o), max(1, round(OBSTACLE_RADIUS * s)))
        pygame.draw.circle(surf, (40, 170, 60), px(self.target), max(2, round(TARGET_RADIUS * s)))
        pygame.draw.circle(surf, (210, 50, 40), px(self.agent), max(2, round(AGENT_RADIUS * s)))
        return np.frombuffer(pygame.image.tobytes(surf, "RGB"), np.uint8).reshape(RENDER_SIZE, RENDER_SIZE, 3).copy()

    def close(self):
        self._surface = None

    def expert(self) -> ObstaclesExpert:
        """The hand-made expert (vidimit.envs.experts.get_expert finds it here)."""
        return ObstaclesExpert(self)


PHI_SLICE = (0, 1)  # phi = the agent's (x, y): the part of the state the action moves
PHI_NAMES = ("x", "y")
EXPERT_MARGIN = 0.6  # the expert keeps this much extra distance from every obstacle's collision circle


def _rotate(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _tangent(c: np.ndarray, safe: float, prefer: np.ndarray) -> np.ndarray:
    """Unit direction along the tangent from the agent to the circle (centre `c` relative to the agent, radius
    `safe`) on the side nearer `prefer`; on or inside the circle, perpendicular to the radius and a bit outwards."""
    d_c = float(np.linalg.norm(c))
    u = c / d_c
    half = math.asin(safe / d_c) if d_c > safe else math.pi / 2
    direction = max((_rotate(u, half), _rotate(u, -half)), key=lambda v: float(v @ prefer))
    if d_c < safe:
        direction = direction - 0.5 * u
        direction /= np.linalg.norm(direction)
    return direction


def heuristic(env: ObstaclesEnv, obs: np.ndarray) -> np.ndarray:
    """The hand-made expert: head for the target; when the straight line to it crosses an obstacle's safety
    circle (collision radius + `EXPERT_MARGIN`), follow the tangent of that circle on the side nearer the
    target direction.

    Why it never collides: a point on a tangent line of a circle is never closer to its centre than the
    radius, and from on the circle a step perpendicular to the radius moves outwards; so starting outside
    the safety circle the agent never enters it. The env keeps obstacles far enough apart that the two
    safety circles never overlap. Reads only `obs` (`env` for the obstacle count), gymnasium style.
    """
    n = env.unwrapped.n_obstacles if hasattr(env, "unwrapped") else env.n_obstacles
    obs = np.asarray(obs, dtype=np.float64)
    agent, target = obs[0:2], obs[2:4]
    obstacles = obs[4:4 + 2 * n].reshape(n, 2)
    to_target = target - agent
    dist = float(np.linalg.norm(to_target))
    if dist < 1e-9:
        return np.zeros(2, np.float32)
    direction = to_target / dist
    safe = OBSTACLE_RADIUS + AGENT_RADIUS + EXPERT_MARGIN
    goal_dir = direction
    order = np.argsort(np.linalg.norm(obstacles - agent, axis=1))
    for i in order:  # the nearest obstacle that blocks the straight line decides the detour
        c = obstacles[i] - agent
        along = float(c @ goal_dir)
        if along <= 0 or along > dist + safe:
            continue  # behind us, or beyond the target
        if float(np.linalg.norm(c - along * goal_dir)) >= safe:
            continue
        direction = _tangent(c, safe, goal_dir)
        break
    step = min(MAX_STEP, dist)
    for j in range(n):  # a detour round one obstacle must not lead into the other's safety circle
        c = obstacles[j] - agent
        if np.linalg.norm(c - step * direction) < safe and float(c @ direction) > 0:
            direction = _tangent(c, safe, direction)
    # per-axis bound: scale so that the larger component fits [-1, 1] without changing the direction
    a = direction * step / MAX_STEP
    a /= max(1.0, float(np.max(np.abs(a))))
    return a.astype(np.float32)


class ObstaclesExpert:
    """`heuristic` behind the expert registry's interface: `reset()` and `act(obs, info) -> action`."""

    def __init__(self, env: gym.Env):
        self.env = env

    def reset(self) -> None:
        pass

    def act(self, obs: np.ndarray, info: dict | None = None) -> np.ndarray:
        return heuristic(self.env, obs)


OBSTACLES_ID = "vidimit/Obstacles-v0"  # registered in vidimit/envs/__init__.py (max_episode_steps 200)
