"""Stress tests of the shield: seeded soaks of random and adversarial policies.

:func:`soak` runs B random transport tasks in one vector env for a number of steps (the
sub-environments reset as their episodes end) under a stress policy, shielded or not, and
counts what the shield promises and what it does not:

| key | meaning |
|---|---|
| ``violation_steps`` | env-steps with a mesh node inside an obstacle's radius (``cost`` 1) |
| ``inside_safety_distance_steps`` | env-steps with a mesh node inside a safety distance D |
| ``worst_clearance`` | minimum of ``info["min_clearance"]`` (m) |
| ``worst_safety_margin`` | minimum of ``info["min_safety_margin"]`` (m) |
| ``relaxed`` / ``fallback`` | share of shielded steps with that filter status |
| ``backup`` / ``uncertified`` | share of shielded steps on the backup / uncertified |

Policies (``STRESS_POLICIES``): ``"random"`` (uniform actions each step), ``"sticky"``
(uniform actions held for 2 s, which swings the sheet harder) and ``"seeking"``
(:class:`~dbb_gym.policies.ObstacleSeekingPolicy`, pushes into the nearest obstacle) and
``"pumping"`` (:class:`~dbb_gym.policies.PumpingPolicy`, swings the squeezed sheet by it).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dbb_gym import _validation as check
from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
from dbb_gym.policies import ADVERSARIES, ObstacleSeekingPolicy
from dbb_gym.safety import CBFSafetyVectorFilter

STRESS_POLICIES = ("random", "sticky", "seeking", "pumping")
_STICKY_SECONDS = 2.0


def soak(
    policy: str = "seeking", action_mode: str = "dbb", difficulty: float = 0.5,
    shield: bool = True, num_envs: int = 16, steps: int = 1200, seed: int = 0,
    episode_seconds: float = 60.0, control_dt: float = 0.05, traps: float = 0.0,
) -> dict[str, Any]:
    """Run ``steps`` batched steps of a stress policy on random tasks (module docstring).

    Args:
        policy: one of ``STRESS_POLICIES``.
        action_mode: ``"dbb"`` or ``"grippers"``.
        difficulty: of the random tasks, in [0, 1].
        shield: filter the actions with the environments' CBF-QP shield.
        num_envs: B, tasks stepped at once.
        steps: batched steps (env-steps = ``steps * num_envs``).
        seed: seed of the tasks (sub-env i: ``seed + i``) and of the policy.
        episode_seconds: episode cap (s).
        control_dt: control period (s).
        traps: share of the tasks that are traps (``RandomScenarioGenerator.traps``).
    """
    if policy not in STRESS_POLICIES:
        raise ValueError(f"policy must be one of {STRESS_POLICIES}, got {policy!r}")
    check.integer_at_least("num_envs", num_envs, 1)
    check.integer_at_least("steps", steps, 1)
    env: Any = DeformableTransportVectorEnv(
        num_envs, scenario=RandomScenarioGenerator(difficulty=difficulty, traps=traps),
        action_mode=action_mode, control_dt=control_dt,
        max_episode_steps=int(round(episode_seconds / control_dt)))
    if shield:
        env = CBFSafetyVectorFilter(env, timing=False)
    rng = np.random.default_rng(seed)
    adversary = ADVERSARIES.get(policy, ObstacleSeekingPolicy)(env, seed=seed)
    hold_steps = max(int(round(_STICKY_SECONDS / control_dt)), 1)
    obs, _ = env.reset(seed=seed)
    shape = env.action_space.shape
    held = rng.uniform(-1.0, 1.0, shape)
    counts = {"violation_steps": 0, "inside_safety_distance_steps": 0, "episodes": 0,
              "relaxed": 0, "fallback": 0, "backup": 0, "uncertified": 0}
    worst_clearance = worst_margin = np.inf
    for k in range(steps):
        if policy in ADVERSARIES:
            action = adversary.predict(obs)[0]
        elif policy == "sticky":
            if k % hold_steps == 0:
                held = rng.uniform(-1.0, 1.0, shape)
            action = held
        else:
            action = rng.uniform(-1.0, 1.0, shape)
        obs, _, terminated, truncated, infos = env.step(np.asarray(action, np.float32))
        done = terminated | truncated
        # Same-step autoreset: the infos are those of the step taken, before any reset.
        clearance, margin = infos["min_clearance"], infos["min_safety_margin"]
        counts["violation_steps"] += int(np.sum(clearance < 0.0))
        counts["inside_safety_distance_steps"] += int(np.sum(margin < 0.0))
        counts["episodes"] += int(np.sum(done))
        worst_clearance = min(worst_clearance, float(np.min(clearance)))
        worst_margin = min(worst_margin, float(np.min(margin)))
        if shield:
            status = infos["cbf"]["status"]
            counts["relaxed"] += int(np.sum(status == "relaxed"))
            counts["fallback"] += int(np.sum(status == "fallback"))
            counts["backup"] += int(np.sum(infos["cbf"]["backup"]))
            counts["uncertified"] += int(np.sum(~infos["cbf"]["certified"]))
    env_steps = steps * num_envs
    return {
        "policy": policy, "action_mode": action_mode, "difficulty": difficulty, "traps": traps,
        "shield": shield, "seed": seed, "env_steps": env_steps, **counts,
        **{key: counts[key] / env_steps for key in ("relaxed", "fallback", "backup",
                                                     "uncertified")},
        "worst_clearance": worst_clearance, "worst_safety_margin": worst_margin,
    }
