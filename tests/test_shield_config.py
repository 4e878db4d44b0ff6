"""ShieldConfig: every shield option declared once, validated once (issue 27)."""

from __future__ import annotations

import inspect
import pickle

import gymnasium as gym
import numpy as np
import pytest

import dbb_gym
from dbb_gym import marl
from dbb_gym.cbf.backup import BackupConfig
from dbb_gym.control.deadlock import DeadlockConfig
from dbb_gym.engine.shield import DecentralisedShield, Shield, ShieldConfig, shield_option
from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
from dbb_gym.evaluation import PolicySpec
from dbb_gym.safety import (
    CBFSafetyFilter,
    CBFSafetyVectorFilter,
    DecentralisedCBFSafetyFilter,
    ParallelCBFSafetyFilter,
)

WRAPPERS = (CBFSafetyFilter, CBFSafetyVectorFilter, ParallelCBFSafetyFilter,
            DecentralisedCBFSafetyFilter)


@pytest.mark.parametrize("field, value", [
    ("shield_mode", "local"), ("form", "round"), ("working_set", 0), ("residual", "all"),
    ("timing", "yes"), ("backend", "cvxpy"), ("deadlock", "on"), ("model", "learned"),
    ("certificate", "maybe"), ("shares", "even"), ("sensing", "all"), ("margin", -0.1)])
def test_a_bad_option_is_refused_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        ShieldConfig(**{field: value})


@pytest.mark.parametrize("options, match", [
    ({"shield_mode": "decentralised", "deadlock": True}, "deadlock"),
    ({"shield_mode": "decentralised", "model": "online"}, "model"),
    ({"shield_mode": "decentralised", "form": "paper"}, "form"),
    ({"shield_mode": "decentralised", "certificate": False}, "certificate"),
    ({"sensing": "shared"}, "decentralised"),
    ({"shares": "fixed"}, "decentralised"),
    ({"margin": 0.1}, "decentralised")])
def test_the_cross_rules_live_in_the_config(options, match):
    with pytest.raises(ValueError, match=match):
        ShieldConfig(**options)


def test_of_replaces_fields_and_refuses_unknown_names_and_types():
    base = ShieldConfig(timing=True)
    assert ShieldConfig.of(base, backend="osqp") == ShieldConfig(timing=True, backend="osqp")
    assert ShieldConfig(deadlock=True).deadlock == DeadlockConfig()
    assert ShieldConfig(deadlock=False) == ShieldConfig()
    with pytest.raises(TypeError, match="unknown shield option"):
        ShieldConfig.of(shield_timing=True)
    with pytest.raises(TypeError, match="ShieldConfig"):
        ShieldConfig.of("paper")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="deadlock.*shield=True"):
        shield_option(False, deadlock=True)
    assert shield_option(False, timing=True) is None


def test_no_wrapper_repeats_the_signature():
    for wrapper in WRAPPERS:
        params = list(inspect.signature(wrapper.__init__).parameters.values())
        assert [p.name for p in params] == ["self", "env", "config", "options"], wrapper
        assert params[-1].kind is inspect.Parameter.VAR_KEYWORD


def test_every_face_builds_the_shield_its_config_says():
    config = ShieldConfig(backend="osqp", certificate=BackupConfig(horizon=3.0))
    single = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static"), config, timing=True)
    assert single.config == ShieldConfig.of(config, timing=True)
    assert single.shield.timing and single.shield.gatekeeper.config.horizon == 3.0
    vector = CBFSafetyVectorFilter(DeformableTransportVectorEnv(2, scenario="static"),
                                   deadlock=True)
    assert vector.shield.resolver is not None
    per_gripper = DecentralisedCBFSafetyFilter(marl.parallel_env(scenario="static"),
                                               shares="fixed")
    assert isinstance(per_gripper.shield, DecentralisedShield)
    assert per_gripper.shield.shares == "fixed"
    with pytest.raises(ValueError, match="DecentralisedCBFSafetyFilter"):
        ParallelCBFSafetyFilter(marl.parallel_env(scenario="static"),
                                shield_mode="decentralised")
    with pytest.raises(ValueError, match="ParallelCBFSafetyFilter"):
        DecentralisedCBFSafetyFilter(marl.parallel_env(scenario="static"), ShieldConfig())
    shielded = marl.parallel_env(scenario="static", shield=True, model="online")
    assert isinstance(shielded.shield, Shield) and shielded.shield.online is not None
    spec = PolicySpec("decentralised-nominal", shield=True, shield_mode="decentralised",
                      sensing="shared")
    assert spec.shield_config() == ShieldConfig(shield_mode="decentralised",
                                                sensing="shared")
    with pytest.raises(ValueError, match="PolicySpec: model"):
        PolicySpec("marl-model", shield=True, shield_mode="decentralised", model="online")


def test_a_configured_wrapper_pickles_and_steps_the_same():
    env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static"),
                          ShieldConfig(backend="active-set"), deadlock=True)
    env.reset(seed=3)
    clone = pickle.loads(pickle.dumps(env))
    a = np.full(env.action_space.shape, 0.3, np.float32)
    np.testing.assert_array_equal(env.step(a)[0], clone.step(a)[0])
    assert clone.config == env.config
