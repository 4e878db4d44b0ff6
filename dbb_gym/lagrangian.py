"""PPO-Lagrangian on stable-baselines3: the constrained-RL baseline beside the shield.

The constrained MDP: maximise the return while the expected episode cost ``J_c`` stays
at or below a limit ``d``. PPO-Lagrangian (Ray, Achiam and Amodei, *Benchmarking Safe
Exploration in Deep Reinforcement Learning*, 2019; the form OmniSafe's ``PPOLag`` uses)
relaxes it into ``max_pi min_{lambda >= 0} J_r - lambda (J_c - d)``:

- a second critic ``V_c`` learns the discounted cost, and GAE gives the cost advantage
  ``A_c`` beside the reward advantage ``A_r``;
- the policy's PPO step uses ``(A_r - lambda A_c) / (1 + lambda)``, both advantages
  standardised over the rollout first;
- after each rollout the multiplier takes a projected gradient step on the measured mean
  episode cost of the episodes that ended since the last step:
  ``lambda <- max(0, lambda + lr_lambda (J_c - d))`` (:func:`multiplier_step`).

The cost is read from each step's ``info`` (``info["cost"]`` by default, or the sum of
the named ``info["costs"]`` terms), so it works on any SB3 VecEnv whose infos carry it;
it does not go through VecNormalize's reward scaling. The multiplier, the episode cost,
the limit and the cost critic's loss are logged to TensorBoard under ``lagrangian/``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbb_gym import _validation as check
from dbb_gym._extras import require
from dbb_gym.engine.task import COST_TERMS

require("stable_baselines3", "train", "PPO-Lagrangian")
import torch as th  # noqa: E402 - after the extra's check
from gymnasium import spaces  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402


def multiplier_step(multiplier: float, episode_cost: float, cost_limit: float,
                    lr: float) -> float:
    """One projected gradient-ascent step of the Lagrange multiplier (module docstring)."""
    return max(0.0, multiplier + lr * (episode_cost - cost_limit))


def gae(rewards: NDArray[np.floating], values: NDArray[np.floating],
        episode_starts: NDArray[np.floating], last_values: NDArray[np.floating],
        dones: NDArray[np.floating], gamma: float, lam: float
        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Generalised advantage estimates and returns of a rollout ``(steps, envs)``.

    The recursion of Schulman et al. (2016) in the layout of SB3's ``RolloutBuffer``:
    ``episode_starts[t]`` marks a step that began an episode, ``last_values`` and
    ``dones`` are the value and done flag after the last step.
    """
    steps = len(rewards)
    advantages = np.zeros((steps, *np.shape(rewards)[1:]))
    running = np.zeros(np.shape(rewards)[1:])
    for t in reversed(range(steps)):
        if t == steps - 1:
            alive, next_values = 1.0 - np.asarray(dones, float), last_values
        else:
            alive, next_values = 1.0 - episode_starts[t + 1], values[t + 1]
        delta = rewards[t] + gamma * next_values * alive - values[t]
        running = delta + gamma * lam * alive * running
        advantages[t] = running
    return advantages, advantages + values


def _standardised(x: NDArray[np.floating]) -> NDArray[np.floating]:
    return (x - x.mean()) / (x.std() + 1e-8)


