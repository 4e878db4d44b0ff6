"""Ray RLlib smoke test (needs the ``rllib`` extra; skipped without it).

One PPO iteration with two remote env runners (the shield inside each), the checkpoint
restored, and the policy scored by the evaluation beside the nominal controller; the
multi-agent path (one policy per gripper) the same way with a local runner.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("ray.rllib")

from dbb_gym.evaluation import PolicySpec, evaluate, evaluation_scenarios  # noqa: E402
from dbb_gym.rllib import RLlibPolicy, env_creator  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--iterations", "1", "--train-batch-size", "200", "--minibatch-size", "100",
         "--num-epochs", "1", "--max-episode-seconds", "5", "--num-cpus", "3"]


def train(out, *args):
    """Run agents/train_rllib.py in its own process (its own Ray); returns the run dir."""
    result = subprocess.run([sys.executable, str(ROOT / "agents" / "train_rllib.py"), *SMALL,
                             "--out", str(out), *args], capture_output=True, text=True,
                            timeout=900, cwd=ROOT,
                            env={k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"})
    assert result.returncode == 0, result.stderr[-3000:]
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    return run


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    return train(tmp_path_factory.mktemp("single"), "--shield", "--env-runners", "2")


@pytest.fixture(scope="module")
def per_gripper(tmp_path_factory):
    return train(tmp_path_factory.mktemp("multi"), "--multi-agent", "--policies",
                 "per-gripper", "--shield", "--env-runners", "0")


def _one_task():
    name, scenario = evaluation_scenarios(1, presets=False)[0]
    return [(name, scenario.replace(duration=5.0))]


def test_two_remote_runners_train_and_count_violations(single):
    summary = json.loads((single / "summary.json").read_text())
    assert summary["env_steps"] >= 200
    assert summary["args"]["env_runners"] == 2 and summary["args"]["shield"] is True
    assert summary["safety_violations"] == 0  # the shield ran in the remote runners
    assert summary["shield_interventions"] > 0  # counted there and summed back
    assert summary["command"].startswith("python agents/train_rllib.py")
    assert summary["env_steps_per_second"] > 0


def test_the_checkpoint_restores_and_is_evaluated_beside_the_baselines(single):
    import ray

    from dbb_gym.rllib import restore

    checkpoint = single / "checkpoint"
    ray.init(num_cpus=3, include_dashboard=False, log_to_driver=False)
    try:
        algo = restore(checkpoint)  # a new process: two remote runners rebuilt
        assert algo.config.num_env_runners == 2
        algo.train()  # and it trains on
        algo.stop()
    finally:
        ray.shutdown()
    env = env_creator({"scenario": "static", "shield": True})
    obs, _ = env.reset(seed=0)
    action, _ = RLlibPolicy(checkpoint).predict(obs)
    assert env.action_space.contains(action)
    rows = evaluate([PolicySpec("rllib", True, str(checkpoint)),
                     PolicySpec("fast-nominal", True)], _one_task(), progress=False)
    assert rows[0]["policy"] == "rllib-ppo-dbb(shield-trained 200)+shield"
    assert rows[0]["collision_rate"] == 0.0 and rows[1]["policy"] == "fast-nominal+shield"


def test_one_policy_per_gripper_restores_per_agent(per_gripper):
    checkpoint = per_gripper / "checkpoint"
    policy = RLlibPolicy(checkpoint)
    assert policy.module_ids == ["gripper_0", "gripper_1", "gripper_2", "gripper_3"]
    assert policy.for_agent("gripper_2").module_id == "gripper_2"
    rows = evaluate([PolicySpec("rllib-marl", True, str(checkpoint))], _one_task(),
                    progress=False)
    assert rows[0]["policy"].startswith("rllib-ppo-per-gripper")


def test_the_violation_counter_counts_each_step_once():
    from dbb_gym.rllib import violation_counter

    class Episode:
        def __init__(self, infos):
            self.infos = infos

        def get_infos(self, index):
            return self.infos

    class Logger:
        def __init__(self):
            self.logged = []

        def log_value(self, key, value, **kwargs):
            assert kwargs["reduce"] == "sum"
            self.logged.append((key, value))

    counter, logger = violation_counter()(), Logger()
    hit = {"cost": 1.0, "cbf": {"correction": 0.2}}
    counter.on_episode_step(episode=Episode(hit), metrics_logger=logger, env_index=0)
    agents = {f"gripper_{k}": hit for k in range(4)}  # multi-agent: the task's cost once
    counter.on_episode_step(episode=Episode(agents), metrics_logger=logger, env_index=0)
    assert logger.logged == [("violations", 1.0), ("interventions", 1.0)] * 2


def test_a_folder_without_modules_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no RLModules"):
        RLlibPolicy(tmp_path)
