"""The CBF-QP as Gymnasium wrappers: shield any policy's actions.

:class:`CBFSafetyFilter` wraps a :class:`~dbb_gym.envs.transport_env.DeformableTransportEnv`
(possibly under other wrappers), :class:`CBFSafetyVectorFilter` the native vector env.
Both filter the incoming normalised action through one
:class:`~dbb_gym.safety.filter.CBFQPFilter` built from the environment's identified model
and scenario (box bound = the action scale; see
:meth:`dbb_gym.envs.task.TaskBatch.filter_config`) and write ``info["cbf"]``:

| key | meaning |
|---|---|
| ``status`` | ``"optimal"``, ``"relaxed"`` or ``"fallback"`` |
| ``slack`` | largest slack of the relaxed QP (0 when optimal) |
| ``correction`` | ``|u_safe - u_nominal|_2`` (physical units) |
| ``active`` | CBF and limit rows active at the solution |
| ``solve_time`` | seconds |

``timing=False`` reports ``solve_time`` as 0.0, which makes ``info`` a deterministic
function of the seed and actions (Gymnasium's ``check_env`` compares infos of repeated
rollouts; a wall-clock time can never pass that comparison).

In ``"grippers"`` mode the joint gripper action is projected on u through eq. (9), filtered
and mapped back; ``residual="drop"`` (default) removes the part of the action that u
cannot express (the certificate covers only motion the DBB model describes), ``"keep"``
passes it through unfiltered.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv, VectorWrapper

from dbb_gym.safety.filter import CBFQPFilter, FilterResult

RESIDUAL_MODES = ("drop", "keep")


def build_filter(task: Any, form: str | None, working_set: int | None) -> CBFQPFilter:
    """The CBF-QP of an environment engine (``TaskBatch``), with optional overrides."""
    overrides: dict[str, Any] = {}
    if form is not None:
        overrides["form"] = form
    if working_set is not None:
        overrides["working_set"] = working_set
    return CBFQPFilter(task.model, task.filter_config(**overrides))


class CBFSafetyFilter(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Shield a transport environment's actions with the CBF-QP (module docstring).

    Args:
        env: an environment whose ``unwrapped`` is a ``DeformableTransportEnv``.
        form: CBF form, ``"exact"`` or ``"paper"``; ``None``: the scenario's.
        working_set: QP working-set size; ``None``: the scenario's.
        residual: ``"drop"`` or ``"keep"`` (``"grippers"`` mode only).
        timing: report the wall-clock ``solve_time`` (else 0.0, for deterministic infos).
    """

    def __init__(self, env: gym.Env[Any, Any], form: str | None = None,
                 working_set: int | None = None, residual: str = "drop",
                 timing: bool = True) -> None:
        if residual not in RESIDUAL_MODES:
            raise ValueError(f"residual must be one of {RESIDUAL_MODES}, got {residual!r}")
        gym.utils.RecordConstructorArgs.__init__(self, form=form, working_set=working_set,
                                                 residual=residual, timing=timing)
        gym.Wrapper.__init__(self, env)
        task = getattr(env.unwrapped, "task", None)
        if task is None:
            raise ValueError("CBFSafetyFilter needs a dbb_gym DeformableTransportEnv underneath")
        self.task = task
        self.residual = residual
        self.timing = timing
        self.shield = build_filter(task, form, working_set)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self.shield.reset()
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        actions = self.task.check_actions(action)
        safe, (result,) = self.task.shield(actions, self.shield, self.residual)
        obs, reward, terminated, truncated, info = self.env.step(
            safe[0].astype(np.asarray(action).dtype))
        info["cbf"] = result.to_dict()
        if not self.timing:
            info["cbf"]["solve_time"] = 0.0
        return obs, reward, terminated, truncated, info


class CBFSafetyVectorFilter(VectorWrapper):
    """The shield for :class:`~dbb_gym.envs.vector_env.DeformableTransportVectorEnv`.

    ``infos["cbf"]`` holds one dict of arrays (one entry per sub-environment).
    """

    def __init__(self, env: VectorEnv, form: str | None = None,
                 working_set: int | None = None, residual: str = "drop",
                 timing: bool = True) -> None:
        super().__init__(env)
        self.timing = timing
        if residual not in RESIDUAL_MODES:
            raise ValueError(f"residual must be one of {RESIDUAL_MODES}, got {residual!r}")
        task = getattr(env.unwrapped, "task", None)
        if task is None:
            raise ValueError("CBFSafetyVectorFilter needs a DeformableTransportVectorEnv")
        self.task = task
        self.residual = residual
        self.shield = build_filter(task, form, working_set)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self.shield.reset()
        return self.env.reset(**kwargs)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        checked = self.task.check_actions(actions)
        safe, results = self.task.shield(checked, self.shield, self.residual)
        obs, reward, terminated, truncated, infos = self.env.step(
            safe.astype(np.asarray(actions).dtype))
        infos["cbf"] = {key: np.array([getattr(r, key) for r in results])
                        for key in FilterResult.__dataclass_fields__}
        if not self.timing:
            infos["cbf"]["solve_time"] = np.zeros(len(results))
        self.shield.reset(np.flatnonzero(terminated | truncated))  # those were autoreset
        return obs, reward, terminated, truncated, infos
