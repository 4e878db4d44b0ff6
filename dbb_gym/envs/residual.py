"""Residual policies: an agent's action corrects a nominal controller's.

``ResidualAction(env, gains="fast", scale=0.3)`` makes the applied action
``clip(a_nominal(obs) + scale * w * a, -1, 1)``, with ``a_nominal`` the
:class:`~dbb_gym.policies.NominalPolicy` of the given gains on the observation the agent
saw; ``ResidualVectorAction`` does the same for a vector env. The authority ``w`` is 1, or
with ``fade = r > 0`` it fades with the centre error ``|e_c|``: 0 within r of the target,
rising linearly to 1 at 2 r. The nominal PD then acts alone on the last approach, so a
learned correction cannot shift its equilibrium (a PD's steady-state error is the
residual over its gain: a bias of 0.01 against k_1t = 0.1 already misses the centre
tolerance). A zero action is the nominal controller, so a learner starts from it and its
exploration noise is ``scale`` times smaller. The spaces are unchanged; a shield anywhere
in the stack filters what reaches the task (``dbb_gym.engine.shield``).
``dbb_gym.envs.sb3.ResidualVecEnv`` is the SB3 VecEnv form (also over the shared-parameter
env, correcting the decentralised controller), :class:`ResidualPolicy` the policy form.
Each maps ``info["applied_action"]`` into the agent's space, ``clip((a_applied -
a_nominal) / (scale w), -1, 1)``: the agent's action the applied (safe) one corresponds
to, what ``--train-on-applied`` learns from.

``space="box"`` (agent observations only: the shared-parameter VecEnv, a PettingZoo
agent) makes each agent's action a correction of the box input instead, ``a in [-1,
1]^5`` in the unit of the centralised ``"dbb"`` action mode: the agent applies its own
row of eq. (9) to ``u_nominal + scale w s a`` (``s`` = that unit). When the agents agree
on ``a`` the team's accelerations are those of one box input, which the box model (and
the shield's ``residual="drop"``) keeps whole; a per-gripper correction is not, in
general. Its applied action in the agent's space is the proposed one plus the least-norm
change of ``a`` that gives the applied acceleration.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym.control.nominal import NominalGains
from dbb_gym.envs.vector_env import VectorLayer
from dbb_gym.policies import DecentralisedNominalPolicy, NominalPolicy

#: What an agent's action corrects: its own action, or (agent observations) the box input.
RESIDUAL_SPACES = ("action", "box")


class _Residual:
    """The nominal part, the authority and the sum, shared by the wrappers and the policy."""

    def _setup(self, env: Any, gains: NominalGains | str, scale: float, fade: float,
               nominal: Any = None, space: str = "action") -> None:
        self.scale = check.in_range("scale", scale, 0.0, 2.0)
        self.fade = check.non_negative("fade", fade)
        self.space = check.one_of("space", space, RESIDUAL_SPACES)
        self.nominal: Any = NominalPolicy(env, gains=gains) if nominal is None else nominal
        if space == "box" and not isinstance(self.nominal, DecentralisedNominalPolicy):
            raise ValueError("space='box' needs agent observations (a SharedParameterVecEnv "
                             "or DecentralisedNominalPolicy): the centralised 'dbb' action "
                             "mode already corrects the box input")
        self._obs: Any = None

    @property
    def action_dim(self) -> int | None:
        """The agent's action length when it differs from the env's (5 in box space)."""
        return 5 if self.space == "box" else None

    def authority(self, obs: Any) -> NDArray[np.float64]:
        """``w`` of the module docstring for observations ``(M, dim)``, ``(M,)``."""
        o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        if self.fade == 0.0:
            return np.ones(len(o))
        distance = np.linalg.norm(self.nominal.layout.box(o).center_error, axis=1)
        return np.clip(distance / self.fade - 1.0, 0.0, 1.0)

    def _applied(self, action: Any) -> NDArray[np.float32]:
        if self._obs is None:
            raise RuntimeError("reset the environment before stepping it")
        a = np.asarray(action, dtype=np.float64)
        if self.space == "box":
            return self._applied_box(np.atleast_2d(a)).reshape(
                a.shape[:-1] + (2,)).astype(np.float32)
        self._base = self.nominal.predict(self._obs)[0].astype(np.float64)
        w = self.authority(self._obs).reshape(-1, 1) if a.ndim == 2 else \
            self.authority(self._obs)[0]
        self._gain = self.scale * w
        return np.clip(self._base + self._gain * a, -1.0, 1.0).astype(np.float32)

    def _applied_box(self, a: NDArray[np.float64]) -> NDArray[np.float64]:
        """Each agent's row of eq. (9) for its corrected box input (``(M, 5)`` -> ``(M, 2)``)."""
        nominal: DecentralisedNominalPolicy = self.nominal  # checked in _setup
        obs = np.atleast_2d(np.asarray(self._obs, dtype=np.float64))
        gain = self.scale * self.authority(obs)[:, None] * nominal.box_unit  # (M, 1)
        self._proposed = a
        self._accel = nominal.act(obs, correction=gain * a).astype(np.float64)
        self._pinv = np.linalg.pinv(nominal.row_jacobian(obs) * gain[:, :, None])
        return self._accel

    def _agent_space(self, info: dict[str, Any]) -> None:
        """``info["applied_action"]`` (also in a vector info's ``final_info``), agent's space."""
        for record in (info, info.get("final_info")):
            if isinstance(record, dict) and "applied_action" in record:
                record["applied_action"] = self._undo(record["applied_action"])

    def _undo(self, applied: Any, rows: Any = Ellipsis) -> NDArray[np.float64]:
        """The agent's action (of the last step's ``rows``) that gives ``applied``, in [-1, 1]."""
        applied = np.asarray(applied, dtype=np.float64)
        if self.space == "box":  # the proposed action plus the least-norm change
            change = applied.reshape(-1, 2) - self._accel[rows].reshape(-1, 2)
            agent = self._proposed[rows].reshape(-1, 5) + np.einsum(
                "mij,mj->mi", self._pinv[rows].reshape(-1, 5, 2), change)
            return np.clip(agent.reshape(applied.shape[:-1] + (5,)), -1.0, 1.0)
        base, gain = self._base[rows], np.broadcast_to(self._gain[rows], applied.shape)
        change = np.divide(applied - base, gain, out=np.zeros_like(applied),
                           where=gain > 0.0)  # no authority: any action would do
        return np.clip(change, -1.0, 1.0)


