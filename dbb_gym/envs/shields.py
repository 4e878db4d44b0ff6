"""The CBF-QP shield as a wrapper of each API: Gymnasium, its vector API and PettingZoo.

Each wrapper is a thin face of one :class:`~dbb_gym.engine.shield.Shield` (the filter in
the task's action units, the residual policy of ``"grippers"`` mode, the warm starts and
the ``info["cbf"]`` record, documented there). The shield filters the action that
*reaches the task*: the wrapper attaches it to the task at the bottom of the stack, and
the task filters whatever action arrives after the wrappers in between have changed it, so
the certificate always covers the applied input, in either wrapper order (e.g.
``CBFSafetyFilter(RescaleAction(env, 0, 1))`` and ``RescaleAction(CBFSafetyFilter(env),
0, 1)`` are both safe). The safe action keeps the dtype of the action it replaces.

| wrapper | wraps | ``info["cbf"]`` |
|---|---|---|
| :class:`CBFSafetyFilter` | any stack over ``DeformableTransportEnv`` | a dict |
| :class:`CBFSafetyVectorFilter` | any stack over the native vector env | a dict of arrays |
| :class:`ParallelCBFSafetyFilter` | any stack over the PettingZoo env | a dict per agent |

A task takes one shield: a second one is refused (by the task), and the task resets its
shield with its own episodes. Over a stack with flat infos (a
:class:`~dbb_gym.envs.flat_info.FlatInfo` layer below, as ``gym.make_vec`` and
``dbb_gym.parallel_env()`` build by default) the record is flat too: ``"cbf/certified"``
and the others, present from the reset on, the status as its index.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv
from numpy.typing import NDArray
from pettingzoo.utils import BaseParallelWrapper

from dbb_gym.engine.shield import RESIDUAL_MODES, Shield, ShieldConfig
from dbb_gym.engine.task import TaskBatch
from dbb_gym.envs.flat_info import cbf_defaults, flat_layer, flat_record
from dbb_gym.envs.vector_env import VectorLayer

__all__ = ["RESIDUAL_MODES", "CBFSafetyFilter", "CBFSafetyVectorFilter",
           "DecentralisedCBFSafetyFilter", "ParallelCBFSafetyFilter", "ShieldConfig"]


class _ShieldWrapper:
    """What every shield wrapper shares: its options, the task under the stack, the shield.

    ``config`` (a :class:`~dbb_gym.engine.shield.ShieldConfig`) and the options given by
    name (its fields: ``form``, ``working_set``, ``residual``, ``timing``, ``backend``,
    ``deadlock``, ``model``, ``certificate``; ``shares``, ``sensing``, ``margin`` for the
    per-gripper shield) are validated once there.
    """

    _base = "DeformableTransportEnv"  # the env the stack must hold at its bottom
    _mode = "centralised"
    _flat = False  # report the record as flat keys (a flat-info layer below; _attach)
    config: ShieldConfig
    task: TaskBatch
    shield: Shield

    def _attach(self, env: Any, config: ShieldConfig | None, options: dict[str, Any]) -> None:
        config = ShieldConfig.of(config, **options)
        name = type(self).__name__
        if config.shield_mode != self._mode:
            other = "DecentralisedCBFSafetyFilter" if config.shield_mode == "decentralised" \
                else "ParallelCBFSafetyFilter"
            raise ValueError(f"{name} is the {self._mode} shield; shield_mode="
                             f"{config.shield_mode!r} is "
                             f"{other}'s")
        task = getattr(env.unwrapped, "task", None)
        if not isinstance(task, TaskBatch):
            raise ValueError(f"{name} needs a dbb_gym {self._base} at the bottom of the "
                             f"wrapper stack, got {type(env.unwrapped).__name__}")
        self.config, self.task, self.shield = config, task, config.build(task)
        self._flat = flat_layer(env) is not None  # report the record as flat keys


    def _step(self, step: Any, action: Any) -> tuple[Any, ...]:
        """The inner ``step(action)``, with the shield's report of exactly that step."""
        self.shield.clear_record()
        return step(action)


