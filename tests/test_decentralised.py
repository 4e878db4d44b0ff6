"""The per-gripper shield (issue 17): the shares add up to the centralised rows on the model."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbb_gym import marl
from dbb_gym.cbf.decentralised import GripperRows, gripper_qp, joint_rows, split_rows
from dbb_gym.safety import DecentralisedCBFSafetyFilter


def _random_map(rng, n):
    G = rng.normal(size=(2 * n, 5))
    f = rng.normal(scale=0.1, size=2 * n)
    return G, f


@given(seed=st.integers(0, 10_000), n=st.integers(3, 5), rows=st.integers(1, 12),
       margin=st.floats(0.0, 0.1))
@settings(max_examples=80, deadline=None)
def test_kept_shares_keep_every_joint_row(seed, n, rows, margin):
    """Every gripper inside its shares => the joint u = G^+ (a - f) keeps w u <= b."""
    rng = np.random.default_rng(seed)
    G, f = _random_map(rng, n)
    w = rng.normal(size=(rows, 5))
    b = rng.normal(scale=0.5, size=rows) + 0.5
    shares = split_rows(w, b, G, f, margin)
    nominal = rng.normal(scale=2.0, size=(n, 2))
    a = np.zeros(2 * n)
    relaxed = False
    for i, share in enumerate(shares):
        a[2 * i:2 * i + 2], r = gripper_qp(share, nominal[i], bound=1e3)
        relaxed |= r
    u = np.linalg.pinv(G) @ (a - f)
    W = w @ np.linalg.pinv(G)
    if not relaxed:
        assert np.all(w @ u <= b - margin * np.linalg.norm(W, axis=1) + 1e-7)
    # the shares sum to the joint rows
    total = sum(share.b for share in shares)
    nonzero = np.linalg.norm(W, axis=1) > 1e-12
    assert np.allclose(total[nonzero], (b + W @ f - margin * np.linalg.norm(W, axis=1))[nonzero])


def _joint_qp(W, room, p, bound):
    """The joint QP min |a - p|^2, W a <= room, |a| <= bound, by OSQP (the reference)."""
    import osqp
    import scipy.sparse as sp

    n = p.size
    solver = osqp.OSQP()
    A = sp.csc_matrix(np.vstack([W, np.eye(n)]))
    solver.setup(P=sp.csc_matrix(2.0 * np.eye(n)), q=-2.0 * p, A=A,
                 l=np.r_[np.full(len(room), -np.inf), np.full(n, -bound)],
                 u=np.r_[room, np.full(n, bound)], verbose=False, eps_abs=1e-10,
                 eps_rel=1e-10, polishing=True, max_iter=20000)
    result = solver.solve(raise_error=False)
    return result.x if result.info.status == "solved" else None


@given(seed=st.integers(0, 10_000), n=st.integers(3, 5), rows=st.integers(1, 12))
@settings(max_examples=60, deadline=None)
def test_agreed_shares_give_each_gripper_its_part_of_the_joint_qp(seed, n, rows):
    """Shares around the joint QP's answer: the grippers' own QPs return their parts of it."""
    rng = np.random.default_rng(seed)
    G, f = _random_map(rng, n)
    w = rng.normal(size=(rows, 5))
    b = rng.normal(scale=0.5, size=rows) + 0.3
    proposal = rng.normal(scale=1.0, size=2 * n)
    bound = 3.0
    pinv = np.linalg.pinv(G)
    W, room = w @ pinv, b + w @ pinv @ f
    joint = _joint_qp(W, room, proposal, bound)
    if joint is None:
        return  # no joint input keeps the rows
    shares = split_rows(w, b, G, f, around=joint)
    assert np.allclose(sum(share.b for share in shares), room)  # they sum to the room
    for target in (joint, proposal):  # from the agreed input, or from their own proposal
        a = np.concatenate([gripper_qp(share, target[2 * i:2 * i + 2], bound)[0]
                            for i, share in enumerate(shares)])
        assert np.all(W @ a <= room + 1e-6)
        assert np.allclose(a, joint, atol=1e-4)


def test_a_proposal_that_keeps_every_row_passes_unchanged():
    rng = np.random.default_rng(3)
    n = 4
    G, f = _random_map(rng, n)
    w = rng.normal(size=(6, 5))
    proposal = rng.normal(scale=0.2, size=2 * n)
    b = w @ np.linalg.pinv(G) @ (proposal - f) + 0.1  # 0.1 of room in every row
    for share, i in zip(split_rows(w, b, G, f, around=proposal), range(n), strict=True):
        a_i, relaxed = gripper_qp(share, proposal[2 * i:2 * i + 2], 2.0)
        assert not relaxed and np.allclose(a_i, proposal[2 * i:2 * i + 2])


def test_a_rows_room_goes_to_the_grippers_that_keep_it():
    """A gripper that does not sense an obstacle keeps none of its rows' room."""
    rng = np.random.default_rng(5)
    n = 3
    G, f = _random_map(rng, n)
    w = rng.normal(size=(2, 5))
    proposal = rng.normal(size=2 * n)
    b = w @ np.linalg.pinv(G) @ (proposal - f) + np.array([0.3, 0.5])  # room to spare
    owners = np.array([[True, True, False], [True, True, True]])
    W, room = joint_rows(w, b, G, f)
    shares = split_rows(w, b, G, f, around=proposal, owners=owners)
    blocks = W.reshape(2, n, 2)
    # the non-owner's bound is its term at the joint input: its share of the room is zero
    assert shares[2].b[0] == pytest.approx(blocks[0, 2] @ proposal[4:6])
    assert sum(s.b for s in shares) == pytest.approx(room)


