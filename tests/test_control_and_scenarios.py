import json
import pickle

import numpy as np
import pytest

from dbb_gym.control.nominal import NominalController, NominalGains, Target
from dbb_gym.engine.plant import TransportCore, grasp_rates, shape_projector
from dbb_gym.model.bbox import DBBState, procrustes_rotation
from dbb_gym.model.dbb import rotation_2d
from dbb_gym.scenarios import PRESET_NAMES, preset, scenario_from_dict


def test_nominal_controller_worked_value():
    """Eqs. (15)-(17) by hand for one state."""
    g = NominalGains(k1d=0.4, k2d=1.0, k1r=1.0, k2r=2.5, k1t=0.01, k2t=0.3)
    yaw = 0.5
    state = DBBState(center=np.array([[1.0, 2.0, 1.2]]), dims=np.array([[2.2, 2.9, 0.9]]),
                     yaw=np.array([yaw]), center_rate=np.array([[0.1, -0.2, 0.0]]),
                     dims_rate=np.array([[0.05, 0.0, 0.3]]), yaw_rate=np.array([0.1]))
    target = Target(position=(12.0, 5.0), dims=(2.0, 3.0, 0.95), yaw=-np.pi + 0.1)
    u = NominalController(g)(state, target)[0]
    assert u[0] == pytest.approx(-0.4 * 0.2 - 1.0 * 0.05)
    assert u[1] == pytest.approx(-0.4 * -0.1)
    e_theta = yaw - (-np.pi + 0.1) - 2 * np.pi  # wrapped to (-pi, pi]
    assert u[2] == pytest.approx(-1.0 * e_theta - 2.5 * 0.1)
    world = -0.01 * np.array([-11.0, -3.0]) - 0.3 * np.array([0.1, -0.2])
    np.testing.assert_allclose(u[3:], rotation_2d(yaw).T @ world)


def test_gain_presets_are_the_papers():
    assert NominalGains.preset("dynamic") == NominalGains(1.0, 2.0, 1.5, 3.0, 0.01, 0.3)
    assert NominalGains.preset("realistic").k1t == 0.0005
    with pytest.raises(ValueError, match="k2r must be a finite number > 0"):
        NominalGains(k2r=0.0)


def test_grasp_rates_of_a_rigid_motion(rng):
    body = rng.uniform(-1, 1, (5, 2))
    yaw, w, v, c = 0.3, 0.4, np.array([0.2, -0.1]), np.array([1.0, 2.0])
    R = rotation_2d(yaw)
    pos = c + body @ R.T
    vel = v + w * (pos - c) @ np.array([[0, 1], [-1, 0]])  # v + w x (p - c)
    center_rate, dims_rate, yaw_rate = grasp_rates(pos[None], vel[None], np.r_[c, 1.0][None],
                                                   np.array([yaw]))
    np.testing.assert_allclose(yaw_rate, [w])
    np.testing.assert_allclose(center_rate[0], v, atol=1e-12)
    np.testing.assert_allclose(dims_rate[0], 0.0, atol=1e-12)


@pytest.mark.parametrize("layout", ["three", "corners", "five"])
def test_shape_projector_removes_exactly_the_box_modes(layout):
    sc = preset("static").replace(grasp=layout)
    rest = sc.sheet.rest_positions()[list(sc.grasp_layout().nodes), :2]
    s = rest - rest.mean(axis=0)
    P = shape_projector(s)
    n = s.shape[0]
    np.testing.assert_allclose(P @ P, P, atol=1e-12)
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    assert round(np.trace(P)) == 2 * n - 5
    stretched = s * np.array([1.3, 0.8]) + np.array([0.4, -0.2])
    np.testing.assert_allclose(P @ (stretched - s).ravel(), 0.0, atol=1e-12)
    turned = s @ rotation_2d(1e-3).T
    np.testing.assert_allclose(P @ (turned - s).ravel(), 0.0, atol=1e-6)  # O(yaw^2)
    shear = s + 0.1 * s[:, ::-1]  # x += 0.1 y, y += 0.1 x: not a box motion
    assert np.linalg.norm(P @ (shear - s).ravel()) > 0.01 * np.linalg.norm(s)


def test_formation_correction_leaves_the_grasp_yaw_unchanged_to_first_order(rng):
    """A step along the correction moves the Procrustes yaw by O(step^2), not O(step)."""
    sc = preset("realistic")
    rest = sc.sheet.rest_positions()[list(sc.grasp_layout().nodes), :2]
    s = rest - rest.mean(axis=0)
    shape = s * np.array([1.3, 0.7]) + rng.normal(0, 0.02, s.shape)  # stretched and sheared
    e = (shape_projector(s) @ shape.ravel()).reshape(shape.shape)
    base = procrustes_rotation(shape[None], s[None])[0]
    changes = [abs(procrustes_rotation((shape - h * e)[None], s[None])[0] - base)
               for h in (1e-3, 2e-3)]
    assert changes[1] < 4.5 * changes[0] + 1e-15  # quadratic in h (linear would be 2x)
    assert changes[0] < 1e-6


def test_unicycles_realise_unsaturated_accelerations():
    sc = preset("realistic").replace(robot=preset("realistic").robot.__class__(
        kind="unicycle", lookahead=0.05, max_speed=10.0, position_noise=0.0))
    core = TransportCore(sc)
    ref = TransportCore(sc.replace(robot=sc.robot.__class__()))
    u = np.array([[0.01, -0.01, 0.02, 0.01, 0.005]])
    for _ in range(20):
        core.step(u)
        ref.step(u)
    np.testing.assert_allclose(core.sim.gripper_positions, ref.sim.gripper_positions, atol=1e-9)


