"""The model-free side of continuous Algorithm 1: what DDPG (stable-baselines3) plays, and the one network it
shares with the model-based policy.

`ExplorerEnv` standardises the observation with the demo statistics (the shared policy's input), replaces the
reward by eq. 1 from the predictor (or keeps the env's, reward="true"), records every transition's phi into the
replay buffer, and can end an episode when phi leaves the expert's box (the leash, vidimit.continuous).
"""

from __future__ import annotations

import numpy as np


def explorer_env_class():
    import gymnasium as gym

    class ExplorerEnv(gym.Wrapper):
        """What DDPG plays: observations standardised with the demo statistics (the shared policy's input),
        the reward replaced by eq. 1 (or kept, reward="true"), and every transition's phi added to `buffer`.

        The true returns of finished episodes are kept in `episode_returns` for the curve.
        """

        def __init__(self, env, phi_slice, mean, std, buffer, predictor=None, reward_cfg=None, reward_idx=None,
                     leash=None):
            super().__init__(env)
            self.leash = leash  # (low [D], high [D]) or None: the episode ends when phi leaves this box
            self.leashed = 0  # episodes ended by the leash
            self.phi_slice, self.mean, self.std = np.asarray(phi_slice), mean, std
            self.buffer, self.predictor = buffer, predictor
            self.reward_cfg, self.reward_idx = reward_cfg, reward_idx
            S = env.observation_space.shape[0]
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(S,), dtype=np.float32)
            self.episode_returns: list[float] = []
            self.estimated_returns: list[float] = []
            self._raw = None
            self._pred = None
            self._ret = self._est = 0.0

        def _norm(self, obs):
            return ((np.asarray(obs, np.float32) - self.mean) / self.std).astype(np.float32)

        def reset(self, **kw):
            obs, info = self.env.reset(**kw)
            self._raw = np.asarray(obs, np.float32)
            self._ret = self._est = 0.0
            if self.predictor is not None:
                self.predictor.reset()
                self._pred = self.predictor.step(self._raw[self.phi_slice], self._raw)
            return self._norm(obs), info

        def step(self, action):
            from vidimit.reward import heuristic_reward

            obs, r_true, term, trunc, info = self.env.step(action)
            raw = np.asarray(obs, np.float32)
            phi, nphi = self._raw[self.phi_slice], raw[self.phi_slice]
            if self.predictor is not None:
                r_est = float(heuristic_reward(self._pred[self.reward_idx], nphi[self.reward_idx], self.reward_cfg))
                self._pred = self.predictor.step(nphi, raw)
            else:
                r_est = float(r_true)
            self.buffer.add(phi, np.asarray(action, np.float32), nphi, r_est if self.predictor is not None else 0.0)
            self._raw = raw
            self._ret += float(r_true)
            self._est += r_est
            if self.leash is not None and not (term or trunc) and (
                    np.any(nphi < self.leash[0]) or np.any(nphi > self.leash[1])):
                term = True
                self.leashed += 1
            if term or trunc:
                self.episode_returns.append(self._ret)
                self.estimated_returns.append(self._est)
            reward = r_est if self.predictor is not None else float(r_true)
            return self._norm(obs), reward, term, trunc, info

    return ExplorerEnv


def copy_actor_into_policy(policy, ddpg) -> None:
    """policy.mu <- DDPG actor (after DDPG's own updates)."""
    policy.mu.load_state_dict(ddpg.actor.mu.state_dict())


def copy_policy_into_actor(policy, ddpg) -> None:
    """DDPG actor and its target <- policy.mu (after a model-based update): one network, two learners."""
    ddpg.actor.mu.load_state_dict(policy.mu.state_dict())
    ddpg.actor_target.mu.load_state_dict(policy.mu.state_dict())