@pytest.mark.parametrize("task, actions", [("static", "nominal"), ("dynamic", "nominal"),
                                           ("random-4", "random")])
def test_with_shared_detections_the_grippers_apply_the_centralised_shields_input(task,
                                                                                 actions):
    """Agreed shares + broadcast detections = the centralised shield, step by step,
    relaxed steps included (random actions)."""
    from dbb_gym.evaluation import evaluation_scenarios
    from dbb_gym.policies import DecentralisedNominalPolicy
    from dbb_gym.safety import ParallelCBFSafetyFilter

    scenario = task if task != "random-4" else dict(
        evaluation_scenarios(5, 1234, presets=False))[task]
    central = ParallelCBFSafetyFilter(marl.parallel_env(flat_info=False, scenario=scenario))
    local = DecentralisedCBFSafetyFilter(marl.parallel_env(flat_info=False, scenario=scenario),
                                         sensing="shared")
    obs_c, _ = central.reset(seed=3)
    obs_l, _ = local.reset(seed=3)
    policy = DecentralisedNominalPolicy(central)
    rng = np.random.default_rng(0)
    statuses = {"optimal": 0, "relaxed": 0, "fallback": 0}
    active = 0
    for _ in range(400):
        if actions == "random":
            joint = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in central.agents}
        else:
            joint = {a: policy.predict(obs_c[a])[0] for a in central.agents}
        obs_c, _, _, _, info_c = central.step(joint)
        obs_l, _, _, _, info_l = local.step(joint)
        first = central.possible_agents[0]
        statuses[info_c[first]["cbf"]["status"]] += 1
        assert info_l[first]["cbf"]["status"] == info_c[first]["cbf"]["status"]
        active += info_c[first]["cbf"]["active"] > 0
        for a in central.agents:
            np.testing.assert_allclose(obs_l[a], obs_c[a], atol=1e-5)
    assert active > 0  # rows were at work
    if actions == "random":
        assert statuses["relaxed"] > 0  # and relaxed steps were among them


def test_a_row_the_joint_input_breaks_is_shared_at_its_terms():
    """The box's QP relaxed a row: no gripper is asked to tighten it alone."""
    rng = np.random.default_rng(8)
    n = 4
    G, f = _random_map(rng, n)
    w = rng.normal(size=(3, 5))
    joint = rng.normal(size=2 * n)
    b = w @ np.linalg.pinv(G) @ (joint - f) + np.array([0.2, -0.4, 0.0])  # row 1 broken
    W, room = joint_rows(w, b, G, f)
    shares = split_rows(w, b, G, f, around=joint)
    blocks = W.reshape(3, n, 2)
    for i, share in enumerate(shares):
        assert share.b[1] == pytest.approx(blocks[1, i] @ joint[2 * i:2 * i + 2])
        a_i, relaxed = gripper_qp(share, joint[2 * i:2 * i + 2], 10.0)
        assert not relaxed and np.allclose(a_i, joint[2 * i:2 * i + 2])
    assert sum(s.b for s in shares)[0] == pytest.approx(room[0])


def test_share_rules_are_checked():
    from dbb_gym.safety import DecentralisedCBFSafetyFilter as Filter

    with pytest.raises(ValueError, match="shares"):
        Filter(marl.parallel_env(flat_info=False, scenario="static"), shares="equal")
    with pytest.raises(ValueError, match="sensing"):
        Filter(marl.parallel_env(flat_info=False, scenario="static"), sensing="telepathy")


