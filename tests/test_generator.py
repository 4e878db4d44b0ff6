"""The random task generator's traps (issue 26, first part): layouts the shield must hold in."""

import pickle

import gymnasium as gym
import numpy as np
import pytest

import dbb_gym
from dbb_gym.engine.generator import (
    TRAP_KINDS,
    TRAP_PARAMETERS,
    TRAP_SPEED_MAX,
    RandomScenarioGenerator,
    default_trap_share,
    trap_obstacles,
)


def _frame(sc):
    """Start, unit route direction and its normal of a task."""
    start = np.asarray(sc.start_position)
    route = np.asarray(sc.target.position) - start
    along = route / np.linalg.norm(route)
    return start, along, np.array([-along[1], along[0]])


def test_without_traps_the_stream_of_tasks_is_unchanged():
    """traps=0 is the stream before traps; up to difficulty 0.75 it is also the default's."""
    for difficulty in (0.0, 0.5, 0.75, 1.0):
        plain, off = (np.random.default_rng(3), np.random.default_rng(3))
        a = RandomScenarioGenerator(difficulty=difficulty,
                                    traps=None if difficulty <= 0.75 else 0.0)
        b = RandomScenarioGenerator(difficulty=difficulty, traps=0.0, trap_kinds=("chaser",))
        for _ in range(5):
            sa, sb = a(plain), b(off)
            assert sa == sb and sa.name == "random"


def test_at_high_difficulty_the_default_draws_a_share_of_traps():
    assert default_trap_share(0.5) == 0.0 and default_trap_share(1.0) == 0.25
    rng = np.random.default_rng(4)
    names = [RandomScenarioGenerator(difficulty=1.0)(rng).name for _ in range(400)]
    share = np.mean([n.startswith("trap-") for n in names])
    assert 0.18 < share < 0.32  # binomial(400, 0.25): +-3.5 sigma


@pytest.mark.parametrize("difficulty", [0.0, 0.5, 1.0])
def test_every_draw_is_a_trap_of_the_chosen_kinds(difficulty):
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(40):
        sc = RandomScenarioGenerator(difficulty=difficulty, traps=1.0)(rng)
        kind = sc.name.removeprefix("trap-")
        assert kind in TRAP_KINDS
        seen.add(kind)
        start, along, normal = _frame(sc)
        half_diag = 0.5 * np.hypot(*sc.sheet.size)
        for o in sc.obstacles:
            assert np.linalg.norm(o.velocity) <= TRAP_SPEED_MAX + 1e-12
            gap = np.linalg.norm(np.asarray(o.position[:2]) - start) - o.safety_distance
            assert gap >= half_diag + 0.3 - 1e-9  # clear of the start footprint at t = 0
        rel = [np.asarray(o.position[:2]) - start for o in sc.obstacles]
        vel = [np.asarray(o.velocity[:2]) for o in sc.obstacles]
        if kind in ("closing_gap", "crossing"):
            sides = [np.sign(r @ normal) for r in rel]
            assert sorted(sides) == [-1.0, 1.0]  # one on each side of the route
            for r, v in zip(rel, vel, strict=True):
                assert (v @ normal) * (r @ normal) < 0  # heading for the route
        else:
            blocker, chaser = sc.obstacles
            assert np.linalg.norm(blocker.velocity) == 0.0
            assert abs(rel[0] @ normal) <= 0.3 * half_diag + 1e-9 and rel[0] @ along > 0
            to_target = np.linalg.norm(np.subtract(blocker.position[:2], sc.target.position))
            reach = 0.5 * np.hypot(*sc.target.dims[:2]) + blocker.safety_distance
            assert to_target >= reach + 0.2 - 1e-9  # the target stays reachable
            assert rel[1] @ along < 0 and vel[1] @ along > 0  # behind, following
    assert seen == set(TRAP_KINDS)
    only = RandomScenarioGenerator(traps=1.0, trap_kinds=("crossing",))
    assert {only(rng).name for _ in range(5)} == {"trap-crossing"}


def test_a_share_of_traps():
    rng = np.random.default_rng(1)
    names = [RandomScenarioGenerator(traps=0.5)(rng).name for _ in range(200)]
    share = sum(n.startswith("trap-") for n in names) / len(names)
    assert 0.35 < share < 0.65  # binomial(200, 0.5): 4.2 standard deviations each side


