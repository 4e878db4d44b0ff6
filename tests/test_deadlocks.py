"""Stall detection, the deadlock resolution, the formation metric and the O1 bound (issue 15)."""

import json

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbb_gym import ENV_ID, marl
from dbb_gym.analysis.reproduce import RunLog, formation, run_scenario
from dbb_gym.cli import main
from dbb_gym.control.deadlock import (
    DeadlockConfig,
    DeadlockResolver,
    StallRule,
    blocked_sector,
)
from dbb_gym.engine.plant import _grasp_shape_projector
from dbb_gym.evaluation import PolicySpec, evaluation_scenarios
from dbb_gym.model.dbb import rotation_2d
from dbb_gym.model.identification import o1_upper_bound, observability_indices
from dbb_gym.policies import NominalPolicy
from dbb_gym.safety import CBFSafetyFilter
from dbb_gym.scenarios import preset

DT = 0.05
T = np.arange(0.0, 300.0, DT)


# ---------------------------------------------------------------- StallRule
def test_a_steady_approach_is_not_a_stall():
    for tau in (26.0, 100.0):  # the presets' slowest poles
        distance = 7.0 * np.exp(-T / tau)
        assert StallRule().longest(distance, DT, side=2.0) == 0.0


def test_a_plateau_far_from_the_target_is_a_stall_and_ends_it():
    distance = np.maximum(7.0 - 0.2 * T, 4.0)  # stuck 4 m short from t = 15 s
    rule = StallRule()
    assert rule.longest(distance, DT, side=2.0) == pytest.approx(T[-1] - 15.0, abs=1.0)
    assert rule.stalled_at_end(distance, DT, side=2.0)


def test_sliding_along_an_obstacle_without_progress_is_a_stall():
    """V-D's case: the box moves but its distance to the target hardly shrinks."""
    distance = 1.3 - 0.0005 * T  # 0.5 cm per 10 s at 1.3 m: under 1 % per window
    assert StallRule().longest(distance, DT, side=0.4) > 250.0


def test_no_stall_close_to_the_target():
    distance = np.full(T.shape, 0.2)  # within far x side = 0.5 m of the 2 m side
    assert StallRule().longest(distance, DT, side=2.0) == 0.0


@pytest.mark.parametrize("field, value", [("window", 0.0), ("min_progress", -1.0),
                                          ("min_ratio", -0.1), ("far", -1.0)])
def test_stall_rule_refuses_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        StallRule(**{field: value})


@pytest.mark.parametrize("value", ["yes", 3, DeadlockConfig])
def test_deadlock_option_refuses_other_values(value):
    with pytest.raises(ValueError, match="deadlock"):
        DeadlockConfig.of(value)


@pytest.mark.parametrize("field, value", [("gain", 0.0), ("hold", -1.0),
                                          ("min_acceleration", -1.0), ("rule", 1.0)])
def test_deadlock_config_refuses_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        DeadlockConfig(**{field: value})


# ---------------------------------------------------------------- the resolver
def test_blocked_sectors_merge_and_free_headings_pass():
    assert blocked_sector(np.array([-0.2, 0.1]), np.array([0.3, 0.6])) == (-0.2, 0.6)
    assert blocked_sector(np.array([0.1]), np.array([0.5])) is None
    assert blocked_sector(np.array([-0.5, 0.3]), np.array([0.2, 0.9])) == (-0.5, 0.2)


def _stalled_resolver(obstacles, target=(10.0, 0.0), steps=None):
    """A box held at the origin (no progress) in front of obstacles, after one window."""
    resolver = DeadlockResolver(1, DT, 2.0)
    obstacles = np.asarray(obstacles, float)[None]
    sensed = np.ones(obstacles.shape[:2], bool)
    u = np.array([[0.0, 0.0, 0.0, 0.1, 0.0]])  # the nominal pushes towards the target
    out = u
    for _ in range(steps or resolver.lag + 1):
        out = resolver(np.zeros((1, 3)), np.zeros(1), np.array([[2.0, 3.0]]),
                       np.array([target]), obstacles, np.full(sensed.shape, 0.6), sensed, u)
    return resolver, out - u


