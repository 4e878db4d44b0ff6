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

from dbb_gym.control.nominal import NominalGains
from dbb_gym.envs.vector_env import VectorLayer
from dbb_gym.policies import RESIDUAL_SPACES, ResidualPolicy, _Residual

__all__ = ["RESIDUAL_SPACES", "ResidualAction", "ResidualPolicy", "ResidualVectorAction"]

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
