"""The constrained-MDP step of the safe-RL tools (Safety-Gymnasium, OmniSafe).

Safety-Gymnasium's environments, and the algorithms of OmniSafe written against them,
return the cost beside the reward: ``step(action) -> (obs, reward, cost, terminated,
truncated, info)``; ``reset`` is Gymnasium's. :class:`SafetyGymnasiumStep` gives a
transport env (any stack: shielded, residual, flat infos) that step;
:class:`SafetyGymnasiumVectorStep` does the same for the native vector env, with ``(B,)``
rewards and costs.

The cost is the sum of the chosen terms of ``info["costs"]`` (each 0/1 per step):
``collision`` (the default, and ``info["cost"]``), ``inside_d``, ``overstretch``, ``fold``.
The wrapped env still returns Gymnasium's 5-tuple to everything below the wrapper, and
``info`` is passed through unchanged.

OmniSafe itself does not install beside this package: omnisafe 0.5.0 needs
safety-gymnasium >= 0.2, whose release on PyPI (1.0.0) pins ``gymnasium==0.28.1``, and
dbb_gym needs ``gymnasium>=1.1`` (docs/learning.md, "The CMDP convention").
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from dbb_gym.engine.task import COST_TERMS
from dbb_gym.envs.vector_env import VectorLayer

__all__ = ["SafetyGymnasiumStep", "SafetyGymnasiumVectorStep"]


def _terms(cost_terms: Any) -> tuple[str, ...]:
    terms = (cost_terms,) if isinstance(cost_terms, str) else tuple(cost_terms)
    unknown = sorted(set(terms) - set(COST_TERMS))
    if not terms or unknown:
        raise ValueError(f"cost_terms must be a non-empty choice of {COST_TERMS}, got "
                         f"{cost_terms!r}")
    return terms


class SafetyGymnasiumStep(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """``step`` returns ``(obs, reward, cost, terminated, truncated, info)`` (module doc).

    Args:
        env: a transport env (any wrapper stack over it).
        cost_terms: the ``info["costs"]`` terms summed into the cost (a name or names).
    """

    def __init__(self, env: gym.Env[Any, Any], cost_terms: Any = ("collision",)) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, cost_terms=cost_terms)
        gym.Wrapper.__init__(self, env)
        self.cost_terms = _terms(cost_terms)

    def step(self, action: Any) -> tuple[Any, float, float, bool, bool, dict[str, Any]]:  # type: ignore[override]
        """Step the env; its cost beside the reward (Safety-Gymnasium's order)."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        costs = info["costs"] if "costs" in info else {  # under FlatInfo: "costs/<term>"
            k.split("/", 1)[1]: v for k, v in info.items() if k.startswith("costs/")}
        cost = float(sum(costs[term] for term in self.cost_terms))
        return obs, float(reward), cost, bool(terminated), bool(truncated), info


class SafetyGymnasiumVectorStep(VectorLayer):
    """:class:`SafetyGymnasiumStep` for the native vector env: ``(B,)`` costs.

    Under same-step autoreset an ending environment's cost is its last step's (from
    ``infos["final_info"]``), as its reward is.

    Args:
        env: the native vector env (any vector wrapper stack over it; nested infos).
        cost_terms: as for :class:`SafetyGymnasiumStep`.
    """

    def __init__(self, env: Any, cost_terms: Any = ("collision",)) -> None:
        super().__init__(env)
        self.cost_terms = _terms(cost_terms)

    def _costs(self, infos: dict[str, Any]) -> NDArray[np.float64]:
        costs = infos["costs"]
        return np.sum([np.asarray(costs[t], float) for t in self.cost_terms], axis=0)

    def step(self, actions: Any) -> tuple[Any, ...]:
        """Step the envs; their costs beside the rewards."""
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        cost = self._costs(infos)
        ended = np.asarray(infos.get("_final_info", np.zeros(len(cost), bool)))
        if ended.any():
            cost = np.where(ended, self._costs(infos["final_info"]), cost)
        return obs, rewards, cost, terminated, truncated, infos
