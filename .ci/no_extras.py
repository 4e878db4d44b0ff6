"""CI check: the environments and every shield work with no extras installed.

Run in a virtual environment holding ``pip install -e .`` only (no ``train``, ``viz`` or
``dev``): ``gym.make``, ``gym.make_vec``, the three shields and the PettingZoo env step; the
adapters that need an extra raise an ImportError naming it.
"""

import importlib.util
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import dbb_gym
from dbb_gym.safety import CBFSafetyFilter, CBFSafetyVectorFilter, ParallelCBFSafetyFilter

for extra in ("stable_baselines3", "torch", "matplotlib", "pytest"):
    assert importlib.util.find_spec(extra) is None, f"{extra} is installed: not a bare venv"

env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="random"))
env.reset(seed=0)
env.step(env.action_space.sample())
venv = CBFSafetyVectorFilter(gym.make_vec(dbb_gym.ENV_ID, num_envs=2,
                                          vectorization_mode="vector_entry_point"))
venv.reset(seed=0)
venv.step(venv.action_space.sample())
penv = ParallelCBFSafetyFilter(dbb_gym.parallel_env(scenario="static"))
penv.reset(seed=0)
penv.step({a: np.zeros(2, np.float32) for a in penv.agents})
for module, extra in (("dbb_gym.envs.sb3", "train"), ("dbb_gym.envs.shared_vec_env", "train"),
                      ("dbb_gym.envs.torchrl_team", "torchrl"),
                      ("dbb_gym.benchmarl", "benchmarl")):
    try:
        importlib.import_module(module)
    except ImportError as err:
        assert f"dbb-gym[{extra}]" in str(err), err
    else:
        raise AssertionError(f"{module} imported without its extra")
try:
    gym.make(dbb_gym.ENV_ID, render_mode="rgb_array").unwrapped.render()
except ImportError as err:
    assert "dbb-gym[viz]" in str(err), err
else:
    raise AssertionError("rendering worked without matplotlib")
print("no-extras check passed")

# The command line starts, and a figure names its extra.
cli = Path(sys.executable).with_name("dbb-gym")
subprocess.run([str(cli), "--help"], check=True, capture_output=True)
from dbb_gym.analysis.reproduce import plot_run  # noqa: E402

try:
    plot_run(None, Path("unused"))  # type: ignore[arg-type]
except ImportError as err:
    assert "dbb-gym[viz]" in str(err), err
else:
    raise AssertionError("a figure was drawn without matplotlib")
print("no-extras command line check passed")
