"""The CMDP step (Safety-Gymnasium's 6-tuple): its costs, and one training iteration."""

import gymnasium as gym
import numpy as np
import pytest

import dbb_gym
from dbb_gym.envs.flat_info import FlatInfo
from dbb_gym.envs.vector_env import DeformableTransportVectorEnv
from dbb_gym.safety import CBFSafetyFilter
from dbb_gym.wrappers import SafetyGymnasiumStep, SafetyGymnasiumVectorStep

ID = dbb_gym.ENV_ID


def _seeker(obs, layout):
    """Full acceleration towards the nearest obstacle (a policy that collects costs)."""
    heading = obs[layout.obstacle_slot(0, "position")][:2]
    return np.clip(np.r_[0, 0, 0, heading / max(np.linalg.norm(heading), 1e-9)], -1, 1)


@pytest.mark.parametrize("flat", [False, True])
def test_the_step_returns_the_cost_beside_the_reward(flat):
    env = gym.make(ID, scenario="dynamic", terminate_on_collision=False)
    layout = env.unwrapped.task.layout
    cmdp = SafetyGymnasiumStep(FlatInfo(env) if flat else env,
                               cost_terms=("collision", "inside_d"))
    obs, info = cmdp.reset(seed=0)
    total, seen = 0.0, 0
    for _ in range(400):
        out = cmdp.step(_seeker(obs, layout).astype(np.float32))
        assert len(out) == 6
        obs, reward, cost, terminated, truncated, info = out
        costs = info["costs"] if not flat else {t: info[f"costs/{t}"] for t in
                                                ("collision", "inside_d")}
        assert cost == float(costs["collision"]) + float(costs["inside_d"])
        assert isinstance(reward, float) and isinstance(terminated, bool)
        total += cost
        seen += cost > 0
        if terminated or truncated:
            break
    assert seen > 0  # the seeking policy reached D and the obstacle: the check is exercised


def test_cost_terms_are_checked():
    env = gym.make(ID, scenario="static")
    with pytest.raises(ValueError, match="cost_terms"):
        SafetyGymnasiumStep(env, cost_terms=("crash",))
    with pytest.raises(ValueError, match="cost_terms"):
        SafetyGymnasiumStep(env, cost_terms=())
    assert SafetyGymnasiumStep(env, "fold").cost_terms == ("fold",)


def test_the_vector_step_takes_an_ending_envs_cost_from_its_last_step():
    venv = SafetyGymnasiumVectorStep(DeformableTransportVectorEnv(
        2, scenario="static", max_episode_steps=3), cost_terms="inside_d")
    venv.reset(seed=0)
    for _ in range(3):
        obs, rewards, costs, terminated, truncated, infos = venv.step(
            np.zeros((2, 5), np.float32))
        assert costs.shape == (2,)
    assert truncated.all()
    np.testing.assert_array_equal(costs, infos["final_info"]["costs"]["inside_d"])


def test_one_lagrangian_iteration_trains_through_the_cmdp_step():
    """A CMDP learner's loop: rollout with (reward, cost), a multiplier step from the
    episode cost against the limit, one policy-gradient step on the Lagrangian."""
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    env = SafetyGymnasiumStep(CBFSafetyFilter(gym.make(ID, scenario="static")))
    dim, act = env.observation_space.shape[0], env.action_space.shape[0]
    policy = torch.nn.Sequential(torch.nn.Linear(dim, 32), torch.nn.Tanh(),
                                 torch.nn.Linear(32, act))
    log_std = torch.nn.Parameter(torch.zeros(act))
    optimiser = torch.optim.Adam([*policy.parameters(), log_std], lr=1e-2)
    multiplier, limit = 0.5, 0.0
    obs, _ = env.reset(seed=0)
    log_probs, rewards, costs = [], [], []
    for _ in range(64):
        dist = torch.distributions.Normal(policy(torch.as_tensor(obs)), log_std.exp())
        action = dist.sample()
        log_probs.append(dist.log_prob(action).sum())
        obs, reward, cost, terminated, truncated, _ = env.step(action.clamp(-1, 1).numpy())
        rewards.append(reward)
        costs.append(cost)
        if terminated or truncated:
            obs, _ = env.reset()
    returns = torch.as_tensor(np.cumsum(rewards[::-1])[::-1].copy(), dtype=torch.float32)
    cost_returns = torch.as_tensor(np.cumsum(costs[::-1])[::-1].copy(), dtype=torch.float32)
    advantage = (returns - returns.mean()) - multiplier * (cost_returns - cost_returns.mean())
    loss = -(torch.stack(log_probs) * advantage).mean()
    before = [p.detach().clone() for p in policy.parameters()]
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()
    multiplier = max(0.0, multiplier + 0.1 * (sum(costs) - limit))
    assert any(not torch.equal(b, p) for b, p in zip(before, policy.parameters(),
                                                     strict=True))
    assert sum(costs) == 0.0 and multiplier == 0.5  # shielded: no cost, the multiplier holds


def test_record_video_writes_an_episode(tmp_path):
    """Gymnasium's RecordVideo with the viz extra (MoviePy)."""
    pytest.importorskip("moviepy")
    pytest.importorskip("matplotlib")
    env = gym.wrappers.RecordVideo(
        gym.make(ID, scenario="static", render_mode="rgb_array", max_episode_steps=4),
        str(tmp_path), episode_trigger=lambda episode: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000
