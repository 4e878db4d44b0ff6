"""A scenario of your own: the static preset with a wall of two obstacles and a new target.

    python examples/custom_scenario.py

Scenarios are frozen, validated dataclasses with a dict / YAML form; this one is written
from a dict (the form a .yaml file holds) and run for 120 s: the nominal controller alone
(it drives through a pillar), under the shield (safe, but it can stall behind the
pillars: a CBF-QP's local minimum) and under the shield with the deadlock resolver.
"""

import gymnasium as gym

import dbb_gym
from dbb_gym.policies import NominalPolicy
from dbb_gym.safety import CBFSafetyFilter
from dbb_gym.scenarios import scenario_from_dict

scenario = scenario_from_dict({
    "base": "static",
    "name": "two-pillars",
    "target": {"position": [10.0, 0.0], "dims": [2.0, 3.0, 0.95], "yaw": 0.0},
    "obstacles": [
        {"position": [4.0, 0.9, 1.2], "radius": 0.4, "safety_distance": 0.65},
        {"position": [6.5, -1.0, 1.2], "radius": 0.4, "safety_distance": 0.65},
    ],
    "duration": 120.0,
})
for name, shield in (("nominal alone", None), ("nominal + shield", {}),
                     ("+ deadlock resolver", {"deadlock": True})):
    env = gym.make(dbb_gym.ENV_ID, scenario=scenario)
    env = CBFSafetyFilter(env, **shield) if shield is not None else env
    policy = NominalPolicy(env)
    obs, info = env.reset(seed=0)
    closest = float("inf")
    while True:
        obs, _, terminated, truncated, info = env.step(policy.predict(obs)[0])
        closest = min(closest, info["min_clearance"])
        if terminated or truncated:
            break
    print(f"{name:20}: closest approach "
          f"{closest:+.2f} m, centre error {info['errors']['center']:.2f} m")
