"""The installed wheel, outside the repository: import, gym.make, every shield, typing.

Run by .ci/run from an empty folder with the venv the wheel was installed into.
"""

from pathlib import Path

import gymnasium as gym
import numpy as np

import dbb_gym
from dbb_gym.safety import CBFSafetyFilter, CBFSafetyVectorFilter, ParallelCBFSafetyFilter

package = Path(dbb_gym.__file__).parent
assert "site-packages" in str(package), f"dbb_gym imported from {package}, not the wheel"
assert (package / "py.typed").exists(), "py.typed is not in the wheel"

env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static"))
obs, info = env.reset(seed=0)
for _ in range(5):
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
assert info["cbf"]["status"] in ("optimal", "relaxed", "fallback") and info["cost"] == 0.0

venv = CBFSafetyVectorFilter(gym.make_vec(dbb_gym.ENV_ID, num_envs=2,
                                          vectorization_mode="vector_entry_point"))
venv.reset(seed=0)
venv.step(np.zeros((2, 5), np.float32))

penv = ParallelCBFSafetyFilter(dbb_gym.parallel_env(scenario="static"))
penv.reset(seed=0)
penv.step({a: penv.action_space(a).sample() for a in penv.agents})
print(f"wheel check passed: dbb_gym {getattr(dbb_gym, '__version__', '?')} from {package}")
