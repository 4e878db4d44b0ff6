"""dbb_gym.policies.load_policy: a shipped policy ready to act, or a clear refusal (issue 46)."""

import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import dbb_gym
from dbb_gym.envs.residual import ResidualAction
from dbb_gym.evaluation import PolicySpec
from dbb_gym.policies import load_policy
from dbb_gym.safety import CBFSafetyFilter, ParallelCBFSafetyFilter

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")
torch.set_num_threads(1)

MODELS = Path(__file__).resolve().parents[1] / "agents" / "models"
CENTRALISED = next(MODELS.glob("DeformableTransport-v0__*"))
PER_GRIPPER = next(MODELS.glob("DeformableTransport-parallel__*"))


def make_env():
    return CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static", time_feature="episode"))


def test_the_loaded_policy_acts_as_the_evaluation_applies_the_model():
    """The same applied actions as the evaluation's stack (model + ResidualAction wrapper)."""
    ready_env, wrapped_env = make_env(), make_env()
    policy = load_policy(CENTRALISED, ready_env)
    spec = PolicySpec("model", True, str(CENTRALISED / "model.zip"))
    model = spec.load_model()
    wrapped = ResidualAction(wrapped_env, gains="fast", **spec.residual_options())
    obs_a, _ = ready_env.reset(seed=3)
    obs_b, _ = wrapped.reset(seed=3)
    for _ in range(40):
        action_a, _ = policy.predict(obs_a, deterministic=True)
        obs_a, *_ = ready_env.step(action_a)
        obs_b, _, _, _, info = wrapped.step(model.predict(obs_b, deterministic=True)[0])
        np.testing.assert_allclose(obs_a, obs_b, atol=1e-9)


def test_the_per_gripper_policy_is_ready_for_each_agent():
    with pytest.raises(ValueError, match="agent_id=True"):
        load_policy(PER_GRIPPER, dbb_gym.parallel_env(scenario="static", time_feature="episode"))
    penv = ParallelCBFSafetyFilter(dbb_gym.parallel_env(scenario="static", agent_id=True,
                                                        time_feature="episode"))
    policy = load_policy(PER_GRIPPER / "model.zip", penv)
    observations, _ = penv.reset(seed=0)
    for _ in range(20):
        actions = {a: policy.predict(observations[a], deterministic=True)[0]
                   for a in penv.agents}
        assert all(a.shape == (2,) and np.all(np.abs(a) <= 1) for a in actions.values())
        observations, *_ = penv.step(actions)


def test_a_bare_model_is_refused_with_the_reason(tmp_path):
    bare = tmp_path / "model.zip"
    shutil.copy(CENTRALISED / "model.zip", bare)
    with pytest.raises(FileNotFoundError, match="summary.json"):
        load_policy(bare, make_env())
    shutil.copy(CENTRALISED / "summary.json", tmp_path / "summary.json")
    with pytest.raises(FileNotFoundError, match="VecNormalize"):  # trained with it, file gone
        load_policy(bare, make_env())
    with pytest.raises(FileNotFoundError, match="no such model"):
        load_policy(tmp_path / "other.zip")
    (tmp_path / "empty-run").mkdir()
    with pytest.raises(FileNotFoundError, match="no model.zip"):
        load_policy(tmp_path / "empty-run")


def test_load_policy_with_the_path_alone_rebuilds_the_training_env_nominal():
    """``load_policy(path)``: ready without an env (the run's own training env's nominal);
    on an env like the training one it acts as with that env given."""
    alone = load_policy(CENTRALISED)
    env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="random", time_feature="episode"))
    given = load_policy(CENTRALISED, env)
    obs, _ = env.reset(seed=4)
    for _ in range(10):
        a, _ = alone.predict(obs, deterministic=True)
        b, _ = given.predict(obs, deterministic=True)
        np.testing.assert_allclose(a, b, atol=1e-6)
        obs, *_ = env.step(b)
    marl = load_policy(PER_GRIPPER)
    penv = dbb_gym.parallel_env(scenario="static", agent_id=True, time_feature="episode")
    observations, _ = penv.reset(seed=0)
    assert marl.predict(observations["gripper_0"])[0].shape == (2,)


def test_a_residual_policy_refuses_an_env_of_other_options():
    with pytest.raises(ValueError, match="time_feature"):
        load_policy(CENTRALISED, CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static",
                                                          time_feature="scenario")))
    with pytest.raises(ValueError, match="'dbb' mode"):
        load_policy(CENTRALISED, gym.make(dbb_gym.ENV_ID, action_mode="grippers",
                                          time_feature="episode"))