def test_the_gripper_qp_projects_and_relaxes():
    rows = GripperRows(np.array([[1.0, 0.0]]), np.array([0.5]))
    a, relaxed = gripper_qp(rows, np.array([2.0, 1.0]), bound=3.0)
    assert np.allclose(a, [0.5, 1.0]) and not relaxed
    a, _ = gripper_qp(rows, np.array([0.1, 0.2]), bound=3.0)
    assert np.allclose(a, [0.1, 0.2])  # already safe: unchanged
    impossible = GripperRows(np.array([[1.0, 0.0]]), np.array([-5.0]))
    a, relaxed = gripper_qp(impossible, np.zeros(2), bound=1.0)
    assert relaxed and np.all(np.abs(a) <= 1.0 + 1e-9) and a[0] == pytest.approx(-1.0)


def _gripper_qp_oracle(rows, nominal, bound):
    """The gripper QP as numpy calls of the dense solver (its first, Python form)."""
    from dbb_gym.cbf.decentralised import SLACK_WEIGHT
    from dbb_gym.cbf.dense_qp import solve
    A = np.vstack([rows.A, np.eye(2)])
    lo = np.r_[np.full(rows.A.shape[0], -np.inf), -bound, -bound]
    hi = np.r_[rows.b, bound, bound]
    a = solve(np.ones(2), -nominal, A, lo, hi)
    if a is not None:
        return a, False
    stages = [np.ones(rows.A.shape[0], bool)]
    if rows.soft is not None and rows.soft.any() and not rows.soft.all():
        stages.insert(0, rows.soft)
    for relax in stages:
        k = rows.A.shape[0]
        A_s = np.zeros((k + 3, 3))
        A_s[:k, :2], A_s[:k, 2] = rows.A, -relax.astype(np.float64)
        A_s[k:k + 2, :2] = np.eye(2)
        A_s[k + 2, 2] = 1.0
        x = solve(np.array([1.0, 1.0, SLACK_WEIGHT]), np.r_[-nominal, 0.0], A_s,
                  np.r_[np.full(k, -np.inf), -bound, -bound, 0.0],
                  np.r_[rows.b, bound, bound, np.inf])
        if x is not None:
            return x[:2], True
    return np.clip(nominal, -bound, bound), True


@given(seed=st.integers(0, 10_000), rows=st.integers(0, 10), soft=st.sampled_from(
    ["none", "some", "all"]), tight=st.floats(-3.0, 1.0))
