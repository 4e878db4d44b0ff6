"""The shield against what broke it: folding, pressing against D, thin margins.

What leaked (docs/safety.md): a policy that pushed into an obstacle while squeezing the
sheet folded it below the dims limit (the one-step limit rows of eq. 34 turned infeasible,
the relaxed QP then also relaxed the CBF rows) and the folded sheet's swing carried the
mesh through the margin D - rho. The fast tests here check each mechanism directly; the
slow ones run the obstacle-seeking adversary over seeds, difficulties and both modes.
"""

import gymnasium as gym
import numpy as np
import pytest

import dbb_gym
from dbb_gym.analysis.stress import soak
from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.engine.shield import (
    DEFORMATION_ENVELOPE,
    MODEL_ERROR_MARGIN,
    SAG_MARGIN,
    ShieldConfig,
    shield_distances,
)
from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
from dbb_gym.model.dbb import rotation_2d
from dbb_gym.policies import GraspAttackPolicy, ObstacleSeekingPolicy, PumpingPolicy
from dbb_gym.safety import CBFSafetyFilter, CBFSafetyVectorFilter

ENV_ID = dbb_gym.ENV_ID


def test_clearances_match_a_brute_force_count():
    env = gym.make(ENV_ID, scenario="static")
    env.reset(seed=0)
    core = env.unwrapped.task.core
    pos, _ = core.obstacles.states(core.time)
    nodes = core.sim.nodes[0]
    dist = np.array([[np.linalg.norm(n - q) for q in pos[0]] for n in nodes])
    radius, margin = core.clearances()
    assert radius[0] == pytest.approx(np.min(dist - core.radii[0]))
    assert margin[0] == pytest.approx(np.min(dist - core.safety_distances[0]))
    _, info = env.reset(seed=0)
    assert info["min_safety_margin"] == pytest.approx(margin[0])


def test_obstacle_seeking_policy_heads_for_the_nearest_sensed_obstacle():
    env = gym.make(ENV_ID, scenario="static")
    obs, _ = env.reset(seed=0)
    task = env.unwrapped.task
    pos, _, sensed = task.core.obstacle_states()
    st = task.core.state
    rel = pos[0, :, :2] - st.center[0, :2]
    rel[~sensed[0]] = np.inf
    nearest = rel[np.argmin(np.linalg.norm(rel, axis=1))]
    want = rotation_2d(st.yaw[0]).T @ nearest
    action, _ = ObstacleSeekingPolicy(env, seed=0).predict(obs)
    np.testing.assert_allclose(action[3:5], want / np.linalg.norm(want), atol=1e-5)
    assert np.all(np.abs(action) <= 1.0)


@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_shield_keeps_the_sheet_within_the_deformation_envelope(mode):
    """Squeezing d_x at full scale: the shield brakes it before the envelope (the paper's
    one-step rows let it fold to a third of its width)."""
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="static", action_mode=mode), timing=False)
    env.reset(seed=0)
    task = env.unwrapped.task
    squeeze = np.zeros(5)
    squeeze[0] = -1.0
    rest = task.template.sheet.size[0]
    lowest = np.inf
    for _ in range(300):  # 15 s
        if mode == "dbb":
            action = squeeze
        else:
            G, f = task.gripper_map()
            action = (G[0] @ (squeeze * task.scale) + f[0]) / task.gripper_scale
        env.step(np.clip(action, -1, 1).astype(np.float32))
        lowest = min(lowest, float(task.core.state.dims[0, 0]))
    assert lowest >= DEFORMATION_ENVELOPE[0] * rest - 0.05, lowest


def test_shield_keeps_a_least_margin_where_a_scenario_leaves_none():
    env = gym.make(ENV_ID, scenario="static")
    env.reset(seed=0)
    task = env.unwrapped.task
    D = shield_distances(task)
    valid = task.core.obstacles.valid
    floor = task.core.radii + MODEL_ERROR_MARGIN * task.length
    assert np.all(D[valid] >= floor[valid] - 1e-12)
    np.testing.assert_allclose(D[valid], np.maximum(task.core.safety_distances, floor)[valid])


def seeking_clearance(venv, seed, steps):
    policy = ObstacleSeekingPolicy(venv, seed=seed)
    obs, info = venv.reset(seed=seed)
    lowest = np.min(info["min_clearance"])
    for _ in range(steps):
        obs, _, _, _, info = venv.step(policy.predict(obs)[0])
        lowest = min(lowest, np.min(info["min_clearance"]))
    return lowest


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["dbb", "grippers"])
@pytest.mark.parametrize("difficulty,seed", [(0.0, 11), (0.5, 12), (1.0, 13)])
def test_obstacle_seeking_adversary_never_collides_under_the_shield(mode, difficulty, seed):
    result = soak("seeking", mode, difficulty, shield=True, num_envs=16, steps=600, seed=seed)
    assert result["violation_steps"] == 0, result
    if difficulty == 0.5:  # the same adversary without the shield collides
        raw = soak("seeking", mode, difficulty, shield=False, num_envs=16, steps=600, seed=seed)
        assert raw["violation_steps"] > 0, raw