class _GymResidual(_Residual):
    """Gymnasium's ``reset`` and ``step`` of both wrappers (first in their bases)."""

    env: Any

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self._obs, info = self.env.reset(**kwargs)
        return self._obs, info

    def step(self, action: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Apply the nominal action plus the scaled agent's one (``(B, ...)`` batched)."""
        self._obs, reward, terminated, truncated, info = self.env.step(self._applied(action))
        self._agent_space(info)
        return self._obs, reward, terminated, truncated, info


class ResidualAction(_GymResidual, gym.Wrapper[Any, Any, Any, Any],
                     gym.utils.RecordConstructorArgs):
    """Gymnasium wrapper: the agent's action is added to the nominal one (module docstring).

    Args:
        env: a transport env (any wrapper stack over it) with flat observations.
        gains: the nominal controller's gains (as :class:`~dbb_gym.policies.NominalPolicy`).
        scale: weight of the agent's action, in [0, 2].
        fade: the centre error (m, >= 0) within which the agent's authority is 0 (full
            from twice that); 0: full authority everywhere.
        space: ``"action"`` (``"box"`` needs agent observations; module docstring).
    """

    def __init__(self, env: gym.Env[Any, Any], gains: NominalGains | str = "fast",
                 scale: float = 0.3, fade: float = 0.0, space: str = "action") -> None:
        gym.utils.RecordConstructorArgs.__init__(self, gains=gains, scale=scale, fade=fade)
        gym.Wrapper.__init__(self, env)
        self._setup(env, gains, scale, fade, space=space)


class ResidualVectorAction(_GymResidual, VectorLayer):
    """:class:`ResidualAction` for a vector env (actions and observations ``(B, ...)``)."""

    def __init__(self, env: Any, gains: NominalGains | str = "fast", scale: float = 0.3,
                 fade: float = 0.0, space: str = "action") -> None:
        VectorLayer.__init__(self, env)
        self._setup(env, gains, scale, fade, space=space)


class ResidualPolicy(_Residual):
    """A trained correction and the nominal controller it corrects, as one policy.

    ``predict(obs)`` returns what the residual wrappers apply for the model's action on
    ``obs``: for evaluating a residual model where no wrapper sits, e.g. one agent of the
    PettingZoo env with :class:`~dbb_gym.policies.DecentralisedNominalPolicy`.

    Args:
        model: anything with SB3's ``predict``.
        nominal: the nominal policy (``predict`` on the same observations).
        scale: as for :class:`ResidualAction`.
        fade: as for :class:`ResidualAction`.
        space: as for :class:`~dbb_gym.envs.sb3.ResidualVecEnv` (``"box"`` with a
            :class:`~dbb_gym.policies.DecentralisedNominalPolicy`).
    """

    def __init__(self, model: Any, nominal: Any, scale: float = 0.3, fade: float = 0.0,
                 space: str = "action") -> None:
        self.model = model
        self._setup(None, "fast", scale, fade, nominal, space)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict``: the nominal action plus the model's scaled correction."""
        action, state = self.model.predict(observation, state, episode_start, deterministic)
        self._obs = np.asarray(observation)
        return self._applied(action), state
