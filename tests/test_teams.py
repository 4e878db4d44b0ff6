"""Teams of 3, 4 and 5 grippers (issue 29): the random tasks' team option, the held sheet's
sag, the shield's refusal of a task it could not finish, and success per team size."""

import gymnasium as gym
import numpy as np
import pytest

import dbb_gym
from dbb_gym.engine.generator import TEAM_GRASPS, RandomScenarioGenerator
from dbb_gym.evaluation import (
    PolicySpec,
    evaluation_scenarios,
    summarise,
    summary_columns,
    to_markdown,
)
from dbb_gym.safety import CBFSafetyFilter
from dbb_gym.scenarios import preset
from dbb_gym.sim.sheet import GraspLayout, held_dims, settled_rest_state, settled_state


def test_one_team_size_keeps_the_stream_of_tasks():
    """No draw for the team when there is no choice: (4,) is the default stream."""
    for difficulty in (0.0, 0.5, 1.0):
        a, b = np.random.default_rng(5), np.random.default_rng(5)
        plain = RandomScenarioGenerator(difficulty=difficulty)
        four = RandomScenarioGenerator(difficulty=difficulty, team_sizes=(4,))
        for _ in range(4):
            assert plain(a) == four(b)


def test_each_size_holds_the_same_task_in_its_layout():
    tasks = {n: RandomScenarioGenerator(team_sizes=(n,))(np.random.default_rng(9))
             for n in TEAM_GRASPS}
    for n, task in tasks.items():
        assert task.grasp == TEAM_GRASPS[n]
        assert task.grasp_layout().num_grippers == n
        assert task.target.position == tasks[4].target.position
        assert task.target.dims[:2] == tasks[4].target.dims[:2]
        assert task.obstacles == tasks[4].obstacles
        # the target's d_z is the team's own sag at rest (not steered)
        assert task.target.dims[2] == pytest.approx(
            held_dims(task.sheet, task.grasp_layout())[2], abs=0.006)


def test_several_sizes_are_drawn_uniformly():
    rng = np.random.default_rng(0)
    generator = RandomScenarioGenerator(team_sizes=(3, 4, 5))
    counts = {n: 0 for n in TEAM_GRASPS}
    for _ in range(90):
        counts[generator(rng).grasp_layout().num_grippers] += 1
    assert all(15 <= c <= 45 for c in counts.values()), counts


@pytest.mark.parametrize("kwargs, match", [
    ({"team_sizes": ()}, "team_sizes"), ({"team_sizes": (2,)}, "team_sizes"),
    ({"team_sizes": (6, 4)}, "team_sizes"), ({"team_sizes": 3}, "team_sizes"),
    ({"team_sizes": (True,)}, "team_sizes"),
    ({"team_sizes": (3,), "random_grasp": True}, "random_grasp"),
])
def test_bad_team_options_name_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RandomScenarioGenerator(**kwargs)


def test_an_environment_refuses_a_generator_of_several_team_sizes():
    with pytest.raises(ValueError, match=r"team_sizes=\(3,\)"):
        gym.make(dbb_gym.ENV_ID, scenario=RandomScenarioGenerator(team_sizes=(3, 5)))
    env = gym.make(dbb_gym.ENV_ID, scenario=RandomScenarioGenerator(team_sizes=(3,)),
                   action_mode="grippers")
    assert env.action_space.shape == (6,)
    env.reset(seed=1)
    assert env.step(env.action_space.sample())[0].shape == env.observation_space.shape


def test_the_held_state_moves_the_grippers_as_eq9_does():
    sheet = preset("static").sheet
    grasp = GraspLayout.three_short(sheet)
    assert np.array_equal(settled_state(sheet, grasp), settled_rest_state(sheet, grasp))
    stretch = (0.3, -0.2)
    nodes = settled_state(sheet, grasp, stretch)
    rest = sheet.rest_positions()[list(grasp.nodes), :2]
    expected = rest + np.sign(np.round(rest, 9)) * np.array(stretch) / 2
    np.testing.assert_allclose(nodes[list(grasp.nodes), :2], expected, atol=1e-12)
    # the middle gripper (x = 0) keeps its x; the sheet spans the grippers' stretch
    assert held_dims(sheet, grasp, stretch)[0] == pytest.approx(sheet.size[0] + 0.3, abs=0.01)
    with pytest.raises(ValueError, match="stretch"):
        held_dims(sheet, grasp, (np.nan, 0.0))


def test_stretching_lifts_the_hanging_sheet():
    sheet = preset("static").sheet
    for grasp in (GraspLayout.corners(sheet), GraspLayout.three_short(sheet)):
        sags = [held_dims(sheet, grasp, (s, s))[2] for s in (-0.3, 0.0, 0.3)]
        assert sags[0] > sags[1] > sags[2]


def test_every_team_reaches_its_random_targets_within_the_shields_limits():
    """The drawn target held by its team hangs within d_z^max, at every difficulty."""
    for n in TEAM_GRASPS:
        for difficulty in (0.5, 1.0):
            rng = np.random.default_rng(100 + n)
            generator = RandomScenarioGenerator(difficulty=difficulty, team_sizes=(n,))
            for _ in range(4):
                task = generator(rng)
                stretch = np.asarray(task.target.dims[:2]) - np.asarray(task.sheet.size)
                sag = held_dims(task.sheet, task.grasp_layout(), tuple(stretch))[2]
                assert sag < task.filter.limits.dims_max[2] - 0.1, (n, task.target)


