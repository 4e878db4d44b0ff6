"""The team as one batched TorchRL env (``dbb_gym.envs.torchrl_team``), on any TorchRL.

Runs in the main venv (the ``torchrl`` extra) and in the BenchMARL venv (its older TorchRL).
"""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")
pytest.importorskip("stable_baselines3")
from torchrl.envs.utils import check_env_specs  # noqa: E402

from dbb_gym.envs.torchrl_team import INFO_KEYS, TeamTorchRLEnv  # noqa: E402

torch.set_num_threads(1)
pytestmark = pytest.mark.filterwarnings("ignore")


@pytest.mark.parametrize("shield", ["none", "centralised", "decentralised"])
def test_every_shield_passes_torchrls_spec_check(shield: str) -> None:
    env = TeamTorchRLEnv(2, seed=3, shield=shield, scenario="random", max_episode_steps=20)
    check_env_specs(env)
    rollout = env.rollout(50, break_when_any_done=False)  # 20-step episodes: resets inside
    assert rollout["next", "done"].sum() >= 4
    dim = env.slots.observation_space.shape[0]
    assert rollout["agents", "observation"].shape == (2, 50, 4, dim)


def test_a_task_that_ends_returns_its_last_observation_then_the_new_episodes() -> None:
    env = TeamTorchRLEnv(2, seed=0, scenario="static", max_episode_steps=3)
    start = env.reset()["agents", "observation"]  # the static scenario starts alike
    rollout = env.rollout(3, break_when_any_done=False, auto_reset=False,
                          tensordict=env.reset())
    last = rollout["next", "agents", "observation"][:, -1]
    assert rollout["next", "done"][:, -1].all()
    assert rollout["next", "truncated"][:, -1].all()
    assert not rollout["next", "terminated"][:, -1].any()
    assert not torch.allclose(last, start)  # the episode's end, for bootstrapping
    mask = torch.ones(2, 1, dtype=torch.bool)
    new = env.reset(rollout[:, -1]["next"].clone().set("_reset", mask))
    assert torch.equal(new["agents", "observation"], start)


def test_info_and_box_space_actions() -> None:
    env = TeamTorchRLEnv(3, seed=1, scenario="random", shield="centralised",
                         residual="fast", residual_space="box")
    assert env.full_action_spec["agents", "action"].shape == (3, 4, 5)
    check_env_specs(env)
    info = env.rollout(4)["next", "agents", "info"]
    assert sorted(info.keys()) == sorted(INFO_KEYS)
    assert (info["intervened"] >= 0).all() and (info["cost"] == 0).all()
    # every gripper of a task reports its task's values
    first = info["min_clearance"][..., :1, :]
    assert torch.equal(info["min_clearance"], first.expand(-1, -1, 4, -1))


def test_bad_arguments_name_the_field() -> None:
    with pytest.raises(ValueError, match="shield"):
        TeamTorchRLEnv(1, shield="yes", scenario="static")
    with pytest.raises(ValueError, match="num_tasks"):
        TeamTorchRLEnv(0, scenario="static")


def test_reset_mask_resets_only_the_tasks_it_names() -> None:
    env = TeamTorchRLEnv(2, seed=0, scenario="random", residual="fast")
    td = env.reset()
    for _ in range(5):
        td = env.step(td.set(("agents", "action"), torch.zeros(2, 4, 2)))["next"]
    moved = td["agents", "observation"].clone()
    fresh = env.reset(td.clone().set("_reset", torch.tensor([[True], [False]])))
    assert torch.equal(fresh["agents", "observation"][1], moved[1])
    assert not torch.equal(fresh["agents", "observation"][0], moved[0])


def test_seeded_envs_step_alike() -> None:
    a, b = (TeamTorchRLEnv(2, seed=7, scenario="random", shield="centralised") for _ in "ab")
    torch.manual_seed(0)
    ra = a.rollout(8)
    torch.manual_seed(0)
    rb = b.rollout(8)
    assert torch.equal(ra["next", "agents", "observation"], rb["next", "agents", "observation"])


def test_the_env_pickles_with_its_residual_and_shield() -> None:
    import pickle

    env = TeamTorchRLEnv(2, seed=4, scenario="random", shield="centralised", residual="fast")
    env.reset()
    copy = pickle.loads(pickle.dumps(env))
    action = torch.full((2, 4, 2), 0.2)
    a = env.step(env.reset().set(("agents", "action"), action))
    b = copy.step(copy.reset().set(("agents", "action"), action))
    assert torch.equal(a["next", "agents", "observation"], b["next", "agents", "observation"])


@pytest.mark.parametrize("shield", ["none", "centralised"])
def test_the_team_env_is_the_pettingzoo_envs_agents_batched(shield: str) -> None:
    """Same agents, observations, rewards and shield as ``dbb_gym.parallel_env``."""
    import numpy as np

    from dbb_gym import marl

    penv = marl.parallel_env(scenario="static", agent_id=True, shield=shield != "none")
    team = TeamTorchRLEnv(1, seed=0, scenario="static", shield=shield)
    obs, _ = penv.reset(seed=0)
    td = team.reset()
    rng = np.random.default_rng(0)
    for _ in range(5):
        expected = np.stack([obs[a] for a in penv.possible_agents])
        np.testing.assert_allclose(td["agents", "observation"][0].numpy(), expected, atol=1e-6)
        actions = rng.uniform(-1, 1, (4, 2)).astype(np.float32)
        obs, rewards, *_ = penv.step(dict(zip(penv.possible_agents, actions, strict=True)))
        td = team.step(td.set(("agents", "action"), torch.as_tensor(actions)[None]))["next"]
        np.testing.assert_allclose(td["agents", "reward"][0, :, 0].numpy(),
                                   [rewards[a] for a in penv.possible_agents], atol=1e-6)  # float32
