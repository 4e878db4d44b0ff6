"""Baseline policies with stable-baselines3's ``predict`` interface.

:class:`NominalPolicy` is the paper's nominal controller (eqs. 15-18), computed from the
observation alone, so ``stable_baselines3.common.evaluation.evaluate_policy`` scores it
like any learned model. Nominal + :class:`~dbb_gym.safety.wrappers.CBFSafetyFilter` is
the paper's method. :class:`RandomPolicy` samples the action space;
:class:`ObstacleSeekingPolicy` is an adversary for testing shields.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym.control.nominal import NominalGains
from dbb_gym.envs.task import BOX_FEATURES, OBSTACLE_FEATURES


class NominalPolicy:
    """The nominal controllers as a policy for a transport env (single or vector).

    Args:
        env: the environment (any wrapper stack over ``DeformableTransportEnv`` or the
            vector env); its scales, gains, gripper count and action mode are read once.
        gains: PD gains; ``None``: the scenario's.
    """

    def __init__(self, env: Any, gains: NominalGains | None = None) -> None:
        task = env.unwrapped.task
        self.gains = gains or task.template.gains
        self.action_mode = task.action_mode
        self.num_grippers = task.num_grippers
        self.length, self.speed = task.length, task.speed
        self.yaw_rate_scale, self.unit = task.yaw_rate_scale, task.action_unit
        self.scale = task.scale

    def _u(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        g, L, V, W = self.gains, self.length, self.speed, self.yaw_rate_scale
        e_c, e_d = obs[:, 0:2] * L, obs[:, 2:5] * L
        e_theta = np.arctan2(obs[:, 5], obs[:, 6])
        c_rate, d_rate, w = obs[:, 12:14] * V, obs[:, 14:17] * V, obs[:, 17] * W
        u = np.empty((obs.shape[0], 5))
        u[:, 0:2] = -g.k1d * e_d[:, :2] - g.k2d * d_rate[:, :2]  # eq. (15)
        u[:, 2] = -g.k1r * e_theta - g.k2r * w  # eq. (16)
        u[:, 3:5] = -g.k1t * e_c - g.k2t * c_rate  # eq. (17), already in BB axes
        return u

    def _grippers(self, obs: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Eq. (9) from the observation: each gripper's world acceleration."""
        L, V, n = self.length, self.speed, self.num_grippers
        grip = obs[:, 19:19 + 4 * n].reshape(-1, n, 4)
        p, v = grip[..., 0:2] * L, grip[..., 2:4] * V
        w = obs[:, 17:18] * self.yaw_rate_scale
        c_rate = obs[:, None, 12:14] * V
        cross = lambda s, x: s[..., None] * np.stack([-x[..., 1], x[..., 0]], -1)  # noqa: E731
        p_dot = v - c_rate - cross(w, p)  # velocity relative to the rotating BB frame
        a_bb = (u[:, None, 3:5] + cross(u[:, 2:3], p) - (w * w)[..., None] * p
                + 2.0 * cross(w, p_dot) + 0.5 * u[:, None, 0:2] * np.sign(p))
        sin, cos = obs[:, 10], obs[:, 11]
        R = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)
        return np.einsum("bij,bnj->bni", R, a_bb).reshape(obs.shape[0], -1)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict``: normalised action(s) for one or a batch of observations."""
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        obs = np.atleast_2d(obs)
        u = self._u(obs)
        action = u if self.action_mode == "dbb" else self._grippers(obs, u)
        action = np.clip(action / self.unit, -1.0, 1.0).astype(np.float32)
        return (action[0] if single else action), state


class RandomPolicy:
    """Uniform random actions (seeded), with SB3's ``predict`` interface."""

    def __init__(self, env: Any, seed: int | None = None) -> None:
        self.space = env.action_space
        self.rng = np.random.default_rng(seed)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], Any]:
        """A random action of the observation's batch shape."""
        obs = np.asarray(observation)
        shape = self.space.shape
        if obs.ndim == 2 and len(shape) == 1:
            shape = (obs.shape[0], *shape)
        low, high = -1.0, 1.0
        return self.rng.uniform(low, high, size=shape).astype(np.float32), state