def test_the_push_follows_the_edge_of_the_blocked_sector():
    resolver, push = _stalled_resolver([(1.5, 0.0, 1.0)])  # within D + the box
    assert resolver.stalled[0] and resolver.active[0]
    # The box touches the obstacle's reach: the push is perpendicular to it (a tangent),
    # on the left (a tie), within the edge margin.
    turned = push[0, 3:5] + [0.1, 0.0]  # the new translation input
    direction = turned / np.linalg.norm(turned)
    assert abs(direction[0]) < np.sin(DeadlockResolver.EDGE_MARGIN) + 1e-9
    assert direction[1] > 0.9
    # The translation input is turned, its size kept (gain 1).
    assert np.linalg.norm(push[0, 3:5] + [0.1, 0.0]) == pytest.approx(0.1)
    assert np.all(push[0, :3] == 0.0)  # only the translation input


def test_obstacles_closer_than_the_box_is_wide_block_as_one():
    # Two obstacles 1.2 m apart across the way: no passing between them.
    pair = _stalled_resolver([(3.0, 0.6, 1.0), (3.0, -0.6, 1.0)])[1][0, 3:5] + [0.1, 0.0]
    single = _stalled_resolver([(3.0, 0.6, 1.0)])[1][0, 3:5] + [0.1, 0.0]
    assert abs(pair[1]) / np.linalg.norm(pair) > 0.5  # turned well away from the gap
    assert single[1] < 0.0  # one obstacle above the way: passed below it


def test_the_push_is_expressed_in_bb_axes():
    """The same world situation at two yaws gives the same world push."""
    pushes = []
    for yaw in (0.0, 0.7):
        resolver = DeadlockResolver(1, DT, 2.0)
        R = rotation_2d(yaw)
        u = np.concatenate([[0.0, 0.0, 0.0], R.T @ [0.1, 0.0]])[None]  # world +x
        for _ in range(resolver.lag + 1):
            out = resolver(np.zeros((1, 3)), np.full(1, yaw), np.array([[0.02, 0.02]]),
                           np.array([[10.0, 0.0]]), np.array([[[1.0, 0.0, 1.0]]]),
                           np.full((1, 1), 0.6), np.ones((1, 1), bool), u)
        pushes.append(R @ out[0, 3:5])
    assert np.linalg.norm(pushes[0]) == pytest.approx(0.1)
    assert np.allclose(pushes[0], pushes[1], atol=1e-3)


def test_no_push_without_a_sensed_obstacle_or_a_stall_and_reset_forgets():
    resolver = DeadlockResolver(2, DT, 2.0)
    u = np.tile([0.0, 0.0, 0.0, 0.1, 0.0], (2, 1))
    obstacles = np.array([[[2.0, 0.0, 1.0]], [[2.0, 0.0, 1.0]]])
    sensed = np.array([[False], [True]])
    for k in range(resolver.lag + 1):
        centre = np.array([[0.0, 0.0, 1.0], [0.3 * k * DT, 0.0, 1.0]])  # env 1 progresses
        out = resolver(centre, np.zeros(2), np.full((2, 2), 2.0), np.array([[10.0, 0.0]] * 2),
                       obstacles, np.full((2, 1), 0.6), sensed, u)
    assert resolver.stalled.tolist() == [True, False]
    assert not resolver.active.any() and np.array_equal(out, u)
    resolver.reset()
    assert not resolver.stalled.any()


def _log(grippers, center, yaw):
    sc = preset("static")
    log = RunLog(sc, True, None)  # type: ignore[arg-type]  # the model is not used
    log.grippers = [np.asarray(g, float) for g in grippers]
    log.center = [np.array([*c, 1.0]) for c in center]
    log.yaw = list(yaw)
    return log


@given(sx=st.floats(0.5, 2.0), sy=st.floats(0.5, 2.0), yaw=st.floats(-3.0, 3.0),
       shear=st.floats(0.05, 0.5))
