"""Reliability: solver faults never escape a step nor pass a non-finite input (fault
injection), impossible materials are refused, the CLI reports its version."""

import gymnasium as gym
import numpy as np
import osqp
import pytest

from dbb_gym import ENV_ID
from dbb_gym.cbf import compiled_filter
from dbb_gym.model.bbox import DBBState
from dbb_gym.safety import CBFQPFilter, CBFSafetyFilter, CBFSafetyVectorFilter


def _pushed(env, steps=40):
    """Step the shielded env pushing at full scale into whatever is ahead."""
    env.reset(seed=0)
    push = np.array([0.5, 0.5, 0.5, 1.0, 1.0], np.float32)
    infos = []
    for _ in range(steps):
        *_, info = env.step(push)
        infos.append(info)
    return infos


def _raise(*args, **kwargs):
    raise RuntimeError("injected")


@pytest.mark.parametrize("where", ["solve", "update", "setup"])
def test_osqp_exceptions_become_braking_fallbacks(monkeypatch, where):
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="static"), backend="osqp")
    monkeypatch.setattr(osqp.OSQP, where, _raise)
    infos = _pushed(env)
    fallbacks = [i["cbf"] for i in infos if i["cbf"]["status"] == "fallback"]
    assert fallbacks, "the injected fault reached no QP"
    assert all(("raised" in f["reason"]) for f in fallbacks)
    assert all(np.isfinite(i["applied_action"]).all() for i in infos)


def test_a_solved_status_with_nan_entries_is_not_applied(monkeypatch):
    env = CBFSafetyFilter(gym.make(ENV_ID, scenario="static"), backend="osqp")
    real = osqp.OSQP.solve

    def nan_solution(self, *args, **kwargs):
        result = real(self, *args, **kwargs)
        result.x[:] = np.nan
        return result

    monkeypatch.setattr(osqp.OSQP, "solve", nan_solution)
    infos = _pushed(env)
    assert any(i["cbf"]["status"] == "fallback" for i in infos)
    assert all(np.isfinite(i["applied_action"]).all() for i in infos)


def _step_with_a_corrupted_answer(monkeypatch, num_envs, corrupt):
    """One shielded vector step whose compiled filter answer ``corrupt(u)`` changes."""
    venv = CBFSafetyVectorFilter(gym.make_vec(ENV_ID, num_envs=num_envs,
                                              vectorization_mode="vector_entry_point",
                                              flat_info=False))
    if venv.shield.filter.backend != "active-set":
        pytest.skip("numba not installed: the compiled batch is not used")
    real = compiled_filter.filter_batch

    def corrupted(*args):
        u, *rest = real(*args)
        corrupt(u)
        return (u, *rest)

    monkeypatch.setattr(compiled_filter, "filter_batch", corrupted)
    venv.reset(seed=0)
    return venv.step(np.ones((num_envs, 5), np.float32))[-1]


def test_a_non_finite_compiled_answer_becomes_the_braking_input(monkeypatch):
    def nan(u):
        u[1] = np.nan

    infos = _step_with_a_corrupted_answer(monkeypatch, 2, nan)
    assert list(infos["cbf"]["status"][1:]) == ["fallback"]
    assert "not finite" in infos["cbf"]["reason"][1]
    assert np.isfinite(infos["applied_action"]).all()


def test_the_standalone_filter_refuses_a_non_finite_state():
    env = gym.make(ENV_ID, scenario="static")
    task = env.unwrapped.task
    filt = CBFQPFilter(task.model)
    state = task.core.state
    for part in ("center", "yaw", "center_rate"):
        bad = {f: np.array(getattr(state, f), dtype=float) for f in
               ("center", "dims", "yaw", "center_rate", "dims_rate", "yaw_rate")}
        bad[part].flat[0] = np.nan
        with pytest.raises(ValueError, match=f"state.{part}"):
            filt(DBBState(**bad), np.zeros((1, 1, 3)), np.zeros((1, 1, 3)), np.ones(1),
                 np.zeros((1, 5)), 0.05)


@pytest.mark.parametrize("field", ["obstacle_positions", "obstacle_velocities",
                                   "safety_distances", "u_nominal"])