def test_the_trap_parameters_span_their_ranges():
    sc = RandomScenarioGenerator(difficulty=1.0)(np.random.default_rng(2))
    for kind in TRAP_KINDS:
        low = trap_obstacles(kind, np.zeros(TRAP_PARAMETERS), sc)
        high = trap_obstacles(kind, np.ones(TRAP_PARAMETERS), sc)
        speeds = [np.linalg.norm(o.velocity) for o in high]
        assert max(speeds) == pytest.approx(TRAP_SPEED_MAX)
        assert min(o.radius for o in low) == pytest.approx(0.2)
        assert max(o.radius for o in high) == pytest.approx(0.6)
        assert sc.replace(obstacles=high).obstacles == high  # a valid scenario


@pytest.mark.parametrize("kwargs, match", [
    ({"traps": 1.5}, "traps"), ({"traps": -0.1}, "traps"), ({"trap_kinds": ()}, "trap_kinds"),
    ({"trap_kinds": ("maze",)}, "trap_kinds"), ({"trap_kinds": "chaser"}, "trap_kinds")])
def test_bad_trap_options_name_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RandomScenarioGenerator(**kwargs)


def test_bad_trap_parameters_name_the_field():
    sc = RandomScenarioGenerator()(np.random.default_rng(0))
    with pytest.raises(ValueError, match="kind"):
        trap_obstacles("maze", np.zeros(TRAP_PARAMETERS), sc)
    with pytest.raises(ValueError, match="params"):
        trap_obstacles("chaser", np.full(TRAP_PARAMETERS, 1.5), sc)
    with pytest.raises(ValueError, match="params"):
        trap_obstacles("chaser", np.zeros(3), sc)
    with pytest.raises(ValueError, match="route"):
        trap_obstacles("chaser", np.zeros(TRAP_PARAMETERS),
                       sc.replace(target=sc.target.__class__((0.0, 0.0), sc.target.dims,
                                                             sc.target.yaw)))


def test_environments_take_a_trap_generator_and_pickle():
    generator = RandomScenarioGenerator(traps=1.0)
    env = gym.make(dbb_gym.ENV_ID, scenario=generator)
    env.reset(seed=0)
    assert env.unwrapped.scenario.name.startswith("trap-")
    env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    assert clone.unwrapped.task.generator == generator


@pytest.mark.parametrize("kwargs", [{}, {"team_sizes": (3,)}, {"random_material": True},
                                    {"difficulty": 1.0, "team_sizes": (5,)}])
def test_held_targets_are_the_box_of_a_held_formation(kwargs):
    """The same draws as the plain targets (start, route, obstacles, yaw), with d_x, d_y
    the held sheet's box at the drawn stretch: a box the grasp can hold."""
    from dbb_gym.sim.sheet import held_dims

    plain = RandomScenarioGenerator(**kwargs)
    held = RandomScenarioGenerator(held_targets=True, **kwargs)
    for seed in range(4):
        a = plain(np.random.default_rng(seed))
        b = held(np.random.default_rng(seed))
        assert b.obstacles == a.obstacles and b.start_yaw == a.start_yaw
        assert b.target.position == a.target.position and b.target.yaw == a.target.yaw
        assert b.target.dims[2] == a.target.dims[2]
        stretch = np.array(a.target.dims[:2]) - np.array(a.sheet.size)  # the drawn scale
        expected = held_dims(b.sheet, b.grasp_layout(), tuple(stretch))[:2]
        np.testing.assert_allclose(b.target.dims[:2], expected, atol=1e-9)
        # a held box is at least as long as its formation: slack bulges, it never shrinks
        assert np.all(np.array(b.target.dims[:2]) >= np.array(a.target.dims[:2]) - 1e-3)


def test_held_targets_reach_a_shrunk_target_the_plain_draw_cannot():
    """Held-out random-8 (0.935 x 0.903 of the sheet): no formation holds the plain target
    (docs/learning.md); its held target is the box of the formation the scale asks for."""
    from dbb_gym.evaluation import HELD_OUT_KEY, evaluation_scenarios

    plain = dict(evaluation_scenarios(32, presets=False))["random-8"]
    assert np.all(np.array(plain.target.dims[:2]) < 0.95 * np.array(plain.sheet.size))
    held = RandomScenarioGenerator(held_targets=True)
    rng = np.random.default_rng(np.random.SeedSequence(1234, spawn_key=(HELD_OUT_KEY,)))
    draws = [held(rng) for _ in range(9)]
    assert draws[8].obstacles == plain.obstacles
    assert draws[8].target.dims[0] - plain.target.dims[0] > 0.05  # beyond the tolerance


def test_held_targets_must_be_a_bool():
    with pytest.raises(ValueError, match="held_targets"):
        RandomScenarioGenerator(held_targets="yes")
