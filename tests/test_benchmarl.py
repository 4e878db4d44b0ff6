"""BenchMARL on the transport team (``dbb_gym.benchmarl``): runs in the BenchMARL venv.

``make benchmarl-setup && make test-benchmarl`` (which also runs the team env's own tests,
``tests/test_torchrl_team.py``, on BenchMARL's TorchRL); skipped where BenchMARL is not
installed (the main venv has a newer TorchRL than BenchMARL admits).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("benchmarl")
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from dbb_gym.benchmarl import (  # noqa: E402
    DEFAULT_TASK_CONFIG,
    DBBTask,
    SafetyCounter,
    export_policy,
    make_team_env,
    task_config,
)
from dbb_gym.policies import ExportedPolicy  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "agents"))
torch.set_num_threads(1)


def test_task_config_rejects_unknown_keys_and_values() -> None:
    assert task_config({}) == DEFAULT_TASK_CONFIG
    with pytest.raises(ValueError, match="unknown task config key.*'shield'"):
        task_config({"shields": "none"})
    with pytest.raises(ValueError, match="shield"):
        make_team_env("random", {"shield": "both"}, 1, seed=0)
    with pytest.raises(ValueError, match="continuous actions only"):
        DBBTask.RANDOM.get_task().get_env_fun(1, False, 0, "cpu")


def test_safety_counter_counts_task_steps_and_violating_episodes() -> None:
    cost = torch.zeros(2, 5, 4, 1)
    cost[0, 1] = cost[0, 2] = 1.0  # task 0: two violating steps in its first episode
    cost[1, 4] = 1.0  # task 1: one, in an episode still running
    done = torch.zeros(2, 5, 1, dtype=torch.bool)
    done[0, 3] = done[1, 2] = True
    info = TensorDict({"cost": cost, "intervened": torch.ones(2, 5, 4, 1)}, batch_size=(2, 5, 4))
    batch = TensorDict({"next": TensorDict({"agents": TensorDict({"info": info},
                                                                  batch_size=(2, 5, 4)),
                                            "done": done}, batch_size=(2, 5))},
                       batch_size=(2, 5))
    counter = SafetyCounter()
    counter.on_batch_collected(batch)
    summary = counter.summary()
    assert (summary["safety_violations"], summary["task_steps"]) == (3, 10)
    assert (summary["episodes"], summary["violating_episodes"]) == (2, 1)
    assert summary["shield_interventions"] == 1.0


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict:
    import train_benchmarl

    out = tmp_path_factory.mktemp("benchmarl")
    summary = train_benchmarl.main(["--algorithm", "mappo", "--frames", "1024",
                                    "--frames-per-batch", "512", "--num-tasks", "2",
                                    "--minibatch-size", "256", "--epochs", "1",
                                    "--out", str(out)])
    return summary


def test_training_writes_the_actor_and_its_summary(trained: dict) -> None:
    actor = Path(trained["model"])
    summary = json.loads(actor.with_name("summary.json").read_text())
    assert summary["task_steps"] == 1024 and summary["safety_violations"] == 0
    assert summary["args"]["total_timesteps"] == 4 * 1024  # slot steps, as train_marl.py
    assert list(actor.parent.glob("**/events.out.tfevents*"))  # TensorBoard


def test_exported_actor_is_the_deterministic_policy() -> None:
    import train_benchmarl

    args = train_benchmarl.Args(frames=512, frames_per_batch=512, num_tasks=2, epochs=1,
                                minibatch_size=256, out="unused")
    run = train_benchmarl.experiment(args, Path(pytest.importorskip("tempfile").mkdtemp()), [])
    obs = torch.randn(3, 4, run.observation_spec["agents", "observation"].shape[-1]) * 3
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = TensorDict({"agents": TensorDict({"observation": obs}, batch_size=(3, 4))},
                        batch_size=(3,))
        live = run.group_policies["agents"](td)["agents", "action"]
    path = export_policy(run, Path(run.folder_name) / "actor.pt2")
    policy = ExportedPolicy(path)
    exported = policy.predict(obs.reshape(12, -1).numpy())[0].reshape(3, 4, -1)
    np.testing.assert_allclose(exported, live.numpy(), atol=1e-6)
    one = policy.predict(obs[0, 0].numpy())[0]
    np.testing.assert_allclose(one, live[0, 0].numpy(), atol=1e-6)


def test_the_training_table_lists_each_run(trained: dict, capsys: pytest.CaptureFixture) -> None:
    import train_benchmarl

    train_benchmarl.main(["--table", str(Path(trained["model"]).parents[1])])
    table = capsys.readouterr().out.splitlines()
    assert len(table) == 3 and "| mappo | 0 | 1024 | 0 |" in table[2]