@pytest.mark.parametrize("bad_value", [np.nan, np.inf, -np.inf])
def test_the_standalone_filter_names_the_input_that_is_not_finite(field, bad_value):
    """One finiteness test covers the call's arrays; the error still names the one."""
    env = gym.make(ENV_ID, scenario="static")
    filt = CBFQPFilter(env.unwrapped.task.model)
    given = {"obstacle_positions": np.full((1, 2, 3), 5.0),
             "obstacle_velocities": np.zeros((1, 2, 3)), "safety_distances": np.ones(2),
             "u_nominal": np.zeros((1, 5))}
    filt(env.unwrapped.task.core.state, *given.values(), 0.05)  # as given: accepted
    given[field] = given[field].copy()
    given[field].flat[-1] = bad_value
    with pytest.raises(ValueError, match=f"^{field} must be finite"):
        filt(env.unwrapped.task.core.state, *given.values(), 0.05)


def test_a_compiled_answer_outside_the_box_becomes_the_braking_input(monkeypatch):
    def outside(u):
        u[2, 3] = 1e3  # far outside the acceleration box; the others untouched

    infos = _step_with_a_corrupted_answer(monkeypatch, 3, outside)
    assert infos["cbf"]["status"][2] == "fallback"
    assert "outside the box" in infos["cbf"]["reason"][2]
    assert "fallback" not in list(infos["cbf"]["status"][:2])
    assert np.abs(infos["applied_action"]).max() <= 1.0


@pytest.mark.parametrize("material", [{"stiffness": 1e9}, {"nodal_mass": 1e-9},
                                      {"damping": 1e7}])
def test_materials_needing_too_many_substeps_are_refused_at_construction(material):
    """Refused before any simulation (these made gym.make run for minutes)."""
    with pytest.raises(ValueError, match="MAX_SUBSTEPS"):
        gym.make(ENV_ID, scenario={"base": "static", "sheet": material})


def test_the_cli_reports_its_version(capsys):
    import dbb_gym
    from dbb_gym.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"dbb-gym {dbb_gym.__version__}"


@pytest.mark.parametrize("change,match", [
    ({"obstacles": None}, "scenario.obstacles must be a list"),
    ({"obstacles": [{"position": [0.0, 0.0, 1.0], "radius": 0.3, "safety_distance": 0.6}]},
     r"obstacles\[0\].*start in collision"),
    ({"target": {"position": [5.0, 5.0], "dims": [0.2, 3.0, 1.0]}}, "target.dims"),
    ({"target": {"position": [5.0, 5.0], "dims": [2.0, 9.0, 1.0]}}, "target.dims"),
])
def test_scenarios_that_cannot_work_are_refused_with_the_field(change, match):
    with pytest.raises(ValueError, match=match):
        gym.make(ENV_ID, scenario={"base": "static", **change})


def test_an_obstacle_beside_the_start_is_accepted():
    gym.make(ENV_ID, scenario={"base": "static", "obstacles": [
        {"position": [0.0, 2.5, 1.0], "radius": 0.3, "safety_distance": 0.6}]})