@settings(max_examples=200, deadline=None)
def test_the_compiled_gripper_qp_equals_its_numpy_form(seed, rows, soft, tight):
    """Same solver calls, same answers, bit for bit: feasible, soft-relaxed, all-relaxed."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(rows, 2))
    b = rng.normal(size=rows) + tight  # tight < 0: often infeasible within the bound
    mask = {"none": None, "some": rng.random(rows) < 0.5, "all": np.ones(rows, bool)}[soft]
    share = GripperRows(A, b, mask)
    nominal = rng.normal(scale=2.0, size=2)
    a, relaxed = gripper_qp(share, nominal, 1.5)
    a_ref, relaxed_ref = _gripper_qp_oracle(share, nominal, 1.5)
    assert relaxed == relaxed_ref
    np.testing.assert_array_equal(a, a_ref)


@pytest.mark.parametrize("grasp", ["three-short", "corners", "five"])
def test_the_decentralised_shield_steps_the_pettingzoo_env(grasp):
    from dbb_gym.scenarios import preset

    sc = preset("static").replace(grasp=grasp)
    env = DecentralisedCBFSafetyFilter(marl.parallel_env(flat_info=False, scenario=sc))
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
        obs, _, _, _, infos = env.step(actions)
    info = infos[env.possible_agents[0]]
    assert info["cbf"]["status"] in ("optimal", "relaxed")
    assert set(obs) == set(env.possible_agents)


def test_the_decentralised_shield_needs_gripper_actions():
    import gymnasium as gym

    import dbb_gym
    from dbb_gym.engine.shield import DecentralisedShield

    env = gym.make(dbb_gym.ENV_ID, scenario="static")
    with pytest.raises(ValueError, match="grippers"):
        DecentralisedShield(env.unwrapped.task)


def test_the_shared_parameter_vec_env_takes_the_decentralised_shield():
    from dbb_gym.engine.shield import DecentralisedShield
    from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

    venv = SharedParameterVecEnv(2, seed=0, shield=True, shield_mode="decentralised",
                                 scenario="random")
    assert isinstance(venv.shield, DecentralisedShield)
    venv.reset()
    _, _, _, infos = venv.step(np.zeros((venv.num_envs, 2), np.float32))
    assert infos[0]["cbf"]["status"] in ("optimal", "relaxed")
    with pytest.raises(ValueError, match="shield_mode"):
        SharedParameterVecEnv(2, shield=True, shield_mode="local", scenario="random")
    with pytest.raises(ValueError, match="shares"):
        SharedParameterVecEnv(2, shield=True, shield_mode="decentralised", shares="even",
                              scenario="random")
    with pytest.raises(ValueError, match="decentralised"):
        SharedParameterVecEnv(2, shield=True, sensing="shared", scenario="random")
    venv = SharedParameterVecEnv(1, seed=0, shield=True, shield_mode="decentralised",
                                 shares="fixed", sensing="shared", scenario="random")
    assert (venv.shield.shares, venv.shield.sensing) == ("fixed", "shared")


def test_each_slot_reports_the_shield_s_change_to_its_gripper():
    from dbb_gym.envs.shared_vec_env import SharedParameterVecEnv

    venv = SharedParameterVecEnv(2, seed=1, shield=True, scenario="random")
    venv.reset()
    rng = np.random.default_rng(0)
    changed = 0
    for _ in range(30):
        actions = rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32)
        _, _, dones, infos = venv.step(actions)
        for k, info in enumerate(infos):
            assert info["shield_correction"].shape == (2,)
            if not dones[k]:  # the applied action minus the slot's own proposal
                np.testing.assert_allclose(info["shield_correction"],
                                           info["applied_action"] - actions[k], atol=1e-6)
            changed += bool(np.any(info["shield_correction"] != 0.0))
    assert changed > 0
    plain = SharedParameterVecEnv(1, seed=1, scenario="random")
    plain.reset()
    _, _, _, infos = plain.step(np.zeros((plain.num_envs, 2), np.float32))
    assert all(np.all(info["shield_correction"] == 0.0) for info in infos)


def test_the_study_command_writes_its_table(tmp_path, monkeypatch):
    import json

    import dbb_gym.analysis.decentralised as study
    from dbb_gym.cli import main

    monkeypatch.setattr(study, "GRASPS", {"corners": 4})
    short = study.evaluation_scenarios

    def tasks(n, seed, presets, team_sizes):
        return [(name, sc.replace(duration=3.0))
                for name, sc in short(n, seed, presets=presets, team_sizes=team_sizes)]

    monkeypatch.setattr(study, "evaluation_scenarios", tasks)
    main(["decentralised", "--out", str(tmp_path), "--num-random", "1", "--quiet"])
    record = json.loads((tmp_path / "decentralised.json").read_text())
    assert {row["shield"] for row in record["table"]} == {"centralised", "decentralised",
                                                          "decentralised (fixed)",
                                                          "decentralised (shared)"}
    assert (tmp_path / "decentralised.md").read_text().startswith("Held-out")


def test_policy_specs_name_the_shield_options_and_refuse_impossible_ones():
    from dbb_gym.evaluation import PolicySpec

    assert PolicySpec("decentralised-nominal", True, shield_mode="decentralised").name \
        == "decentralised-nominal+dshield"
    assert PolicySpec("fast-nominal", True, model="online").name == "fast-nominal+shield+online"
    assert PolicySpec("decentralised-nominal", True, shield_mode="decentralised",
                      shares="fixed", sensing="shared").name \
        == "decentralised-nominal+dshield(fixed,shared)"
    for bad in (dict(kind="nominal", shield=True, shield_mode="decentralised"),
                dict(kind="decentralised-nominal", shield=False, shield_mode="decentralised"),
                dict(kind="nominal", shield=False, model="online"),
                dict(kind="nominal", shield=True, model="learned"),
                dict(kind="decentralised-nominal", shield=True, shares="fixed"),
                dict(kind="decentralised-nominal", shield=True, shield_mode="decentralised",
                     sensing="radio")):
        with pytest.raises(ValueError):
            PolicySpec(**bad)


def test_the_bench_measures_the_shield_options():
    from dbb_gym.bench import shield_option_rates

    rows = shield_option_rates(steps=3, repeats=1)
    assert len(rows) == 6 and all(row["env_steps_per_s"] > 0 for row in rows)
    assert any("per-gripper" in row["benchmark"] for row in rows)


def test_the_decentralised_shield_pickles_with_its_options():
    import pickle

    env = DecentralisedCBFSafetyFilter(marl.parallel_env(flat_info=False,
                                                         scenario="static"), shares="fixed",
                                       sensing="shared")
    env.reset(seed=0)
    copy = pickle.loads(pickle.dumps(env))
    assert (copy.shield.shares, copy.shield.sensing) == ("fixed", "shared")
    actions = {a: np.zeros(2, np.float32) for a in env.agents}
    obs, *_ = env.step(actions)
    obs_copy, *_ = copy.step(actions)
    for a in env.agents:
        np.testing.assert_array_equal(obs[a], obs_copy[a])
