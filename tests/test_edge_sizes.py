"""Every face at the edge sizes of its compiled kernels (issue 46, item 2).

No obstacle slots (K = 0), one, and more slots than obstacles (K = 8 > 6); no obstacle at
all, the task's own, and one sensed obstacle among many; teams of 3, 4 and 5; batches of 1
and 7. A kernel that reads past an array's end returns garbage or crashes the interpreter
only sometimes: ``make test-boundscheck`` runs this file (and the numerics subset) with
``NUMBA_BOUNDSCHECK=1``, where such a read raises ``IndexError`` every time.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import dbb_gym
from dbb_gym.engine.generator import RandomScenarioGenerator
from dbb_gym.safety import (
    CBFSafetyFilter,
    CBFSafetyVectorFilter,
    DecentralisedCBFSafetyFilter,
    ParallelCBFSafetyFilter,
)
from dbb_gym.scenarios import Scenario
from dbb_gym.sim.obstacles import Obstacle

STEPS = 12
SLOTS = (0, 1, 8)
TEAMS = (3, 4, 5)


def obstacle_fields(task: Scenario) -> dict[str, Scenario]:
    """The task with no obstacle, its own, and one obstacle sensed among five far away."""
    x, y = task.start_position
    near = Obstacle((x + 2.5, y, 1.2), radius=0.3, safety_distance=0.55)
    far = tuple(Obstacle((x + 200.0 + 5 * i, y - 200.0, 1.2), radius=0.3,
                         safety_distance=0.55) for i in range(5))
    return {"none": task.replace(obstacles=()), "drawn": task,
            "one-sensed": task.replace(obstacles=(near, *far))}


def run_gym(env: Any, steps: int = STEPS) -> None:
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        assert np.isfinite(reward)
        if terminated or truncated:
            env.reset()
    env.close()


def run_vector(env: Any, steps: int = STEPS) -> None:
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        obs, reward, *_ = env.step(env.action_space.sample())
        assert obs.shape[0] == env.num_envs and np.isfinite(reward).all()
    env.close()


def run_parallel(env: Any, steps: int = STEPS) -> None:
    observations, _ = env.reset(seed=0)
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(i)
    for _ in range(steps):
        if not env.agents:
            observations, _ = env.reset()
        actions = {a: env.action_space(a).sample() for a in env.agents}
        observations, rewards, *_ = env.step(actions)
        for agent, obs in observations.items():
            assert env.observation_space(agent).contains(obs)
    env.close()


def run_sb3(venv: Any, steps: int = STEPS) -> None:
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (venv.num_envs, *venv.action_space.shape))
        obs, reward, _, _ = venv.step(actions.astype(np.float32))
        assert np.isfinite(obs).all() and np.isfinite(reward).all()
    venv.close()


def run_torchrl(env: Any, steps: int = STEPS) -> None:
    td = env.reset()
    for _ in range(steps):
        td = env.step(env.rand_action(td))["next"]
        assert td["agents", "observation"].isfinite().all()


def gym_face(action_mode: str, shield: bool) -> Callable[[Scenario, int], None]:
    def run(task: Scenario, slots: int) -> None:
        env = gym.make(dbb_gym.ENV_ID, scenario=task, num_obstacles=slots,
                       action_mode=action_mode)
        run_gym(CBFSafetyFilter(env) if shield else env)
    return run


def vector_face(num_envs: int, shield: bool) -> Callable[[Scenario, int], None]:
    def run(task: Scenario, slots: int) -> None:
        env = gym.make_vec(dbb_gym.ENV_ID, num_envs=num_envs,
                           vectorization_mode="vector_entry_point", scenario=task,
                           num_obstacles=slots)
        run_vector(CBFSafetyVectorFilter(env) if shield else env)
    return run


def parallel_face(shield: Any) -> Callable[[Scenario, int], None]:
    def run(task: Scenario, slots: int) -> None:
        env = dbb_gym.parallel_env(scenario=task, num_obstacles=slots)
        run_parallel(shield(env) if shield else env)
    return run


def shared_face(num_tasks: int, shield_mode: str) -> Callable[[Scenario, int], None]:
    def run(task: Scenario, slots: int) -> None:
        from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

        run_sb3(SharedParameterVecEnv(num_tasks, seed=0, shield=True, shield_mode=shield_mode,
                                      scenario=task, num_obstacles=slots))
    return run


def sb3_face(num_envs: int) -> Callable[[Scenario, int], None]:
    def run(task: Scenario, slots: int) -> None:
        from dbb_gym.envs.sb3 import SB3VecEnv
        from dbb_gym.envs.vector_env import DeformableTransportVectorEnv

        venv = CBFSafetyVectorFilter(DeformableTransportVectorEnv(
            num_envs, scenario=task, num_obstacles=slots))
        run_sb3(SB3VecEnv(venv, seed=0))
    return run


def torchrl_face(num_tasks: int) -> Callable[[Scenario, int], None]:
    def run(task: Scenario, slots: int) -> None:
        from dbb_gym.envs.torchrl_team import TeamTorchRLEnv

        run_torchrl(TeamTorchRLEnv(num_tasks, seed=0, shield="decentralised", scenario=task,
                                   num_obstacles=slots))
    return run


HAS_SB3 = importlib.util.find_spec("stable_baselines3") is not None
HAS_TORCHRL = importlib.util.find_spec("torchrl") is not None
needs_sb3 = pytest.mark.skipif(not HAS_SB3, reason="the train extra")
needs_torchrl = pytest.mark.skipif(not HAS_TORCHRL, reason="the torchrl extra")

FACES = [
    pytest.param(gym_face("dbb", False), id="gym-dbb"),
    pytest.param(gym_face("grippers", False), id="gym-grippers"),
    pytest.param(gym_face("dbb", True), id="gym-shield-dbb"),
    pytest.param(gym_face("grippers", True), id="gym-shield-grippers"),
    pytest.param(vector_face(1, False), id="vector-1"),
    pytest.param(vector_face(7, False), id="vector-7"),
    pytest.param(vector_face(1, True), id="vector-shield-1"),
    pytest.param(vector_face(7, True), id="vector-shield-7"),
    pytest.param(parallel_face(None), id="parallel"),
    pytest.param(parallel_face(ParallelCBFSafetyFilter), id="parallel-shield"),
    pytest.param(parallel_face(DecentralisedCBFSafetyFilter), id="parallel-dshield"),
    pytest.param(sb3_face(7), id="sb3-shield-7", marks=needs_sb3),
    pytest.param(shared_face(1, "centralised"), id="shared-shield-1", marks=needs_sb3),
    pytest.param(shared_face(7, "decentralised"), id="shared-dshield-7", marks=needs_sb3),
    pytest.param(torchrl_face(7), id="torchrl-team-7", marks=needs_torchrl),
]


@pytest.fixture(scope="module", params=TEAMS, ids=[f"team{n}" for n in TEAMS])
def fields(request: pytest.FixtureRequest) -> dict[str, Scenario]:
    task = RandomScenarioGenerator(team_sizes=(request.param,))(np.random.default_rng(3))
    return obstacle_fields(task)


@pytest.mark.parametrize("slots", SLOTS, ids=[f"K{k}" for k in SLOTS])
@pytest.mark.parametrize("face", FACES)
def test_every_face_runs_at_the_edge_sizes(face: Callable[[Scenario, int], None], slots: int,
                                           fields: dict[str, Scenario]) -> None:
    for task in fields.values():
        face(task, slots)


def test_the_slots_hold_what_is_sensed_at_k_zero_one_and_more_than_obstacles() -> None:
    """K = 0: no slot; K = 1: the nearest sensed; K = 8 > obstacles: the rest zeros."""
    task = obstacle_fields(RandomScenarioGenerator()(np.random.default_rng(3)))["one-sensed"]
    for slots in SLOTS:
        env = gym.make(dbb_gym.ENV_ID, scenario=task, num_obstacles=slots)
        env.reset(seed=0)
        layout = env.unwrapped.task.layout  # type: ignore[attr-defined]
        seen = layout.sensed_obstacles(env.unwrapped.task.snapshot)  # type: ignore[attr-defined]
        assert seen.shape[1] == slots
        if slots:
            assert seen[0, 0, 8] == 1.0  # the one near obstacle is sensed...
            assert not seen[0, 1:].any()  # ...and no far one
        env.close()