@pytest.mark.parametrize("shield", [False, True])
def test_pettingzoo_actions_are_checked(shield):
    from dbb_gym import marl

    penv = marl.parallel_env(flat_info=False, scenario="static", shield=shield, max_cycles=2)
    penv.reset(seed=0)
    good = {a: np.zeros(2, np.float32) for a in penv.agents}
    with pytest.raises(ValueError, match="unknown agent"):
        penv.step({**good, "gripper_9": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="floating-point"):
        penv.step({**good, penv.agents[0]: np.zeros(2, np.int64)})
    with pytest.raises(ValueError, match="missing"):
        penv.step({penv.agents[0]: np.zeros(2, np.float32)})
    penv.step(good)
    penv.step(good)
    with pytest.raises(RuntimeError, match="after the episode ended"):
        penv.step({})


@pytest.mark.parametrize("argv", [
    ["identify", "--samples", "2"], ["identify", "--pool", "0"],
    ["identify", "--samples", "7", "--pool", "5"], ["identify", "--tolerance", "nan"],
    ["identify", "--validation", "-5"], ["identify", "--json", "/proc/no/such.json"],
    ["identify", "--json", "/"], ["gif", "--scenario", "statik"], ["gif", "--every", "-1"],
    ["gif", "--out", "/proc/x.gif"], ["observability", "--max-size", "2"],
    ["observability", "--restarts", "0"], ["observability", "--pool", "10"],
    ["observability", "--out", "/proc/x"], ["bench", "--repeats", "0"],
    ["bench", "--json", "/proc/x.json"], ["reproduce", "statik", "--out", "x"],
    ["reproduce", "static"], ["yaw-study", "--out", "/proc/x"], ["nonsense"],
    ["bench", "--only", "gpu"], ["falsify", "--population", "1"],
    ["falsify", "--policy", "nobody"], ["falsify", "--out", "/proc/x"],
    ["falsify", "--elite", "0"], ["falsify", "--policy", "model"],
])
def test_cli_user_errors_exit_2_with_a_usage_message(argv, capsys):
    from dbb_gym.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and "Traceback" not in err


def test_cli_help_shows_defaults():
    import argparse

    from dbb_gym.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert "(default: 7)" in sub.choices["identify"].format_help()


def test_rendering_follows_the_episode():
    """The blitted frames show what moves: consecutive frames differ, a reset redraws."""
    pytest.importorskip("matplotlib")
    env = gym.make(ENV_ID, scenario="random", render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(40):
        env.step(np.full(5, 0.5, np.float32))
    moved = env.render()
    assert first.shape == moved.shape == (560, 720, 3) and first.dtype == np.uint8
    assert np.abs(first.astype(int) - moved).sum() > 0
    env.reset(seed=1)  # another task: another target and view
    assert np.abs(env.render().astype(int) - moved).sum() > 0


def test_next_step_autoreset_gives_the_same_episodes():
    """NEXT_STEP (Gymnasium's default) replays SAME_STEP's episodes, shifted by the reset
    steps, and Gymnasium's NEXT_STEP-only wrappers take it."""
    from gymnasium.vector import AutoresetMode
    from gymnasium.wrappers.vector import NormalizeObservation

    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv

    kwargs = {"scenario": "random", "max_episode_steps": 7}
    same = CBFSafetyVectorFilter(DeformableTransportVectorEnv(2, **kwargs))
    nxt = CBFSafetyVectorFilter(DeformableTransportVectorEnv(
        2, autoreset_mode="NextStep", **kwargs))
    assert nxt.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    o_same, _ = same.reset(seed=3)
    o_next, _ = nxt.reset(seed=3)
    rng = np.random.default_rng(0)
    episodes_same, episodes_next = [[o_same]], [[o_next]]
    resetting = np.zeros(2, bool)
    for _ in range(20):
        a = rng.uniform(-1, 1, (2, 5)).astype(np.float32)
        o_same, r_same, t_same, u_same, i_same = same.step(a)
        done = t_same | u_same
        episodes_same[-1].append(i_same["final_obs"] if done.any() else o_same)
        if done.any():
            episodes_same.append([o_same])
        while True:  # the NEXT_STEP env: one step, plus a reset step after an ending one
            o_next, r_next, t_next, u_next, _ = nxt.step(a if not resetting.any() else a * 0)
            if resetting.any():
                assert (r_next[resetting] == 0).all() and not t_next[resetting].any()
                episodes_next.append([o_next])
                resetting[:] = False
                continue
            break
        episodes_next[-1].append(o_next)
        resetting = t_next | u_next
        np.testing.assert_array_equal(r_same, r_next)
    for a_ep, b_ep in zip(episodes_same, episodes_next, strict=True):
        np.testing.assert_array_equal(np.stack(a_ep), np.stack(b_ep))
    NormalizeObservation(DeformableTransportVectorEnv(2, autoreset_mode="NextStep"))
    with pytest.raises(ValueError, match="autoreset_mode"):
        DeformableTransportVectorEnv(2, autoreset_mode="sometimes")


@pytest.mark.parametrize("shield", [False, True])
def test_flat_info_has_the_same_numeric_keys_at_reset_and_step(shield):
    from gymnasium.utils.env_checker import check_env

    from dbb_gym import marl
    from dbb_gym.envs.flat_info import FlatInfo, ParallelFlatInfo

    env = gym.make(ENV_ID, scenario="random")
    env = FlatInfo(CBFSafetyFilter(env) if shield else env)
    _, info0 = env.reset(seed=0)
    *_, info1 = env.step(env.action_space.sample())
    assert set(info0) == set(info1) and ("cbf/status" in info1) == shield
    for info in (info0, info1):
        for key, value in info.items():
            assert np.issubdtype(np.asarray(value).dtype, np.number) or \
                np.asarray(value).dtype == bool, key
    check_env(env, skip_render_check=True)
    penv = ParallelFlatInfo(marl.parallel_env(flat_info=False, scenario="static", shield=shield))
    _, infos0 = penv.reset(seed=0)
    *_, infos1 = penv.step({a: np.zeros(2, np.float32) for a in penv.agents})
    agent = penv.possible_agents[0]
    assert set(infos0[agent]) == set(infos1[agent])
    assert np.asarray(infos1[agent]["applied_action"]).shape == (2,)


@pytest.mark.parametrize("grasp", [[0, 6, 70, 76.5], [0, 6, 70, True], [0, 6, 70, -1]])
def test_grasp_indices_must_be_integers(grasp):
    with pytest.raises(ValueError, match=r"grasp\[3\]"):
        gym.make(ENV_ID, scenario={"base": "static", "grasp": grasp})


@pytest.mark.slow
def test_soak_of_random_sheets_raises_nothing_and_stays_finite_and_safe():
    """≥ 200 shielded episodes (random material and grasp, both action modes, random and
    obstacle-seeking actions): no exception, no non-finite observation or reward, no
    collision, and the process's memory flat after the first episodes.

    Under the certificate and the default stream (5 % of traps at difficulty 0.8); and the
    stream without traps on the seed where, before the gatekeeper's backup let shrinking
    sides shrink, the certificate met a sheet whose sides it could not brake within its
    horizon and leaked 60 violation steps (grippers mode, the adversary; docs/design.md
    §15).
    """
    import resource

    from dbb_gym.engine.generator import RandomScenarioGenerator
    from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
    from dbb_gym.policies import ObstacleSeekingPolicy

    def rss_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20

    episodes, collisions, fallbacks, rss = 0, 0, 0, []
    for mode, policy, traps in (("dbb", "random", None), ("grippers", "seeking", None),
                                ("grippers", "seeking", 0.0)):
        venv = CBFSafetyVectorFilter(DeformableTransportVectorEnv(
            16, action_mode=mode, max_episode_steps=200, scenario=RandomScenarioGenerator(
                difficulty=0.8, random_material=True, random_grasp=True, traps=traps)))
        obs, _ = venv.reset(seed=7)
        rng = np.random.default_rng(7)
        seeker = ObstacleSeekingPolicy(venv, seed=7)
        for step in range(1400):
            action = seeker.predict(obs)[0] if policy == "seeking" else \
                rng.uniform(-1, 1, venv.action_space.shape).astype(np.float32)
            obs, reward, terminated, truncated, infos = venv.step(action)
            assert np.isfinite(obs).all() and np.isfinite(reward).all()
            collisions += int(np.sum(infos["cost"] > 0))
            fallbacks += int(np.sum(infos["cbf"]["status"] == "fallback"))
            episodes += int(np.sum(terminated | truncated))
            if step % 200 == 199:
                rss.append(rss_mb())
    print(f"soak: {episodes} episodes, {collisions} violation steps, {fallbacks} fallbacks, "
          f"RSS {rss[0]:.0f} -> {rss[-1]:.0f} MB")
    assert episodes >= 200 and collisions == 0
    assert rss[-1] - rss[1] < 150.0  # flat once the first sheets are cached


def test_a_target_the_shield_excludes_is_refused_by_the_shield():
    from dbb_gym import marl

    squeezed = {"base": "static", "target": {"position": [5.0, 5.0], "dims": [1.2, 3.0, 1.0]}}
    env = gym.make(ENV_ID, scenario=squeezed)  # fine unshielded
    with pytest.raises(ValueError, match="d_x in"):
        CBFSafetyFilter(env)
    with pytest.raises(ValueError, match="max_cycles"):
        marl.parallel_env(flat_info=False, max_cycles=-1)


_OBSTACLE = {"position": [0.0, 0.0, 1.0], "radius": 0.3, "safety_distance": 0.6}


@pytest.mark.parametrize("kwargs", [
    {"hold_time": -1}, {"reward_weights": {"progress": float("nan")}},
    {"success_tolerance": (-1, 1, 1)}, {"success_tolerance": (float("nan"), 1, 1)},
    {"success_tolerance": (1, 1)}, {"num_obstacles": -1}, {"terminate_on_collision": "no"},
    {"action_scale": 0}, {"action_scale": float("nan")}, {"action_scale": float("inf")},
    {"control_dt": float("nan")}, {"control_dt": "0.05"}, {"num_obstacles": 2.5},
    {"num_obstacles": True}, {"hold_time": "1"}, {"formation_gain": float("inf")},
    {"time_feature": 3}, {"action_mode": "gripper"}, {"scenario": "statik"},
    {"scenario": {"base": "static", "duration": "300"}},
    {"scenario": {"base": "static", "obstacles": [{**_OBSTACLE, "radius": "10"}]}},
    {"scenario": {"base": "static", "obstacles": [{**_OBSTACLE, "radius": True}]}},
    {"scenario": {"base": "static", "unknown_field": 1}}, {"observe_correction": 1},
])
def test_bad_environment_arguments_are_refused_at_construction(kwargs):
    with pytest.raises((ValueError, TypeError)):
        gym.make(ENV_ID, **kwargs)