@settings(max_examples=40, deadline=None)
def test_the_shape_residual_sees_shear_and_nothing_else(sx, sy, yaw, shear):
    rest = np.array([[-1.0, -1.5], [1.0, -1.5], [1.0, 1.5], [-1.0, 1.5]])
    assert _grasp_shape_projector(preset("static").sheet,
                                  preset("static").grasp_layout()).shape == (8, 8)
    R = rotation_2d(yaw)
    stretched = (rest * [sx, sy]) @ R.T + [3.0, -2.0]
    sheared = (rest + rest[:, [1]] * [shear, 0.0]) @ R.T + [3.0, -2.0]
    order = [0, 1, 2, 3]  # corners layout: around the sheet from (0, 0)
    log = _log([stretched[order], sheared[order]], [(3.0, -2.0)] * 2, [yaw] * 2)
    shape = formation(log)
    assert shape["shape_residual"][0] < 1e-9
    assert shape["shape_residual"][1] > 0.3 * shear
    assert np.isclose(shape["diagonals"][0, 0], shape["diagonals"][0, 1])


# ---------------------------------------------------------------- the O1 bound
@given(size=st.integers(3, 30), seed=st.integers(0, 10_000), g=st.floats(0.1, 2.0),
       phi=st.floats(0.1, 2.0))
@settings(max_examples=60, deadline=None)
def test_no_design_in_the_box_exceeds_the_o1_bound(size, seed, g, phi):
    rng = np.random.default_rng(seed)
    corners = rng.choice([-1.0, 1.0], size=(size, 3)) * [g, g, phi]
    uniform = rng.uniform(-1.0, 1.0, size=(size, 3)) * [g, g, phi]
    for design in (corners, uniform):
        assert observability_indices(design)["O1"] <= o1_upper_bound(g, phi) * (1 + 1e-12)


def test_an_orthogonal_two_level_design_reaches_the_bound_and_repeats_keep_it():
    half = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    design = half * [0.4, 0.4, 0.3]
    o1 = observability_indices(design)["O1"]
    assert o1 == pytest.approx(o1_upper_bound(0.4, 0.3), rel=1e-12)
    assert o1 == pytest.approx(0.387, abs=1e-3)
    assert observability_indices(np.vstack([design, design]))["O1"] == pytest.approx(o1)
    assert o1_upper_bound(0.89, 0.67) == pytest.approx(0.862, abs=1e-3)


# ---------------------------------------------------------------- wiring
def test_the_shield_option_reports_and_passes_the_checkers():
    from gymnasium.utils.env_checker import check_env

    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="random"), deadlock=True)
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    policy = NominalPolicy(env)
    for _ in range(5):
        obs, *_, info = env.step(policy.predict(obs)[0])
        assert info["cbf"]["resolving"] in (True, False)
    plain = CBFSafetyFilter(gym.make(ENV_ID, scenario="static"))
    plain.reset(seed=0)
    assert plain.step(plain.action_space.sample())[-1]["cbf"]["resolving"] is False


def test_deadlock_without_the_shield_is_refused():
    with pytest.raises(ValueError, match="shield"):
        PolicySpec("nominal", shield=False, deadlock=True)
    with pytest.raises(ValueError, match="shield"):
        run_scenario(preset("static").replace(duration=1.0), shield=False, deadlock=True)
    with pytest.raises(ValueError, match="shield"):
        marl.parallel_env(flat_info=False, scenario="static", deadlock=True)
    with pytest.raises(SystemExit):
        main(["reproduce", "static", "--out", "/tmp/x", "--no-shield", "--resolve-deadlocks"])


def test_reproduce_spread_and_deadlock_flags(tmp_path, monkeypatch):
    import dbb_gym.scenarios as scenarios

    short = preset("static").replace(duration=3.0)
    monkeypatch.setattr(scenarios, "preset", lambda name: short)
    main(["reproduce", "static", "--out", str(tmp_path), "--quiet", "--spread", "2",
          "--resolve-deadlocks", "--formation-gain", "0.5"])
    record = json.loads((tmp_path / "metrics.json").read_text())
    assert record["spread"]["runs"] == 2
    low, mid, high = record["spread"]["center"]
    assert low <= mid <= high
    assert record["formation"]["formation_gain"] == 0.5
    assert record["stall"]["resolution"] is True
    for key in ("last_sensed", "last_sensed_by_obstacle", "shield_intervals",
                "time_to_target", "center_error_every_50s"):
        assert key in record["timeline"]


