"""Load a shipped policy ready to act, and run it under the shield (the train extra).

    python examples/shipped_policy.py [RUN_FOLDER]

dbb_gym.policies.load_policy reads the run's summary.json and rebuilds what the model was
trained with (here the observation normalisation and the nominal controller it corrects),
so that predict() gives the action to apply; a bare PPO.load(...) would not.
"""

import sys
from pathlib import Path

import gymnasium as gym
import torch

import dbb_gym
from dbb_gym.policies import load_policy
from dbb_gym.safety import CBFSafetyFilter

torch.set_num_threads(1)
models = Path(__file__).resolve().parents[1] / "agents" / "models"
run = Path(sys.argv[1]) if len(sys.argv) > 1 else next(models.glob("DeformableTransport-v0__*"))
env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static", time_feature="episode",
                               max_episode_steps=2400))
policy = load_policy(run, env)  # refuses a run whose files are missing, with the reason
obs, info = env.reset(seed=0)
while True:
    action, _ = policy.predict(obs, deterministic=True)
    obs, _, terminated, truncated, info = env.step(action)
    if terminated or truncated:
        break
print(f"{run.name}: success {bool(info['is_success'])}, centre error "
      f"{info['errors']['center']:.2f} m after {info['time']:.0f} s, "
      f"collisions {info['costs']['collision']:.0f}")
