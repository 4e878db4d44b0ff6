"""PPO under the shield for a few thousand steps (stable-baselines3; the train extra).

    python examples/shielded_ppo.py

Eight random tasks stepped as one batch, every action filtered by the CBF-QP; prints the
steps the shield changed and the steps that touched an obstacle (none, by the
certificate). agents/train.py is the full script (recipes, logs, checkpoints).
"""

import numpy as np
import torch
from stable_baselines3 import PPO

from dbb_gym.envs.sb3 import SB3VecEnv
from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
from dbb_gym.safety import CBFSafetyVectorFilter

torch.set_num_threads(1)  # on few shared cores more threads make PPO much slower
venv = SB3VecEnv(CBFSafetyVectorFilter(DeformableTransportVectorEnv(
    8, scenario="random", max_episode_steps=200)), seed=0)
model = PPO("MlpPolicy", venv, n_steps=128, batch_size=256, seed=0, verbose=0)
model.learn(total_timesteps=4096)

obs, corrected, collisions = venv.reset(), 0, 0
for _ in range(100):
    action, _ = model.predict(obs, deterministic=True)
    obs, reward, done, infos = venv.step(action)
    corrected += sum(np.linalg.norm(i["cbf"]["correction"]) > 1e-6 for i in infos)
    collisions += sum(int(i["costs"]["collision"]) for i in infos)
print(f"trained {model.num_timesteps} steps; over 800 evaluation steps the shield changed "
      f"{corrected} actions, {collisions} steps touched an obstacle")
