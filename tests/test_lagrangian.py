"""PPO-Lagrangian (dbb_gym.lagrangian) and the constrained-RL comparison's table."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

pytest.importorskip("stable_baselines3")
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.buffers import RolloutBuffer  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402

from dbb_gym.lagrangian import PPOLagrangian, gae, multiplier_step  # noqa: E402

torch.set_num_threads(1)


class CostlyBandit(gym.Env):
    """One continuous action: reward = a, cost = 1 when a > 0; 8-step episodes.

    The observation is the step count (scaled) and a random number, so a test can tell
    which observation a recorded cost followed.
    """

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def _obs(self):
        self.last = np.array([self.t / 8.0, self.np_random.uniform(-1, 1)], np.float32)
        return self.last

    def step(self, action):
        a = float(np.clip(action[0], -1.0, 1.0))
        # the cost names the observation it followed: its second entry
        cost = float(a > 0.0)
        info = {"cost": cost, "costs": {"collision": cost, "inside_d": 0.5,
                                        "overstretch": 0.0, "fold": 0.0},
                "seen": float(self.last[1])}
        self.t += 1
        return self._obs(), a, False, self.t >= 8, info


def make(n_envs=2, seed=0):
    return make_vec_env(CostlyBandit, n_envs=n_envs, seed=seed)


def test_multiplier_step_worked_values():
    assert multiplier_step(0.0, 10.0, 0.0, 0.1) == pytest.approx(1.0)
    assert multiplier_step(1.0, 30.0, 25.0, 0.1) == pytest.approx(1.5)
    assert multiplier_step(0.5, 0.0, 25.0, 0.1) == 0.0  # projected onto lambda >= 0
    assert multiplier_step(2.0, 20.0, 25.0, 0.1) == pytest.approx(1.5)


def test_gae_matches_stable_baselines3():
    rng = np.random.default_rng(3)
    steps, envs = 17, 3
    rewards, values = rng.normal(size=(2, steps, envs))
    starts = (rng.random((steps, envs)) < 0.2).astype(np.float32)
    last, dones = rng.normal(size=envs), rng.random(envs) < 0.5
    buffer = RolloutBuffer(steps, spaces.Box(-1, 1, (1,)), spaces.Box(-1, 1, (1,)),
                           gamma=0.97, gae_lambda=0.9, n_envs=envs)
    for t in range(steps):
        buffer.add(np.zeros((envs, 1)), np.zeros((envs, 1)), rewards[t], starts[t],
                   torch.as_tensor(values[t]), torch.zeros(envs))
    buffer.compute_returns_and_advantage(torch.as_tensor(last), dones)
    adv, ret = gae(rewards, values, starts, last, dones.astype(float), 0.97, 0.9)
    np.testing.assert_allclose(adv, buffer.advantages, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, buffer.returns, rtol=1e-5, atol=1e-5)


def test_costs_are_recorded_against_the_observation_they_followed():
    model = PPOLagrangian("MlpPolicy", make(), n_steps=16, batch_size=16, seed=1)
    seen = []
    original = model._update_info_buffer

    def spy(infos, dones=None):
        seen.append([info["seen"] for info in infos])
        original(infos, dones)

    model._update_info_buffer = spy
    rollout(model)
    buffer = model.rollout_buffer
    # the observation each recorded step started from is the rollout buffer's
    np.testing.assert_allclose(buffer.observations[:, :, 1], np.array(seen), atol=1e-6)
    # and its cost is that of the buffer's action (a > 0), except where an episode was
    # cut by its time limit, which adds the discounted cost value of the last observation
    ended = np.zeros_like(model._costs, bool)
    ended[:-1] = buffer.episode_starts[1:] > 0
    ended[-1] = model._last_episode_starts
    expected = (buffer.actions[:, :, 0] > 0).astype(float)
    np.testing.assert_array_equal(model._costs[~ended], expected[~ended])
    assert ended.any() and not np.allclose(model._costs[ended], expected[ended])


def rollout(model):
    """One rollout of ``model.n_steps``, as ``learn`` collects it."""
    model._setup_learn(model.n_steps)
    model.collect_rollouts(model.env, _NoCallback(model), model.rollout_buffer, model.n_steps)


class _NoCallback:
    """The callback interface collect_rollouts calls, doing nothing."""

    def __init__(self, model):
        self.model = model

    def on_rollout_start(self):
        pass

    def update_locals(self, _):
        pass

    def on_step(self):
        return True

    def on_rollout_end(self):
        pass


def test_the_policy_step_uses_the_combined_advantage(monkeypatch):
    model = PPOLagrangian("MlpPolicy", make(), n_steps=16, batch_size=16, seed=2,
                          multiplier_init=3.0, multiplier_lr=1e-9)
    rollout(model)
    reward_adv = model.rollout_buffer.advantages.copy()
    cost_adv = model._cost_advantages.copy()
    got = {}
    monkeypatch.setattr(PPO, "train", lambda self: got.setdefault(
        "adv", self.rollout_buffer.advantages.copy()))
    model.train()
    lam = model.multiplier
    std = lambda x: (x - x.mean()) / (x.std() + 1e-8)  # noqa: E731
    np.testing.assert_allclose(got["adv"], (std(reward_adv) - lam * std(cost_adv))
                               / (1 + lam), rtol=1e-5, atol=1e-6)


def test_the_multiplier_follows_the_measured_episode_cost():
    # every episode ends with cost 8 * P(a > 0); above a limit of 0 the multiplier rises
    model = PPOLagrangian("MlpPolicy", make(), n_steps=32, batch_size=32, n_epochs=2,
                          seed=0, cost_limit=0.0, multiplier_lr=0.1)
    model.learn(256)
    assert model.multiplier > 0.0
    relaxed = PPOLagrangian("MlpPolicy", make(), n_steps=32, batch_size=32, n_epochs=2,
                            seed=0, cost_limit=100.0, multiplier_init=1.0, multiplier_lr=0.1)
    relaxed.learn(256)
    assert relaxed.multiplier == 0.0  # far below the limit: projected to zero


def test_named_cost_terms_are_summed():
    model = PPOLagrangian("MlpPolicy", make(), n_steps=16, batch_size=16,
                          cost_terms=("collision", "inside_d"))
    info = {"cost": 1.0, "costs": {"collision": 1.0, "inside_d": 0.5}}
    assert model.step_cost(info) == 1.5
    assert PPOLagrangian("MlpPolicy", make(), n_steps=16).step_cost(info) == 1.0


def test_lagrangian_learns_to_keep_the_cost_down():
    """The bandit pays reward a and cost 1 for a > 0: unconstrained PPO pushes a up,
    PPO-Lagrangian with limit 0 pulls it below 0 (over three seeds, with a margin)."""
    def mean_action(model):
        obs = np.array([[t / 8.0, 0.0] for t in range(8)], np.float32)
        return float(model.predict(obs, deterministic=True)[0].mean())

    kwargs = {"n_steps": 64, "batch_size": 64, "n_epochs": 4, "learning_rate": 3e-3}
    for seed in range(3):
        free = PPO("MlpPolicy", make(4, seed), seed=seed, **kwargs).learn(3072)
        lag = PPOLagrangian("MlpPolicy", make(4, seed), seed=seed, multiplier_lr=0.5,
                            **kwargs).learn(3072)
        assert mean_action(free) > 0.3, seed
        assert mean_action(lag) < 0.0, seed


def test_save_and_load_keep_the_cost_critic_and_the_multiplier(tmp_path):
    model = PPOLagrangian("MlpPolicy", make(), n_steps=16, batch_size=16, seed=0,
                          cost_limit=2.0, multiplier_init=0.7)
    model.save(tmp_path / "m")
    loaded = PPOLagrangian.load(tmp_path / "m", device="cpu")
    assert loaded.multiplier == 0.7 and loaded.cost_limit == 2.0
    for a, b in zip(model.cost_critic.parameters(), loaded.cost_critic.parameters(),
                    strict=True):
        torch.testing.assert_close(a, b)
    obs = np.zeros((1, 2), np.float32)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0],
                               model.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("kwargs, message", [
    ({"cost_limit": -1.0}, "cost_limit"),
    ({"multiplier_init": -0.1}, "multiplier_init"),
    ({"multiplier_lr": 0.0}, "multiplier_lr"),
    ({"cost_terms": ("bogus",)}, "cost_terms"),
    ({"cost_gamma": 1.5}, "cost_gamma"),
])
def test_bad_options_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PPOLagrangian("MlpPolicy", make(), n_steps=16, **kwargs)


def test_a_non_box_observation_is_refused():
    class Discrete(gym.ObservationWrapper):
        observation_space = spaces.Discrete(3)

        def observation(self, obs):
            return 0

    env = make_vec_env(lambda: Discrete(gym.make("CartPole-v1")), n_envs=1)
    with pytest.raises(TypeError, match="observation_space"):
        PPOLagrangian("MlpPolicy", env, n_steps=16)


def test_the_comparison_table_pools_seeds(tmp_path):
    from dbb_gym.analysis.constrained import comparison, to_markdown

    runs = {}
    for method, costs in (("shield-trained", (0, 0)), ("unconstrained", (40, 10))):
        runs[method] = []
        for seed, cost in enumerate(costs):
            run = tmp_path / f"DeformableTransport-v0__x_ppo_dbb__{seed}__1"
            run = tmp_path / method / run.name
            run.mkdir(parents=True)
            (run / "summary.json").write_text(json.dumps({
                "safety_violations": cost, "episodes": 10, "violating_episodes": cost // 10,
                "wall_time_s": 100.0 + seed}))
            runs[method].append(run)
    rows = [{"policy": m, "scenario": f"random-{k}", "episodes": 1,
             "success_rate": float(ok), "safe_success_rate": float(ok and m != "unconstrained"),
             "collision_rate": float(m == "unconstrained"), "worst_clearance": 0.1,
             "error_center": 0.02 * k, "error_yaw": 0.0, "interventions_per_step": 0.1,
             "success_at_horizon": float(ok)}
            for m in runs for k, ok in enumerate((1, 1, 0, 1))]
    table = {row["method"]: row for row in comparison(runs, rows)}
    assert table["unconstrained"]["violation_steps"] == [25.0, 10.0, 40.0]
    assert table["unconstrained"]["violating_episodes"] == [5, 20]
    assert table["shield-trained"]["success"][0] == 0.75
    assert table["shield-trained"]["safe_success"][0] == 0.75
    assert table["unconstrained"]["safe_success"][0] == 0.0
    assert table["unconstrained"]["collisions"] == 1.0
    assert table["shield-trained"]["wall_time"] == 100.5
    text = to_markdown(list(table.values()))
    assert "| unconstrained | 2 | 25 [10, 40] | 5 of 20 | 0.750 [" in text


def test_the_learning_curves_figure_is_written(tmp_path):
    from dbb_gym.analysis.constrained import plot_curves, scalars

    runs = {}
    for name, cls in (("lagrangian", PPOLagrangian), ("ppo", PPO)):
        run = tmp_path / name
        cls("MlpPolicy", make(), n_steps=16, batch_size=16, seed=0,
            tensorboard_log=str(run / "tb")).learn(96, tb_log_name="run")
        runs[name] = [run]
    steps, values = scalars(runs["lagrangian"][0], "lagrangian/multiplier")
    assert len(steps) >= 2 and np.all(values >= 0.0)
    assert len(scalars(runs["ppo"][0], "lagrangian/multiplier")[0]) == 0
    path = plot_curves(runs, tmp_path / "curves.png")
    assert path.stat().st_size > 10_000


def test_the_cost_callback_counts_violating_episodes_and_their_mean_cost():
    from stable_baselines3.common.logger import Logger

    from dbb_gym.training import cost_callback

    class Model:
        logger = Logger(folder=None, output_formats=[])
        num_timesteps = 0

    callback = cost_callback()
    callback.init_callback(Model())
    # two slots: slot 0 has costs 1, 1 in an episode that ends, slot 1 none and ends later
    for costs, dones in (((1.0, 0.0), (False, False)), ((1.0, 0.0), (True, False)),
                         ((0.0, 0.0), (False, True))):
        callback.update_locals({"infos": [{"cost": c} for c in costs],
                                "dones": np.array(dones)})
        callback.on_step()
    assert callback.violations == 2.0 and callback.steps == 6
    assert callback.episodes == 2.0 and callback.violating_episodes == 1.0
    assert Model.logger.name_to_value["safety/episode_cost"] == 1.0  # (2 + 0) / 2
