"""The paper's method through Gymnasium: the nominal controller under the CBF-QP shield.

    python examples/quickstart.py

One episode of the static preset (up to 300 simulated seconds, a few seconds of wall
time); prints the outcome and the shield's last report.
"""

import gymnasium as gym

import dbb_gym  # noqa: F401  (registers dbb_gym/DeformableTransport-v0)
from dbb_gym.policies import NominalPolicy
from dbb_gym.safety import CBFSafetyFilter

env = CBFSafetyFilter(gym.make("dbb_gym/DeformableTransport-v0", scenario="static"))
policy = NominalPolicy(env)  # the paper's method = nominal + shield
obs, info = env.reset(seed=0)
closest, collisions = float("inf"), 0
while True:
    action, _ = policy.predict(obs, deterministic=True)  # or any policy, e.g. random
    obs, reward, terminated, truncated, info = env.step(action)
    closest = min(closest, info["min_clearance"])
    collisions += int(info["costs"]["collision"])
    if terminated or truncated:
        break
print(f"success {bool(info['is_success'])} after {info['time']:.0f} s: centre error "
      f"{info['errors']['center']:.2f} m, closest approach {closest:.2f} m, "
      f"{collisions} collision steps")
print(f"shield: status {info['cbf']['status']}, certified {info['cbf']['certified']}")