class ObstacleSeekingPolicy(NominalPolicy):
    """An adversary of the shield: drive the box into the nearest sensed obstacle.

    The box is accelerated at the full action scale towards the nearest sensed obstacle
    (towards the target while none is sensed) and deformed and turned by uniform random
    inputs, so it presses against the safety distance while the sheet is stretched,
    compressed and swung. A policy that learns to push (as PPO does) meets the same
    states; this one meets them at once. In ``"grippers"`` mode the same u is mapped to
    the grippers by eq. (9).

    Args:
        env: the environment (as :class:`NominalPolicy`).
        seed: seed of the random deformation inputs.
    """

    def __init__(self, env: Any, seed: int | None = None) -> None:
        super().__init__(env)
        self.rng = np.random.default_rng(seed)
        self.obstacle_start = BOX_FEATURES + 4 * self.num_grippers  # the nearest slot

    def _u(self, obs: NDArray[np.float64]) -> NDArray[np.float64]:
        j = self.obstacle_start
        nearest, valid = obs[:, j:j + 2], obs[:, j + OBSTACLE_FEATURES - 1] > 0.5
        heading = np.where(valid[:, None], nearest, -obs[:, 0:2])  # BB axes
        heading = heading / np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
        u = self.rng.uniform(-1.0, 1.0, size=(obs.shape[0], 5))
        u[:, 3:5] = heading
        return u * self.scale


class DecentralisedNominalPolicy:
    """Each agent applies its own share of the nominal eq. (9), from its own observation.

    For PettingZoo agent observations and :class:`~dbb_gym.envs.shared_vec_env.
    SharedParameterVecEnv` slots: u (eqs. 15-18) from the broadcast box part (indices
    0-18), the agent's own row of eq. (9) from its own position and velocity (19-22);
    nothing else (not even the agent's index) is needed. Reproduces the centralised
    controller exactly.

    Args:
        env: the ParallelEnv (possibly shielded) or the SharedParameterVecEnv.
        gains: PD gains; ``None``: the scenario's.
    """

    def __init__(self, env: Any, gains: NominalGains | None = None) -> None:
        task = getattr(env, "task", None) or env.unwrapped.task
        self.gains = gains or task.template.gains
        self.num_grippers = task.num_grippers
        self.length, self.speed = task.length, task.speed
        self.yaw_rate_scale, self.unit = task.yaw_rate_scale, task.gripper_scale

    def act(self, obs: NDArray[np.float64]) -> NDArray[np.float32]:
        """Normalised accelerations ``(M, 2)`` for M agent observations."""
        L, V, W = self.length, self.speed, self.yaw_rate_scale
        u = NominalPolicy._u(self, obs)  # type: ignore[arg-type]
        p, v = obs[:, 19:21] * L, obs[:, 21:23] * V
        w, c_rate = obs[:, 17] * W, obs[:, 12:14] * V

        def cross(s: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
            return s[:, None] * np.stack([-x[:, 1], x[:, 0]], -1)

        p_dot = v - c_rate - cross(w, p)
        a_bb = (u[:, 3:5] + cross(u[:, 2], p) - (w * w)[:, None] * p + 2.0 * cross(w, p_dot)
                + 0.5 * u[:, 0:2] * np.sign(p))
        sin, cos = obs[:, 10], obs[:, 11]
        a = np.stack([cos * a_bb[:, 0] - sin * a_bb[:, 1], sin * a_bb[:, 0] + cos * a_bb[:, 1]],
                     axis=-1)
        return np.clip(a / self.unit, -1.0, 1.0).astype(np.float32)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict`` for one agent observation or a batch of slots."""
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        action = self.act(np.atleast_2d(obs))
        return (action[0] if single else action), state
