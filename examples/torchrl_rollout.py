"""TorchRL over the default envs: GymWrapper on gym.make_vec, PettingZooWrapper (torchrl extra).

    python examples/torchrl_rollout.py

Both take the environments as they are built by default (flat numeric infos, which
TorchRL reads as tensors), shielded; prints the rollouts' shapes and info keys.
"""

import gymnasium as gym
import torch
from torchrl.envs import GymWrapper, PettingZooWrapper

import dbb_gym
from dbb_gym.safety import CBFSafetyVectorFilter, ParallelCBFSafetyFilter

torch.set_num_threads(1)
venv = CBFSafetyVectorFilter(gym.make_vec(dbb_gym.ENV_ID, num_envs=4,
                                          vectorization_mode="vector_entry_point"))
td = GymWrapper(venv).rollout(10)
print("GymWrapper:", tuple(td.batch_size), "observation", tuple(td["observation"].shape))

penv = ParallelCBFSafetyFilter(dbb_gym.parallel_env(scenario="static"))
td = PettingZooWrapper(penv).rollout(10)
info = td["next", "gripper", "info"]
print("PettingZooWrapper:", tuple(td.batch_size), "agents", td["gripper", "observation"].shape[1],
      "certified on every step:", bool(info["cbf/certified"].all()))
