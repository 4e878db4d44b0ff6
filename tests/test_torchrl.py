"""TorchRL over the environments: every path of issue 30's table, with its checker."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import dbb_gym
from dbb_gym.envs.flat_info import FlatInfo, FlatVectorInfo
from dbb_gym.envs.residual import ResidualVectorAction
from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
from dbb_gym.safety import CBFSafetyFilter, CBFSafetyVectorFilter

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")
from torchrl.envs import GymEnv, GymWrapper, PettingZooWrapper  # noqa: E402
from torchrl.envs.libs.gym import default_info_dict_reader  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

torch.set_num_threads(1)
ID = dbb_gym.ENV_ID
pytestmark = pytest.mark.filterwarnings("ignore")


def _checked(env, steps=4):
    check_env_specs(env)
    return env.rollout(steps)


@pytest.mark.parametrize("shield", [False, True])
def test_gym_wrapper_on_the_env_and_the_shield(shield):
    env = gym.make(ID, scenario="static")
    td = _checked(GymWrapper(CBFSafetyFilter(env) if shield else env))
    assert td["next", "observation"].shape == (4, env.observation_space.shape[0])


def test_gym_env_by_id():
    """TorchRL passes frameskip, and retries without it on Python's own wording."""
    td = _checked(GymEnv(ID, scenario="static"))
    assert td.batch_size == (4,)
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        gym.make(ID, scenario="static", frameskip=2)


@pytest.mark.parametrize("flat", [False, True])
def test_the_default_info_reader_puts_the_costs_in_the_tensordict(flat):
    env = CBFSafetyFilter(gym.make(ID, scenario="static"))
    keys = ["cost", "min_clearance", *(["cbf/status", "cbf/slack", "costs/inside_d"]
                                       if flat else [])]
    wrapped = GymWrapper(FlatInfo(env) if flat else env)
    wrapped.set_info_dict_reader(default_info_dict_reader(keys))
    td = wrapped.rollout(4)
    for key in keys:
        assert td["next", key].shape == (4,), key
    assert (td["next", "min_clearance"] > 0).all()
    if flat:
        assert td["next", "cbf/status"].dtype == torch.int64


def test_every_flat_info_key_reads_without_specs():
    wrapped = GymWrapper(FlatInfo(CBFSafetyFilter(gym.make(ID, scenario="static"))))
    wrapped.set_info_dict_reader(default_info_dict_reader())
    td = wrapped.rollout(3)
    assert {"cost", "cbf/status", "errors/center", "applied_action"} <= set(td["next"].keys())


@pytest.mark.parametrize("shield", [False, True])
@pytest.mark.parametrize("residual", [False, True])
def test_gym_wrapper_on_the_native_vector_env(shield, residual):
    venv = DeformableTransportVectorEnv(3, scenario="random")
    if shield:
        venv = CBFSafetyVectorFilter(venv)
    if residual:
        venv = ResidualVectorAction(venv)
    assert venv.autoreset_mode == gym.vector.AutoresetMode.SAME_STEP  # passed through
    wrapped = GymWrapper(FlatVectorInfo(venv))
    td = _checked(wrapped, 5)
    assert td.batch_size == (3, 5)
    assert ("cbf/status" in td["next"].keys()) == shield


def test_flat_vector_info_keeps_the_keys_and_flattens_final_info():
    venv = FlatVectorInfo(CBFSafetyVectorFilter(DeformableTransportVectorEnv(
        2, scenario="static", max_episode_steps=3)))
    _, reset_info = venv.reset(seed=0)
    keys = {k for k in reset_info if not k.startswith("_")}
    for _ in range(3):
        _, _, terminated, truncated, info = venv.step(np.zeros((2, 5), np.float32))
        assert {k for k in info if not k.startswith("_")} - {"final_info", "final_obs"} == keys
        for key in keys:
            value = info[key]
            assert isinstance(value, np.ndarray) and len(value) == 2, key
            assert value.dtype.kind in "fiub", key
            assert info["_" + key].shape == (2,)
    assert truncated.all() and "final_info" in info
    final = info["final_info"]
    assert final["cbf/status"].dtype == np.int64 and final["_cbf/status"].all()
    assert "cbf/reason" not in final and "cbf" not in final


@pytest.mark.parametrize("shield", [False, True])
def test_pettingzoo_wrapper_on_the_parallel_env(shield):
    from dbb_gym.marl import parallel_env

    td = _checked(PettingZooWrapper(parallel_env(scenario="static", shield=shield,
                                                 flat_info=True)))
    assert td.batch_size == (4,)
    assert td["gripper", "observation"].shape[:2] == (4, 4)  # steps, agents


def test_the_info_values_carry_a_dtype():
    env = CBFSafetyFilter(gym.make(ID, scenario="static"))
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample())
    for key in ("cost", "min_clearance", "is_success", "time"):
        assert hasattr(info[key], "dtype"), key
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert float(info["cost"]) in (0.0, 1.0) and isinstance(info["min_clearance"], float)


# ---------------------------------------------------------------- the defaults (issue 46, item 4)
@pytest.mark.parametrize("shield", [None, "ParallelCBFSafetyFilter",
                                    "DecentralisedCBFSafetyFilter"])
def test_pettingzoo_wrapper_takes_the_default_parallel_env_plain_and_shielded(shield):
    """``PettingZooWrapper(dbb_gym.parallel_env())``: flat numeric infos by default, and a
    shield wrapped around them reports its record as flat keys, present from the reset."""
    import dbb_gym.safety

    penv = dbb_gym.parallel_env(scenario="static")
    if shield:
        penv = getattr(dbb_gym.safety, shield)(penv)
    td = _checked(PettingZooWrapper(penv), 6)
    info = td["next", "gripper", "info"]
    assert ("cbf/certified" in info.keys()) == bool(shield)
    assert "errors/center" in info.keys() and "cbf" not in info.keys()


@pytest.mark.parametrize("shield", [False, True])
def test_gym_wrapper_takes_the_default_make_vec_across_an_autoreset(shield):
    venv = gym.make_vec(ID, num_envs=3, vectorization_mode="vector_entry_point",
                        max_episode_steps=3)
    if shield:
        venv = CBFSafetyVectorFilter(venv)
    wrapped = GymWrapper(venv)
    td = wrapped.rollout(8, break_when_any_done=False)  # two autoresets
    assert td.batch_size == (3, 8)
    assert td["next", "truncated"].sum() >= 6


def test_the_default_info_reader_reads_the_default_vector_infos():
    venv = CBFSafetyVectorFilter(gym.make_vec(ID, num_envs=2,
                                              vectorization_mode="vector_entry_point"))
    wrapped = GymWrapper(venv)
    wrapped.set_info_dict_reader(default_info_dict_reader())
    td = wrapped.rollout(3)
    assert {"cost", "cbf/certified", "costs/overstretch"} <= set(td["next"].keys())


def test_the_nested_infos_stay_one_argument_away():
    venv = gym.make_vec(ID, num_envs=2, vectorization_mode="vector_entry_point",
                        flat_info=False)
    assert isinstance(venv, DeformableTransportVectorEnv)
    _, infos = venv.reset(seed=0)
    assert "errors" in infos and isinstance(infos["errors"], dict)
    penv = dbb_gym.parallel_env(flat_info=False)
    _, infos = penv.reset(seed=0)
    assert isinstance(next(iter(infos.values()))["errors"], dict)