@pytest.mark.slow
def test_the_resolution_ends_the_stalls_without_collisions():
    """Held-out random tasks on which the paper's controller + shield stalls.

    Counts over the 10 tasks, each with a margin of at least one task (measured here:
    the paper's controller stalls at the end on 4 and succeeds on 4 without the resolution,
    0 and 8 with it; the fast controller 0 and 9 both ways; no collision anywhere).
    """
    from dbb_gym.analysis.deadlocks import deadlock_study

    study = deadlock_study(num_random=10, progress=False, jobs=2)
    rows = {row["policy"]: row for row in study["table"]}
    for base in ("nominal+shield", "fast-nominal+shield"):
        off, on = rows[base], rows[base + "+deadlock"]
        assert on["collisions"] == 0  # safety: every episode
        assert on["stalled_at_end"] <= off["stalled_at_end"] + 1
        assert on["successes"] >= off["successes"] - 1  # the resolution costs no task
    paper, resolved = rows["nominal+shield"], rows["nominal+shield+deadlock"]
    assert paper["stalled_at_end"] >= 2  # the study has something to fix
    assert resolved["stalled_at_end"] <= paper["stalled_at_end"] - 2
    assert resolved["successes"] >= paper["successes"] + 2


def test_evaluation_rows_report_stalls():
    from dbb_gym.evaluation import evaluate

    scenario = evaluation_scenarios(1, presets=False)[0]
    name, sc = scenario
    rows = evaluate([PolicySpec("fast-nominal", shield=True, deadlock=True)],
                    [(name, sc.replace(duration=5.0))], progress=False)
    assert rows[0]["policy"] == "fast-nominal+shield+deadlock"
    assert "stall_rate" in rows[0] and "longest_stall" in rows[0]


def test_every_shield_form_takes_the_option_and_pickles():
    import pickle

    from pettingzoo.test import parallel_api_test

    from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

    parallel_api_test(marl.parallel_env(flat_info=False,
                                        scenario="random", shield=True, deadlock=True),
                      num_cycles=20)
    venv = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point",
                        flat_info=False,
                        scenario="random")
    from dbb_gym.safety import CBFSafetyVectorFilter

    shielded = CBFSafetyVectorFilter(venv, deadlock=DeadlockConfig(hold=5.0))
    shielded.reset(seed=0)
    infos = shielded.step(np.zeros((2, 5), np.float32))[-1]
    assert infos["cbf"]["resolving"].shape == (2,)
    shared = SharedParameterVecEnv(2, seed=0, shield=True, deadlock=True, scenario="random")
    shared.reset()
    shared.step(np.zeros((shared.num_envs, 2), np.float32))
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="static"), deadlock=True)
    env.reset(seed=0)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.shield.resolver is not None
    with pytest.raises(ValueError, match="shield"):
        SharedParameterVecEnv(2, deadlock=True, scenario="random")


@pytest.mark.parametrize("grasp", ["three-short", "five"])
def test_other_grasp_layouts_report_their_shape_and_run_resolved(grasp):
    from dbb_gym.analysis.reproduce import metrics

    sc = preset("static").replace(grasp=grasp, duration=12.0)
    m = metrics(run_scenario(sc, deadlock=True))
    assert "diagonals_start" not in m["formation"]  # quadrilaterals only
    assert m["formation"]["shape_residual_max"] >= 0.0 and not m["collided"]


def test_the_resolver_without_obstacles_never_pushes():
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario=preset("static").replace(obstacles=())),
                          deadlock=True)
    env.reset(seed=0)
    for _ in range(250):  # past one window, the box held still: stalled, nothing sensed
        info = env.step(np.zeros(5, np.float32))[-1]
        assert info["cbf"]["resolving"] is False
    assert env.shield.resolver.stalled[0]