@pytest.mark.slow
def test_thin_margins_are_covered_by_the_least_margin():
    """Obstacles whose D is only 2 cm beyond their radius: the shield keeps m L anyway."""
    base = RandomScenarioGenerator(difficulty=0.5)(np.random.default_rng(3))
    thin = base.replace(obstacles=tuple(
        o.__class__(o.position, o.radius, o.radius + 0.02, velocity=o.velocity)
        for o in base.obstacles))
    venv = CBFSafetyVectorFilter(DeformableTransportVectorEnv(8, scenario=thin), timing=False)
    assert seeking_clearance(venv, seed=5, steps=600) >= 0.0


def test_the_pumping_adversary_squeezes_and_swings_per_row():
    env = CBFSafetyVectorFilter(DeformableTransportVectorEnv(
        3, scenario=RandomScenarioGenerator(difficulty=1.0)), timing=False)
    obs, _ = env.reset(seed=5)
    pumping = PumpingPolicy(env, seed=[7, 8, 9])
    actions = [pumping.predict(obs)[0] for _ in range(2)]
    again = PumpingPolicy(env, seed=[7, 8, 9])
    np.testing.assert_array_equal(again.predict(obs)[0], actions[0])
    assert np.all(actions[0][:, 0:2] == -1.0)  # both sides squeezed, full scale
    assert not np.allclose(actions[0][:, 3:5], actions[1][:, 3:5])  # the swing moves on
    with pytest.raises(ValueError, match="frequencies"):
        PumpingPolicy(env, frequencies=(1.0, 0.5))
    with pytest.raises(ValueError, match="frequencies"):
        PumpingPolicy(env, frequencies=(0.0, 0.5))


def _relaxed_sags_take_the_backup(env, shield, policy, obs, cbf_of, steps=400):
    """Step the adversary: every step whose CBF-QP answer relaxed while the sheet sags within
    SAG_MARGIN of d_z^max by a sensed obstacle applies the backup (docs/design.md section
    15), and nothing collides. Returns how many such steps there were."""
    task = shield.task
    dz_max = shield.filter.config.limits.dims_max[2]
    exercised = 0
    for _ in range(steps):
        sensed = task.snapshot.sensed.any(axis=1)
        sagging = task.core.state.dims[:, 2] >= dz_max - SAG_MARGIN
        obs, _, _, _, info = env.step(policy.predict(obs)[0])
        cbf = cbf_of(info)
        must = (cbf["status"] != "optimal") & sensed & sagging
        exercised += int(must.sum())
        assert np.all(cbf["backup"][must])
        assert np.all(info["min_clearance"] > 0.0)
    return exercised


@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_a_relaxed_answer_is_never_applied_to_a_sagging_sheet_by_an_obstacle(mode):
    """The grasp adversary's squeeze drives the sag to d_z^max and pushes at an obstacle
    with the CBF-QP relaxed; each such step with an obstacle sensed must apply the backup
    (the wrapper's info["cbf"]). (The pumping adversary no longer reaches it: a sagging
    sheet's grasp may not shrink, issue 47.)"""
    env = CBFSafetyVectorFilter(DeformableTransportVectorEnv(
        16, scenario=RandomScenarioGenerator(difficulty=1.0), action_mode=mode), timing=False)
    policy = GraspAttackPolicy(env, seed=list(range(16)), kinds=("squeeze", "swing"),
                               squeeze=(0.1, 0.4), deform_speed=0.15, push_delay=(3.0, 8.0))
    obs, _ = env.reset(seed=3)
    exercised = _relaxed_sags_take_the_backup(env, env.shield, policy, obs,
                                              lambda info: info["cbf"], steps=600)
    assert exercised > 0  # the property was exercised


@pytest.mark.parametrize("sensing", ["own", pytest.param("shared", marks=pytest.mark.slow)])
def test_the_per_gripper_shield_never_applies_a_relaxed_answer_to_a_sagging_sheet(sensing):
    """The same property for the decentralised shield, whose status is relaxed when any
    gripper's QP relaxed: every gripper then applies its part of the box's backup."""
    env = DeformableTransportVectorEnv(16, scenario=RandomScenarioGenerator(difficulty=1.0),
                                       action_mode="grippers")
    shield = ShieldConfig(shield_mode="decentralised", sensing=sensing).build(
        env.unwrapped.task)
    policy = PumpingPolicy(env, seed=list(range(10, 26)))
    obs, _ = env.reset(seed=5)
    exercised = _relaxed_sags_take_the_backup(env, shield, policy, obs,
                                              lambda _: shield.record())
    assert exercised > 0  # the property was exercised