class CBFSafetyFilter(_ShieldWrapper, gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Shield a transport environment's actions with the CBF-QP (module docstring).

    Args:
        env: an environment whose ``unwrapped`` is a ``DeformableTransportEnv``, under any
            wrappers (action wrappers included: the action they pass on is the one
            filtered).
        config: the shield's options (:class:`~dbb_gym.engine.shield.ShieldConfig`);
            options given by name replace its fields: ``form`` (``"exact"`` or
            ``"paper"``), ``working_set``, ``residual`` (``"drop"`` or ``"keep"``, grippers
            mode), ``timing`` (wall-clock ``solve_time``; default False, deterministic
            infos), ``backend`` (``"auto"``, ``"osqp"``, ``"active-set"``), ``deadlock``
            (stall resolution, :mod:`dbb_gym.control.deadlock`; off by default, as in the
            paper; ``info["cbf"]["resolving"]``), ``model`` (``"offline"`` or
            ``"online"``), ``certificate`` (the gatekeeper, :mod:`dbb_gym.cbf.backup`;
            ``info["cbf"]["certified"]``, ``["backup"]``; on by default, ``False`` for the
            CBF-QP alone).
    """

    def __init__(self, env: gym.Env[Any, Any], config: ShieldConfig | None = None,
                 **options: Any) -> None:
        gym.Wrapper.__init__(self, env)
        self._attach(env, config, options)
        # the env spec records every option (gym.make(env.spec) rebuilds this shield)
        gym.utils.RecordConstructorArgs.__init__(
            self, **{f.name: getattr(self.config, f.name) for f in fields(self.config)})

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Step with the shield: the action that reaches the task is certified; ``info["cbf"]``."""
        obs, reward, terminated, truncated, info = self._step(self.env.step, action)
        record = self.shield.record_of(0)
        if self._flat:
            info.update(flat_record(record))
        else:
            info["cbf"] = record
        return obs, reward, terminated, truncated, info

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the env (over flat infos: the ``cbf/...`` keys present at reset too)."""
        obs, info = self.env.reset(**kwargs)
        if self._flat:
            info = {**cbf_defaults(), **info}
        return obs, info


class CBFSafetyVectorFilter(_ShieldWrapper, VectorLayer):
    """The shield for :class:`~dbb_gym.envs.vector_env.DeformableTransportVectorEnv`.

    Arguments as :class:`CBFSafetyFilter`. ``infos["cbf"]`` holds one dict of arrays (one
    entry per sub-environment); sub-environments that ended are autoreset by the env, which
    restarts their shield's episodes too.
    """

    _base = "DeformableTransportVectorEnv"

    def __init__(self, env: VectorEnv, config: ShieldConfig | None = None,
                 **options: Any) -> None:
        super().__init__(env)
        self._attach(env, config, options)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Step with the shield: every sub-environment's action certified; ``infos["cbf"]``."""
        obs, reward, terminated, truncated, infos = self._step(self.env.step, actions)
        record = self.shield.record()
        if self._flat:
            infos.update(flat_record(record, self.num_envs))
        else:
            infos["cbf"] = record
        return obs, reward, terminated, truncated, infos

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the envs (over flat infos: the ``cbf/...`` keys present at reset too)."""
        obs, infos = self.env.reset(**kwargs)
        if self._flat:
            defaults = cbf_defaults(self.num_envs)
            masks = {"_" + k: np.ones(self.num_envs, bool) for k in defaults}
            infos = {**defaults, **masks, **infos}
        return obs, infos


class ParallelCBFSafetyFilter(_ShieldWrapper, BaseParallelWrapper):
    """Shields the joint action of the PettingZoo env (``DeformableTransportParallelEnv``).

    The agents' accelerations form the joint gripper action, which is projected on u
    through eq. (9), filtered by the CBF-QP and mapped back to per-agent accelerations
    (as :class:`CBFSafetyFilter` in ``"grippers"`` mode). ``infos[agent]["cbf"]`` holds
    the filter's record. Arguments as :class:`CBFSafetyFilter`.
    """

    _base = "DeformableTransportParallelEnv"

    def __init__(self, env: Any, config: ShieldConfig | None = None, **options: Any) -> None:
        BaseParallelWrapper.__init__(self, env)
        self._attach(env, config, options)

    def step(self, actions: dict[str, Any]) -> tuple[dict[str, Any], ...]:
        """Step with the shield on the joint action; each agent's ``infos[agent]["cbf"]``."""
        obs, rewards, terms, truncs, infos = self._step(self.env.step, actions)
        record = self.shield.record_of(0)
        for agent in infos:
            if self._flat:
                infos[agent].update(flat_record(record))
            else:
                infos[agent]["cbf"] = dict(record)
        return obs, rewards, terms, truncs, infos

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Reset the env (over flat infos: the ``cbf/...`` keys present at reset too)."""
        obs, infos = self.env.reset(seed=seed, options=options)
        if self._flat:
            infos = {agent: {**cbf_defaults(), **info} for agent, info in infos.items()}
        return obs, infos

    def state(self) -> NDArray[np.float32]:
        """The env's global state (its flat observation), as the wrapped env's."""
        return self.env.unwrapped.state()


class DecentralisedCBFSafetyFilter(ParallelCBFSafetyFilter):
    """Shields the PettingZoo env gripper by gripper (:mod:`dbb_gym.cbf.decentralised`).

    Each agent's acceleration is filtered by its own 2-variable QP: its share of the CBF
    rows of the obstacles within its own sensing range and of the limit rows, built from
    the broadcast box state, the grippers' positions and velocities and (``shares=
    "agreed"``, the default) the accelerations the agents propose. The joint input is
    safe on the model when every gripper senses every obstacle it has a share of (the
    module's assumption). ``infos[agent]["cbf"]`` as :class:`ParallelCBFSafetyFilter`'s
    (``slack``: the share of grippers whose QP relaxed).

    Args:
        env: a ``DeformableTransportParallelEnv`` under any wrappers.
        config: as :class:`CBFSafetyFilter`'s, of the per-gripper shield
            (:class:`~dbb_gym.engine.shield.ShieldConfig`, ``shield_mode="decentralised"``).
        **options: its fields by name: ``margin`` (each joint row kept with
            ``margin |W_r|`` to spare, >= 0), ``timing``, ``backend``, ``shares``
            (``"agreed"``: each gripper solves the box's CBF-QP from the broadcast
            proposals and keeps its share around the answer; ``"fixed"``: by each
            gripper's contribution through eq. 9, nothing more broadcast, which holds the
            box back;
            :data:`dbb_gym.cbf.decentralised.SHARE_RULES`), ``sensing`` (``"own"``: each
            gripper's rows from the obstacles in its own range; ``"shared"``: the grippers
            broadcast their detections too).
    """

    _mode = "decentralised"

    def __init__(self, env: Any, config: ShieldConfig | None = None, **options: Any) -> None:
        BaseParallelWrapper.__init__(self, env)
        if config is None:
            config = ShieldConfig(shield_mode="decentralised")
        self._attach(env, config, options)
