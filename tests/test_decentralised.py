"""The per-gripper shield (issue 17): the shares add up to the centralised rows on the model."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbb_gym import marl
from dbb_gym.safety import DecentralisedCBFSafetyFilter
from dbb_gym.safety.decentralised import GripperRows, gripper_qp, split_rows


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


def test_the_gripper_qp_projects_and_relaxes():
    rows = GripperRows(np.array([[1.0, 0.0]]), np.array([0.5]))
    a, relaxed = gripper_qp(rows, np.array([2.0, 1.0]), bound=3.0)
    assert np.allclose(a, [0.5, 1.0]) and not relaxed
    a, _ = gripper_qp(rows, np.array([0.1, 0.2]), bound=3.0)
    assert np.allclose(a, [0.1, 0.2])  # already safe: unchanged
    impossible = GripperRows(np.array([[1.0, 0.0]]), np.array([-5.0]))
    a, relaxed = gripper_qp(impossible, np.zeros(2), bound=1.0)
    assert relaxed and np.all(np.abs(a) <= 1.0 + 1e-9) and a[0] == pytest.approx(-1.0)


@pytest.mark.parametrize("grasp", ["three", "corners", "five"])
def test_the_decentralised_shield_steps_the_pettingzoo_env(grasp):
    from dbb_gym.scenarios import preset

    sc = preset("static").replace(grasp=grasp)
    env = DecentralisedCBFSafetyFilter(marl.parallel_env(scenario=sc))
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


def test_the_study_command_writes_its_table(tmp_path, monkeypatch):
    import json

    import dbb_gym.analysis.decentralised as study
    from dbb_gym.cli import main

    monkeypatch.setattr(study, "GRASPS", {"corners": 4})
    short = study.evaluation_scenarios

    def tasks(n, seed, presets):
        return [(name, sc.replace(duration=3.0)) for name, sc in short(n, seed, presets=presets)]

    monkeypatch.setattr(study, "evaluation_scenarios", tasks)
    main(["decentralised", "--out", str(tmp_path), "--num-random", "1", "--quiet"])
    record = json.loads((tmp_path / "decentralised.json").read_text())
    assert {row["shield"] for row in record["table"]} == {"centralised", "decentralised"}
    assert (tmp_path / "decentralised.md").read_text().startswith("Held-out")


def test_policy_specs_name_the_shield_options_and_refuse_impossible_ones():
    from dbb_gym.evaluation import PolicySpec

    assert PolicySpec("decentralised-nominal", True, shield_mode="decentralised").name \
        == "decentralised-nominal+dshield"
    assert PolicySpec("fast-nominal", True, model="online").name == "fast-nominal+shield+online"
    for bad in (dict(kind="nominal", shield=True, shield_mode="decentralised"),
                dict(kind="decentralised-nominal", shield=False, shield_mode="decentralised"),
                dict(kind="nominal", shield=False, model="online"),
                dict(kind="nominal", shield=True, model="learned")):
        with pytest.raises(ValueError):
            PolicySpec(**bad)
