"""One agent per gripper (PettingZoo), each filtered by its own QP: the per-gripper shield.

    python examples/pettingzoo_per_gripper.py

The decentralised nominal controller (each gripper's share of eq. 9, from its own
observation) under DecentralisedCBFSafetyFilter on the static preset; prints each agent's
return and the shield's record (flat keys, "cbf/certified", by default).
"""

import dbb_gym
from dbb_gym.policies import DecentralisedNominalPolicy
from dbb_gym.safety import DecentralisedCBFSafetyFilter

penv = DecentralisedCBFSafetyFilter(dbb_gym.parallel_env(scenario="static"))
policy = DecentralisedNominalPolicy(penv)
observations, infos = penv.reset(seed=0)
returns = dict.fromkeys(penv.agents, 0.0)
while penv.agents:
    actions = {agent: policy.predict(observations[agent])[0] for agent in penv.agents}
    observations, rewards, terminations, truncations, infos = penv.step(actions)
    for agent, reward in rewards.items():
        returns[agent] += float(reward)
info = infos["gripper_0"]
print("returns:", {agent: round(value, 1) for agent, value in returns.items()})
print(f"success {bool(info['is_success'])}, centre error {info['errors/center']:.2f} m, "
      f"certified {bool(info['cbf/certified'])}, min clearance {info['min_clearance']:.2f} m")
