"""The filter's two QP backends give the same answers on the QPs the shield meets."""

from collections import Counter
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

from dbb_gym import ENV_ID
from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.engine.shield import shield_distances
from dbb_gym.policies import ObstacleSeekingPolicy
from dbb_gym.safety import CBFQPFilter, CBFSafetyFilter, FilterConfig


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_active_set_backend_equals_osqp_along_adversarial_rollouts(seed):
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario=RandomScenarioGenerator(difficulty=0.5)),
                          timing=False)
    task = env.task
    policy = ObstacleSeekingPolicy(env, seed=seed)
    obs, _ = env.reset(seed=seed)
    config = env.shield.filter.config
    filters = {b: CBFQPFilter(task.model, replace(config, backend=b))
               for b in ("osqp", "active-set")}
    statuses: Counter[str] = Counter()
    osqp_gave_up = 0
    for _ in range(300):
        action = policy.predict(obs)[0]
        snap, core = task.snapshot, task.core
        pos, vel = snap.obstacles
        u_n = task.check_actions(action) * task.scale
        out = {b: f(core.state, pos, vel, shield_distances(task), u_n, core.dt, snap.sensed)
               for b, f in filters.items()}
        (u_ref, (r_ref,)), (u_act, (r_act,)) = out["osqp"], out["active-set"]
        statuses[r_ref.status] += 1
        obs, *_ = env.step(action)
        if r_act.status == "optimal" and r_ref.status == "relaxed" and r_ref.slack < 0.01:
            # A hard QP whose feasible set is a sliver: OSQP at eps 1e-8 declares it
            # infeasible and relaxes it by a hair; the exact method solves it.
            osqp_gave_up += 1
            continue
        assert r_act.status == r_ref.status
        np.testing.assert_allclose(u_act, u_ref, atol=1e-6)
    assert statuses["optimal"] > 0
    assert osqp_gave_up <= 3  # measured: 1 step in 900


def test_backend_is_validated():
    with pytest.raises(ValueError, match="backend"):
        FilterConfig(backend="cvxpy")