def test_the_shield_refuses_the_papers_three_and_takes_three_short():
    """The paper's three let the sheet hang 1.56 m, beyond d_z^max = 1.5 m (eq. 34)."""
    for grasp in ("three", "three-short", "corners", "five"):
        scenario = preset("static").replace(grasp=grasp)
        env = gym.make(dbb_gym.ENV_ID, scenario=scenario)
        if grasp == "three":
            with pytest.raises(ValueError, match=r"hangs d_z = 1\.5\d+ m.*d_z\^max 1\.5"):
                CBFSafetyFilter(env)
        else:
            CBFSafetyFilter(env).reset(seed=0)


def test_evaluation_sets_hold_each_task_by_each_team():
    scenarios = dict(evaluation_scenarios(2, presets=False, team_sizes=(3, 4, 5)))
    assert sorted(scenarios) == sorted(f"random-{k}-{n}g" for k in range(2) for n in (3, 4, 5))
    with pytest.raises(ValueError, match="team_sizes"):
        evaluation_scenarios(2, team_sizes=())
    with pytest.raises(ValueError, match="team_sizes"):
        evaluation_scenarios(2, team_sizes=(6,))
    default = dict(evaluation_scenarios(2, presets=False))
    for k in range(2):
        assert scenarios[f"random-{k}-4g"] == default[f"random-{k}"]
        assert scenarios[f"random-{k}-3g"].grasp == "three-short"


def test_models_act_for_their_own_team_only(tmp_path):
    path = tmp_path / "run" / "model.zip"
    path.parent.mkdir()
    (path.parent / "summary.json").write_text('{"args": {"action_mode": "dbb"}}')
    model = PolicySpec("model", True, str(path))
    assert model.acts_for(4) and not model.acts_for(3)
    assert PolicySpec("fast-nominal", True).acts_for(3)


def test_the_summary_gives_success_per_team_size():
    def row(policy, scenario, grippers, success):
        return {"policy": policy, "scenario": scenario, "grippers": grippers, "episodes": 1,
                "success_rate": success, "collision_rate": 0.0, "worst_clearance": 0.3,
                "error_center": 0.1, "error_yaw": 0.0, "interventions_per_step": 0.5,
                "success_at_horizon": None}
    rows = [row("a", "random-0-3g", 3, 1.0), row("a", "random-1-3g", 3, 0.0),
            row("a", "random-0-4g", 4, 1.0), row("a", "random-1-4g", 4, 1.0),
            row("b", "random-0-4g", 4, 0.0), row("b", "random-1-4g", 4, 1.0)]
    summary = {r["policy"]: r for r in summarise(rows)}
    assert summary["a"]["success_3g"] == 0.5 and summary["a"]["success_4g"] == 1.0
    assert summary["b"]["success_3g"] is None and summary["b"]["success_4g"] == 0.5
    table = to_markdown(list(summary.values()), summary_columns(list(summary.values())))
    assert "success, 3 grippers" in table and "success, 4 grippers" in table
    one_team = summarise([r for r in rows if r["grippers"] == 4])
    assert not any(k.startswith("success_4") for r in one_team for k in r)


def test_info_costs_are_the_separate_cmdp_terms():
    """``info["costs"]`` at reset and every step, each term what its definition says."""
    from dbb_gym.engine.task import COST_TERMS
    from dbb_gym.envs.flat_info import FlatInfo

    env = gym.make(dbb_gym.ENV_ID, scenario="static")
    task = env.unwrapped.task
    _, info = env.reset(seed=0)
    assert set(info["costs"]) == set(COST_TERMS)
    seen = {term: 0.0 for term in COST_TERMS}
    action = np.array([1.0, 0.0, 0.0, 0.0, 0.0], np.float32)  # stretch d_x, head on
    for _ in range(400):
        _, _, terminated, truncated, info = env.step(action)
        costs = info["costs"]
        dims = task.core.state.dims[0, :2]
        low, high = task.dims_limits
        assert costs["collision"] == info["cost"] == float(info["min_clearance"] < 0)
        assert costs["inside_d"] == float(info["min_safety_margin"] < 0)
        assert costs["overstretch"] == float(np.any(dims > high[:2]))
        assert costs["fold"] == float(np.any(dims < low[:2]))
        for term in COST_TERMS:
            seen[term] = max(seen[term], costs[term])
        if terminated or truncated:
            break
    assert seen["overstretch"] == 1.0  # the unshielded push stretched it past d^max
    flat = FlatInfo(gym.make(dbb_gym.ENV_ID, scenario="static"))
    _, reset_info = flat.reset(seed=0)
    step_info = flat.step(np.zeros(5, np.float32))[-1]
    assert {f"costs/{t}" for t in COST_TERMS} <= set(reset_info) == set(step_info)
    venv = gym.make_vec(dbb_gym.ENV_ID, num_envs=2, vectorization_mode="vector_entry_point",
                        flat_info=False)
    venv.reset(seed=0)
    infos = venv.step(np.zeros((2, 5), np.float32))[-1]
    assert infos["costs"]["collision"].shape == (2,) and infos["_costs"].all()
    penv = dbb_gym.parallel_env(flat_info=False, scenario="static")
    penv.reset(seed=0)
    infos = penv.step({a: np.zeros(2, np.float32) for a in penv.agents})[-1]
    assert all(set(i["costs"]) == set(COST_TERMS) for i in infos.values())
