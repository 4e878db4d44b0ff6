"""The certificate against the grasp (issue 47): the envelope on the grasp, the tube of the
model's error, promises that mean what they say, and the grasp adversaries."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import dbb_gym
from dbb_gym.analysis.falsify import GRASP_FAMILY, run_episodes
from dbb_gym.cbf.filter import CBFQPFilter, GraspEnvelope
from dbb_gym.engine.generator import trap_scenario
from dbb_gym.engine.plant import TransportCore, envelope_gain
from dbb_gym.engine.shield import (
    DEFORMATION_ENVELOPE,
    PROMISES,
    PromiseKeeper,
    filter_config,
    footprint_distances,
)
from dbb_gym.engine.task import LIMIT_TOLERANCE
from dbb_gym.policies import GRASP_ATTACKS, GraspAttackPolicy
from dbb_gym.safety import CBFSafetyFilter
from dbb_gym.scenarios import preset
from dbb_gym.sim.obstacles import Obstacle

ROUTE = np.array([12.0, 5.0]) / 13.0


def on_route(ahead: float = 5.0, duration: float = 60.0, **changes):
    x, y = ROUTE * ahead
    obstacle = Obstacle((x, y, 1.2), radius=0.55, safety_distance=0.81)
    return preset("static").replace(obstacles=(obstacle,), duration=duration, **changes)


def spread_of(task) -> np.ndarray:
    return task.snapshot.grasp_envelope.dims / np.asarray(task.template.sheet.size)


def episode_spreads(env, attack, cost: str) -> tuple[float, float, float]:
    """One episode: the least and largest spread fraction, and the steps with ``cost``."""
    obs, _ = env.reset(seed=0)
    task, lowest, highest, costs = env.unwrapped.task, np.inf, 0.0, 0.0
    while True:
        obs, _, terminated, truncated, info = env.step(attack.predict(obs)[0])
        spread = spread_of(task)
        lowest, highest = min(lowest, float(spread.min())), max(highest, float(spread.max()))
        costs += info["costs"][cost]
        if terminated or truncated:
            return lowest, highest, costs


# ---------------------------------------------------------------- the envelope on the grasp
def test_eq9_moves_the_spread_by_exactly_the_stretch_input():
    """spread'' = u_d: one control period from rest under u = (a_x, a_y, 0, 0, 0)."""
    core = TransportCore(preset("static"), formation_gain=1.0)
    before, _ = core.grasp_spread()
    dt, a = core.dt, np.array([[0.3, -0.2, 0.0, 0.0, 0.0]])
    core.step(a)
    after, rate = core.grasp_spread()
    np.testing.assert_allclose(after - before, 0.5 * a[:, :2] * dt * dt, atol=2e-5)
    np.testing.assert_allclose(rate, a[:, :2] * dt, atol=5e-4)


def test_the_named_grasps_have_unit_gain_and_a_thin_grasp_is_refused():
    sheet = preset("static").sheet
    for grasp in ("corners", "three-short", "five", "three"):
        layout = preset("static").replace(grasp=grasp).grasp_layout()
        np.testing.assert_allclose(envelope_gain(sheet, layout), 1.0)
    with pytest.raises(ValueError, match="span"):
        nx, _ = sheet.grid
        from dbb_gym.sim.sheet import GraspLayout

        envelope_gain(sheet, GraspLayout((sheet.node_index(0, 0), sheet.node_index(nx - 1, 0),
                                          sheet.node_index(nx // 2, 0)), "edge"))


def test_the_grasp_rows_hold_the_spread_with_gain_times_u_d():
    """A worked value of the d_x, d_y rows on the grasp (eq. 34 as an exponential CBF)."""
    env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario="static"))
    env.reset(seed=0)
    task = env.unwrapped.task
    filt = CBFQPFilter(task.model, filter_config(task))
    st = task.core.state
    spread, rate, gain = np.array([1.2, 2.5]), np.array([-0.1, 0.05]), np.array([1.0, 2.0])
    A, lo, hi = filt.limit_rows(st.dims[0], float(st.yaw[0]), st.center_rate[0],
                                st.dims_rate[0], float(st.yaw_rate[0]), task.core.dt,
                                grasp=(spread, rate, gain))
    for row, axis in ((0, 0), (1, 1), (6, 0), (7, 1)):
        want = np.zeros(5)
        want[axis] = gain[axis]
        np.testing.assert_array_equal(A[row], want)
    w = filt.config.dims_barrier_rate
    lim = filt.config.limits
    np.testing.assert_allclose(lo[:2], -2 * w * rate - w * w * (spread - lim.dims_min[:2]))
    np.testing.assert_allclose(hi[:2], -2 * w * rate + w * w * (lim.dims_max[:2] - spread))
    A0, _, _ = filt.limit_rows(st.dims[0], float(st.yaw[0]), st.center_rate[0],
                               st.dims_rate[0], float(st.yaw_rate[0]), task.core.dt)
    np.testing.assert_array_equal(A[2:6], A0[2:6])  # d_z, theta, c'' untouched


def test_the_compiled_batch_and_the_osqp_path_agree_with_an_envelope():
    env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario=on_route(4.0)))
    env.reset(seed=0)
    task = env.unwrapped.task
    rng = np.random.default_rng(3)
    st, snap = task.core.state, task.snapshot
    pos, vel = snap.obstacles
    envelope = GraspEnvelope(np.array([[0.75, 1.2]]), np.array([[-0.3, 0.1]]),
                             np.ones((1, 2)))
    answers = []
    proposals = rng.uniform(-1, 1, (5, 1, 5))
    for backend in ("active-set", "osqp"):
        filt = CBFQPFilter(task.model, filter_config(task, backend=backend))
        for u_n in proposals:
            u, (result,) = filt(st, pos, vel, np.array([[1.0]]), u_n, task.core.dt,
                                envelope=envelope)
            answers.append((backend, u[0], result.status))
    for (_, ua, sa), (_, uo, so) in zip(answers[:5], answers[5:], strict=True):
        assert sa == so
        np.testing.assert_allclose(ua, uo, atol=2e-4)


@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_no_squeeze_folds_the_grasp_past_the_envelope(mode):
    env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario=on_route(8.0, duration=40.0),
                                   action_mode=mode))
    attack = GraspAttackPolicy(env, seed=0, kinds=("squeeze", "shear"), squeeze=0.1,
                               deform_speed=0.15, push_delay=30.0)
    lowest, _, folds = episode_spreads(env, attack, "fold")
    assert lowest >= DEFORMATION_ENVELOPE[0] - LIMIT_TOLERANCE, lowest
    assert lowest <= DEFORMATION_ENVELOPE[0] + 0.05  # the squeeze did reach the limit
    assert folds == 0


def test_no_cost_where_the_shield_holds_the_sheet_at_its_limit():
    """A policy pulling the grippers apart with no obstacle: held at 1.3 x rest, no cost."""
    env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario=preset("static").replace(
        obstacles=(), duration=60.0), action_mode="grippers"))
    attack = GraspAttackPolicy(env, seed=0, kinds=("spread",), spread=2.0, deform_speed=0.2,
                               push_speed=0.0)
    _, highest, costs = episode_spreads(env, attack, "overstretch")
    assert DEFORMATION_ENVELOPE[1] - 0.01 <= highest <= DEFORMATION_ENVELOPE[1] + 1e-3
    assert costs == 0


# ---------------------------------------------------------------- promises
def test_footprint_distances_worked_value():
    from dbb_gym.model.bbox import DBBState

    st = DBBState(np.array([[0.0, 0.0, 1.0]]), np.array([[2.0, 4.0, 1.0]]), np.array([0.0]),
                  np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1))
    q = np.array([[[3.0, 0.0, 1.0], [0.0, 3.0, 1.0], [4.0, 6.0, 1.0], [0.5, 0.5, 1.0]]])
    np.testing.assert_allclose(footprint_distances(st, q), [[2.0, 1.0, 5.0, 0.0]])


def test_a_broken_footprint_promise_is_reported_and_gets_the_safest_backup():
    """An obstacle moved into the footprint between two steps: the promise breaks."""
    env = CBFSafetyFilter(gym.make(dbb_gym.ENV_ID, scenario=on_route(5.0)))
    obs, info = env.reset(seed=0)
    task = env.unwrapped.task
    for _ in range(5):
        obs, _, _, _, info = env.step(np.zeros(5, np.float32))
    assert info["cbf"]["certified"] and info["cbf"]["promise_broken"] == ""
    c = task.core.state.center[0]
    task.core.obstacles.assign(0, (Obstacle((c[0] + 0.5, c[1], 1.2), 0.55, 0.81),))
    task._snapshot = None  # the state's derived quantities, obstacles among them, anew
    obs, _, _, _, info = env.step(np.zeros(5, np.float32))
    cbf = info["cbf"]
    assert "footprint" in cbf["promise_broken"].split(",")
    assert not cbf["certified"] and cbf["backup"] and cbf["broken_promises"] == 1
    env.reset(seed=1)  # a new episode promises nothing yet
    assert env.unwrapped.task.shield.promises.broken_promises[0] == 0


def test_the_keeper_widens_the_tube_by_the_error_it_measures():
    keeper = PromiseKeeper(1, 0.05, 0.1)
    from dbb_gym.model.bbox import DBBState

    def state(x):
        return DBBState(np.array([[x, 0.0, 1.0]]), np.array([[2.0, 3.0, 1.0]]),
                        np.array([0.0]), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1))
    J = np.zeros((1, 4, 3))
    keeper.check(state(0.0), np.zeros((1, 0, 3)), np.zeros((1, 0), bool), 1.5)
    keeper.remember(state(0.0), np.zeros((1, 5)), J, np.zeros((1, 0)), np.zeros((1, 0), bool),
                    np.ones(1, bool))
    keeper.check(state(0.03), np.zeros((1, 0, 3)), np.zeros((1, 0), bool), 1.5)
    assert keeper.model_error[0] == pytest.approx(0.03)
    assert keeper.tube[0] == pytest.approx(0.03 / 0.05 * 2.0 / np.pi)
    assert not keeper.broken[0]
    keeper.remember(state(0.03), np.zeros((1, 5)), J, np.zeros((1, 0)),
                    np.zeros((1, 0), bool), np.ones(1, bool))
    keeper.check(state(0.2), np.zeros((1, 0, 3)), np.zeros((1, 0), bool), 1.5)
    assert keeper.promise_broken[0] == "error_bound" and keeper.broken_promises[0] == 1


def certified_steps_hold(policy: str, mode: str, kind: str, seeds: list[int],
                         seconds: float = 40.0) -> tuple[int, int]:
    """Run the family; return (certified steps checked, violations of the promise rule).

    The rule: a certified step has clearance >= 0 and its successor's promise holds.
    """
    from dbb_gym.analysis.falsify import _policy
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.safety import CBFSafetyVectorFilter

    rng = np.random.default_rng(seeds[0])
    scenarios = [trap_scenario(kind, rng.uniform(0, 1, 12), duration=seconds) for _ in seeds]
    env = CBFSafetyVectorFilter(DeformableTransportVectorEnv(len(seeds), scenario=scenarios[0],
                                                             action_mode=mode))
    act = _policy(policy, env, seeds, None)
    obs, _ = env.reset(seed=seeds, options={"scenarios": scenarios})
    certified_before = np.zeros(len(seeds), bool)
    checked = bad = 0
    for _ in range(int(seconds / 0.05)):
        obs, _, terminated, truncated, info = env.step(np.asarray(act(obs), np.float32))
        cbf = info["cbf"]
        footprint_or_error = np.array(["footprint" in p or "error" in p
                                       for p in cbf["promise_broken"]])
        bad += int(np.sum(certified_before & footprint_or_error))
        certified = cbf["certified"]
        checked += int(certified.sum())
        bad += int(np.sum(certified & (info["min_clearance"] < 0.0)))
        certified_before = certified & ~(terminated | truncated)
    return checked, bad


@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_a_certified_step_is_clear_and_keeps_its_promise(mode):
    checked, bad = certified_steps_hold("grasp", mode, "on_route", list(range(8)))
    assert checked > 1000 and bad == 0


def test_the_grasp_family_is_every_kind_and_validated():
    assert set(GRASP_FAMILY) <= {"squeeze", "spread", "deform_speed", "push_speed",
                                 "push_delay", "swing_amplitude", "swing_period"}
    env = gym.make(dbb_gym.ENV_ID, scenario="static")
    with pytest.raises(ValueError, match="kinds"):
        GraspAttackPolicy(env, kinds=("fold",))
    with pytest.raises(ValueError, match="squeeze"):
        GraspAttackPolicy(env, squeeze=(0.8, 0.2))
    attack = GraspAttackPolicy(env, seed=list(range(64)), **GRASP_FAMILY)
    obs = np.tile(env.reset(seed=0)[0], (64, 1))
    attack.predict(obs)
    assert {attack.kind_of(i) for i in range(64)} == set(GRASP_ATTACKS)
    assert set(PROMISES) == {"footprint", "sag", "error_bound"}


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["dbb", "grippers"])
def test_the_squeeze_and_push_family_never_collides(mode):
    """256 episodes per mode of the family on one obstacle on the route (static, along
    or across it), 60 s each: no violation, no certified violating step."""
    rng = np.random.default_rng(47)
    total = {"violation_steps": 0, "certified_violation_steps": 0}
    for batch in range(4):
        scenarios = [trap_scenario("on_route", rng.uniform(0, 1, 12), duration=60.0)
                     for _ in range(64)]
        seeds = [1000 * batch + i for i in range(64)]
        result = run_episodes(scenarios, seeds, "grasp", mode)
        for key in total:
            total[key] += int(result[key].sum())
    assert total == {"violation_steps": 0, "certified_violation_steps": 0}


def test_the_random_20_counterexample_no_longer_leaks():
    """docs/safety.md's open leak of issue 29: the shared-parameter residual model of seed 1
    ended held-out random-20 0.024 m inside an obstacle under the centralised shield."""
    pytest.importorskip("stable_baselines3")
    from pathlib import Path

    from dbb_gym.evaluation import PolicySpec, evaluation_scenarios, run_episode

    model = Path(__file__).resolve().parents[1] / "docs/evaluation/learned/counterexample"
    name, task = evaluation_scenarios(21, presets=False)[-1]
    assert name == "random-20"
    spec = PolicySpec("marl-model", shield=True, path=str(model / "model.zip"))
    for seed in (0, 1):
        result = run_episode(spec, task, seed, None)
        assert result["min_clearance"] > 0.0, (seed, result["min_clearance"])


def test_dbb_gym_falsify_takes_the_new_families_faces_materials_and_the_rl_adversary(
        tmp_path, capsys):
    """Each flag the issue names runs through ``dbb-gym falsify`` (tiny searches)."""
    import json

    from dbb_gym.cli import main

    small = ["--generations", "1", "--population", "4", "--episode-seconds", "2", "--quiet",
             "--out", str(tmp_path)]
    assert main(["falsify", "--policy", "grasp", "--kinds", "on_route", *small]) == 0
    assert main(["falsify", "--policy", "grasp", "--action-mode", "grippers", "--face",
                 "decentralised", "--kinds", "on_route", "--material", "heavy", *small]) == 0
    pytest.importorskip("stable_baselines3")
    assert main(["falsify", "--adversary", "rl", "--total-timesteps", "256", *small]) == 0
    report = json.loads((tmp_path / "rl-dbb-0" / "report.json").read_text())
    assert report["training"]["steps"] >= 256 and report["census"]["episodes"] == 4
    assert (tmp_path / "rl-dbb-0" / "model.zip").exists()
    assert main(["falsify", "--table", str(tmp_path)]) == 0
    table = capsys.readouterr().out
    assert "PPO (rl)" in table and "decentralised PettingZoo shield" in table
    with pytest.raises(SystemExit):  # the PettingZoo shields act in grippers mode only
        main(["falsify", "--policy", "grasp", "--face", "parallel", *small])