def test_unicycle_speed_saturation():
    sc = preset("realistic")
    core = TransportCore(sc.replace(robot=sc.robot.__class__(kind="unicycle", max_speed=0.05)))
    for _ in range(100):
        core.step(np.array([[0.0, 0.0, 0.0, 0.5, 0.0]]))  # asks for 0.5 m/s^2 forwards
    speed = np.linalg.norm(core.sim.gripper_velocities, axis=-1)
    assert speed.max() <= 0.05 * 1.2  # v saturated; the look-ahead term adds a little


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_round_trip_their_dict_form(name):
    scenario = preset(name)
    data = json.loads(json.dumps(scenario.to_dict()))
    assert scenario_from_dict(data) == scenario
    assert pickle.loads(pickle.dumps(scenario)) == scenario


def test_dict_form_overrides_a_base_and_rejects_bad_keys():
    sc = scenario_from_dict({"base": "static", "target": {"yaw": 0.3},
                             "obstacles": [{"position": [5, 2, 1], "radius": 0.3,
                                            "safety_distance": 0.6,
                                            "velocity": [0.1, 0, 0]}]})
    assert sc.target.yaw == 0.3 and sc.target.position == (12.0, 5.0)
    assert len(sc.obstacles) == 1 and sc.obstacles[0].velocity == (0.1, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"unknown key\(s\) in scenario: \['colour'\]"):
        scenario_from_dict({"base": "static", "colour": "red"})
    with pytest.raises(ValueError, match=r"unknown key\(s\) in scenario.obstacles\[0\]"):
        scenario_from_dict({"base": "static", "obstacles": [{"pos": [0, 0, 0]}]})
    with pytest.raises(ValueError, match="radius must be a finite number > 0"):
        scenario_from_dict({"base": "static", "obstacles": [
            {"position": [0, 0, 0], "radius": -1, "safety_distance": 1}]})
    with pytest.raises(ValueError, match="scenario preset must be one of"):
        scenario_from_dict({"base": "nowhere"})
    with pytest.raises(ValueError, match="rate_source"):
        preset("static").replace(rate_source="magic")


def test_static_route_is_blocked():
    """The straight route from start to target passes through every static obstacle's D."""
    sc = preset("static")
    a, b = np.asarray(sc.start_position), np.asarray(sc.target.position)
    direction = (b - a) / np.linalg.norm(b - a)
    half_width = 1.0  # the 2 m side leads
    for obstacle in sc.obstacles:
        q = np.asarray(obstacle.position[:2]) - a
        offset = abs(q[0] * direction[1] - q[1] * direction[0])
        assert offset < half_width + obstacle.safety_distance


# ---------------------------------------------------------------- seams found as a user (issue 25)
@pytest.mark.parametrize("field, value, name", [
    ("start_yaw", "north", "start_yaw"), ("start_yaw", True, "start_yaw"),
    ("start_yaw", "1.5", "start_yaw"), ("start_position", [1.0, "x"], "start_position"),
    ("start_position", "ab", "start_position")])
def test_non_numbers_in_a_scenario_name_their_field(field, value, name):
    with pytest.raises(ValueError, match=f"{name} must be"):
        preset("static").replace(**{field: value})


@pytest.mark.parametrize("position", ["abc", ("1", "2", "3"), None, {"x": 1.0}])
def test_an_obstacle_position_that_is_not_numbers_names_the_field(position):
    from dbb_gym.sim.obstacles import Obstacle

    with pytest.raises(ValueError, match="position must be"):
        Obstacle(position=position, radius=0.1, safety_distance=0.2)
    data = {"base": "static",
            "obstacles": [{"position": position, "radius": 0.1, "safety_distance": 0.2}]}
    with pytest.raises(ValueError, match=r"scenario\.obstacles\[0\]: position must be"):
        scenario_from_dict(data)


def test_start_yaw_is_stored_as_a_float():
    assert type(preset("static").replace(start_yaw=1).start_yaw) is float


@pytest.mark.parametrize("control_dt", [10.0, 0.5, 0.0005, -0.05, float("nan")])
def test_a_control_period_the_model_cannot_serve_is_refused_with_the_range(control_dt):
    import gymnasium as gym

    import dbb_gym
    from dbb_gym.scenarios import CONTROL_DT_RANGE

    with pytest.raises(ValueError, match=r"control_dt must lie in \[0\.001, 0\.2\]"):
        gym.make(dbb_gym.ENV_ID, control_dt=control_dt)
    with pytest.raises(ValueError, match="control_dt must lie in"):
        preset("static").replace(control_dt=control_dt)
    low, high = CONTROL_DT_RANGE
    for ok in (low, high):
        assert preset("static").replace(control_dt=ok).control_dt == ok


def test_a_target_beyond_reach_within_the_duration_is_allowed_and_truncates():
    """The env's docstring (Episode End): a target farther than the speed limit x duration
    is a long transport cut short (evaluation horizons, curricula); the episode truncates
    with the observation clipped inside its space and finite rewards."""
    import dataclasses

    import gymnasium as gym

    import dbb_gym

    sc = preset("static")
    far = sc.replace(target=dataclasses.replace(sc.target, position=(1e6, 0.0)), duration=1.0)
    env = gym.make(dbb_gym.ENV_ID, scenario=far)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for _ in range(far.num_steps):
        obs, reward, term, trunc, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and np.isfinite(reward)
    assert trunc and not term and info["errors"]["center"] > 9e5