class PPOLagrangian(PPO):
    """PPO with a cost critic and a Lagrange multiplier (module docstring).

    Takes SB3 ``PPO``'s arguments (Box observations), plus:

    Args:
        cost_limit: ``d``, the allowed mean episode cost (>= 0).
        multiplier_init: ``lambda`` at the start (>= 0).
        multiplier_lr: ``lr_lambda``, the multiplier's step size (> 0).
        cost_terms: the ``info["costs"]`` terms whose sum is the step's cost; empty:
            ``info["cost"]``.
        cost_gamma: the cost's discount (default: ``gamma``).
    """

    def __init__(self, policy: Any, env: Any, cost_limit: float = 0.0,
                 multiplier_init: float = 0.0, multiplier_lr: float = 0.035,
                 cost_terms: tuple[str, ...] = (), cost_gamma: float | None = None,
                 **kwargs: Any) -> None:
        self.cost_limit = check.non_negative("cost_limit", cost_limit)
        self.multiplier = check.non_negative("multiplier_init", multiplier_init)
        self.multiplier_lr = check.positive("multiplier_lr", multiplier_lr)
        self.cost_terms = tuple(check.one_of("cost_terms", term, COST_TERMS)
                                for term in cost_terms)
        self.cost_gamma = cost_gamma
        super().__init__(policy, env, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.observation_space, spaces.Box):
            raise TypeError("PPOLagrangian: observation_space must be a gymnasium Box, got "
                            f"{type(self.observation_space).__name__}")
        self.cost_discount = self.gamma if self.cost_gamma is None else \
            check.in_range("cost_gamma", self.cost_gamma, 0.0, 1.0)
        width = int(np.prod(self.observation_space.shape))
        self.cost_critic = th.nn.Sequential(
            th.nn.Flatten(), th.nn.Linear(width, 64), th.nn.Tanh(), th.nn.Linear(64, 64),
            th.nn.Tanh(), th.nn.Linear(64, 1)).to(self.device)
        self.cost_optimizer = th.optim.Adam(self.cost_critic.parameters(),
                                            lr=self.lr_schedule(1.0))
        shape = (self.n_steps, self.n_envs)
        self._costs = np.zeros(shape)
        self._cost_values = np.zeros(shape)
        self._cost_step = 0
        self._episode_cost = np.zeros(self.n_envs)
        self._finished_costs: list[float] = []

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "cost_critic", "cost_optimizer", "_costs",
                "_cost_values", "_cost_advantages", "_cost_returns", "_finished_costs",
                "_episode_cost"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        return [*state_dicts, "cost_critic", "cost_optimizer"], tensors

    def step_cost(self, info: dict[str, Any]) -> float:
        """The cost of one step's ``info`` (``info["cost"]`` or the named terms' sum)."""
        if not self.cost_terms:
            return float(info.get("cost", 0.0))
        costs = info.get("costs", {})
        return float(sum(costs.get(term, 0.0) for term in self.cost_terms))

    def _cost_value(self, obs: Any) -> NDArray[np.float64]:
        with th.no_grad():
            tensor = th.as_tensor(np.asarray(obs, np.float32), device=self.device)
            return self.cost_critic(tensor).cpu().numpy().reshape(-1).astype(np.float64)

    def collect_rollouts(self, env: Any, callback: Any, rollout_buffer: Any,
                         n_rollout_steps: int) -> bool:
        """SB3's rollout, then the cost advantages and returns of what it collected."""
        self._cost_step = 0
        if not super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps):
            return False
        last = self._cost_value(self._last_obs)
        self._cost_advantages, self._cost_returns = gae(
            self._costs, self._cost_values, rollout_buffer.episode_starts, last,
            np.asarray(self._last_episode_starts, float), self.cost_discount, self.gae_lambda)
        return True

    def _update_info_buffer(self, infos: list[dict[str, Any]],
                            dones: NDArray[np.bool_] | None = None) -> None:
        """Record the step's costs.

        SB3 calls this once per rollout step, before it moves ``_last_obs`` on, so
        ``_last_obs`` is the observation the costs followed.
        """
        super()._update_info_buffer(infos, dones)
        if dones is None or self._cost_step >= self.n_steps:
            return
        t = self._cost_step
        self._cost_values[t] = self._cost_value(self._last_obs)
        for k, info in enumerate(infos):
            cost = self.step_cost(info)
            self._episode_cost[k] += cost
            if dones[k]:
                self._finished_costs.append(float(self._episode_cost[k]))
                self._episode_cost[k] = 0.0
                terminal = info.get("terminal_observation")
                if terminal is not None and info.get("TimeLimit.truncated", False):
                    cost += self.cost_discount * self._cost_value(terminal[None])[0]
            self._costs[t, k] = cost
        self._cost_step += 1

    def train(self) -> None:
        """The multiplier step, the combined advantage, PPO's update, the cost critic's."""
        if self._finished_costs:
            episode_cost = float(np.mean(self._finished_costs))
            self.multiplier = multiplier_step(self.multiplier, episode_cost, self.cost_limit,
                                              self.multiplier_lr)
            self.logger.record("lagrangian/episode_cost", episode_cost)
            self._finished_costs = []
        self.logger.record("lagrangian/multiplier", self.multiplier)
        self.logger.record("lagrangian/cost_limit", self.cost_limit)
        buffer = self.rollout_buffer
        reward_adv = _standardised(buffer.advantages)
        cost_adv = _standardised(self._cost_advantages)
        buffer.advantages = ((reward_adv - self.multiplier * cost_adv)
                             / (1.0 + self.multiplier)).astype(np.float32)
        super().train()
        self._fit_cost_critic()

    def _fit_cost_critic(self) -> None:
        obs = th.as_tensor(self.rollout_buffer.observations.reshape(
            self.n_steps * self.n_envs, -1), device=self.device)
        target = th.as_tensor(self._cost_returns.reshape(-1, 1), dtype=th.float32,
                              device=self.device)
        losses = []
        for _ in range(self.n_epochs):
            for batch in th.randperm(len(obs), device=self.device).split(self.batch_size):
                loss = th.nn.functional.mse_loss(self.cost_critic(obs[batch]), target[batch])
                self.cost_optimizer.zero_grad()
                loss.backward()
                self.cost_optimizer.step()
                losses.append(loss.item())
        self.logger.record("lagrangian/cost_value_loss", float(np.mean(losses)))
