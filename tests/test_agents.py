"""Smoke tests of the scripts in agents/ (subprocesses, a few hundred steps each)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(script, *args, timeout=600):
    out = subprocess.run([sys.executable, str(ROOT / "agents" / script), *args],
                         capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    run("train.py", "--total-timesteps", "256", "--num-envs", "2", "--shield", "--out",
        str(out), "--no-progress", "--checkpoint-every", "128", "--max-episode-seconds", "2")
    run("train_marl.py", "--total-timesteps", "256", "--num-tasks", "1", "--out", str(out),
        "--no-progress", "--shield", "--max-episode-seconds", "1", "--agent-sensing", "shared")
    return out


def test_train_writes_model_logs_and_summary(trained):
    (single,) = [p for p in trained.iterdir() if "parallel" not in p.name]
    summary = json.loads((single / "summary.json").read_text())
    assert summary["args"]["shield"] is True and summary["safety_violations"] == 0
    assert summary["steps"] >= 256
    assert summary["command"].startswith("python agents/train.py --total-timesteps 256")
    assert (single / "model.zip").stat().st_size > 1000
    (events,) = (single / "tb").rglob("events.out.tfevents.*")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events.parent))
    acc.Reload()
    assert {"rollout/ep_rew_mean", "safety/violations"} <= set(acc.Tags()["scalars"])
    assert list((single / "checkpoints").glob("model_*.zip"))


def test_train_marl_writes_model_logs_and_summary(trained):
    (marl,) = [p for p in trained.iterdir() if "parallel" in p.name]
    summary = json.loads((marl / "summary.json").read_text())
    assert "safety_violations" in summary and summary["slot_steps"] >= 256
    assert summary["args"]["agent_sensing"] == "shared"
    assert (marl / "model.zip").exists()
    # Per-agent and team metrics (issue 29): one row per gripper, episodes of 20 steps.
    agents, team = summary["agents"], summary["team"]
    assert [a["agent"] for a in agents] == [0, 1, 2, 3]
    assert all(a["steps"] == summary["slot_steps"] // 4 for a in agents)
    assert all(0.0 <= a[k] <= 1.0 for a in agents for k in ("saturation", "interventions"))
    assert all(a["action_norm"] > 0.0 for a in agents)
    assert team["episodes"] >= 3 and 0.0 <= team["success_rate"] <= 1.0
    assert team["mean_episode_steps"] == pytest.approx(20.0)
    (events,) = (marl / "tb").rglob("events.out.tfevents.*")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events.parent))
    acc.Reload()
    assert {"agents/0/interventions", "agents/3/action_norm", "team/success_rate",
            "team/episode_cost"} <= set(acc.Tags()["scalars"])


def test_train_sac_option(tmp_path):
    run("train.py", "--algo", "sac", "--total-timesteps", "64", "--num-envs", "2",
        "--out", str(tmp_path), "--no-progress")
    (run_dir,) = tmp_path.iterdir()
    assert json.loads((run_dir / "summary.json").read_text())["args"]["algo"] == "sac"


def test_evaluate_writes_the_documented_results(trained, tmp_path):
    single = next(p for p in trained.iterdir() if "parallel" not in p.name)
    marl = next(p for p in trained.iterdir() if "parallel" in p.name)
    stdout = run("evaluate.py", "--num-random", "1", "--max-seconds", "5", "--out",
                 str(tmp_path), "--no-progress", "--no-shipped", "--models",
                 str(single / "model.zip"), "--marl-models", str(marl / "model.zip"),
                 "--runs", str(single), str(marl))
    assert "| policy | scenarios |" in stdout  # the summary, not the per-episode table
    assert "| policy | scenario |" not in stdout
    assert f"wrote {tmp_path / 'summary.png'}" in stdout
    rows = json.loads((tmp_path / "results.json").read_text())
    names = {r["policy"] for r in rows}
    assert {"random+shield", "nominal", "nominal+shield", "fast-nominal+shield",
            "decentralised-nominal+shield", "nominal+shield+deadlock",
            "fast-nominal+shield+deadlock"} <= names
    assert "ppo-dbb(shield-trained 256)+shield" in names  # algorithm, mode, shield, budget
    assert any(n.startswith("ppo-shared") for n in names)
    for row in rows:
        for key in ("policy", "scenario", "episodes", "success_rate", "collision_rate",
                    "min_clearance"):
            assert key in row
    assert (tmp_path / "results.csv").read_text().startswith("policy,scenario")
    assert (tmp_path / "results.png").stat().st_size > 5000  # the task map
    assert (tmp_path / "summary.png").stat().st_size > 5000
    assert (tmp_path / "learning_curves.png").exists()
    summary = {r["policy"]: r for r in json.loads((tmp_path / "summary.json").read_text())}
    assert set(summary) == names
    nominal = [r for r in rows if r["policy"] == "nominal"]
    assert summary["nominal"]["scenarios"] == len(nominal) == 4
    assert summary["nominal"]["collision_rate"] == pytest.approx(
        sum(r["collision_rate"] for r in nominal) / len(nominal))
    random_rows = [r for r in nominal if r["scenario"].startswith("random")]
    assert summary["nominal"]["success_random"] == pytest.approx(
        sum(r["success_rate"] for r in random_rows) / len(random_rows))
    again = tmp_path / "again"  # the tables again from the rows, without running episodes
    verbose = run("evaluate.py", "--from-results", str(tmp_path / "results.json"), "--out",
                  str(again), "--no-shipped", "--verbose")
    assert "| policy | scenario |" in verbose
    assert json.loads((again / "summary.json").read_text()) == \
        json.loads((tmp_path / "summary.json").read_text())


def test_residual_training_with_normalised_observations(tmp_path):
    """The learning options reach PPO, and the evaluation rebuilds what the model saw."""
    run("train.py", "--total-timesteps", "128", "--num-envs", "2", "--shield", "--residual",
        "fast", "--residual-scale", "0.2", "--vec-normalize", "--gamma", "0.995",
        "--n-steps", "64", "--batch-size", "64", "--ent-coef", "0.01", "--log-std-init", "-1",
        "--time-feature", "episode", "--reward-precision", "1", "--reward-correction", "0.5",
        "--max-episode-seconds", "2", "--residual-fade", "1", "--observe-correction",
        "--train-on-applied", "--out", str(tmp_path / "runs"), "--no-progress")
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert (run_dir / "vecnormalize.pkl").exists()
    args = json.loads((run_dir / "summary.json").read_text())["args"]
    assert (args["residual"], args["gamma"], args["log_std_init"]) == ("fast", 0.995, -1.0)
    assert (args["time_feature"], args["reward_precision"]) == ("episode", 1.0)
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    model = PPO.load(run_dir / "model.zip", device="cpu")
    assert model.gamma == 0.995 and model.n_steps == 64 and model.ent_coef == 0.01
    assert float(model.policy.log_std.detach().mean()) == pytest.approx(-1.0, abs=0.05)
    run("evaluate.py", "--num-random", "1", "--max-seconds", "2", "--out",
        str(tmp_path / "eval"), "--no-progress", "--no-shipped", "--models",
        str(run_dir / "model.zip"))
    rows = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert {"ppo-dbb-residual-observed-applied(shield-trained 128)",
            "fast-nominal+shield"} <= {r["policy"] for r in rows}
    with pytest.raises(AssertionError, match="invalid choice"):
        run("train.py", "--residual", "slow", "--total-timesteps", "1")


def test_decentralised_residual_recipe_trains_and_evaluates(tmp_path):
    """train_marl.py takes the recipe; the evaluation rebuilds the decentralised nominal
    controller the shared policy corrects (dbb_gym.envs.residual.ResidualPolicy)."""
    run("train_marl.py", "--recipe", "residual", "--total-timesteps", "256", "--num-tasks",
        "1", "--max-episode-seconds", "2", "--out", str(tmp_path / "runs"), "--no-progress")
    (run_dir,) = (tmp_path / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["args"]["residual"] == "fast" and summary["safety_violations"] == 0
    run("evaluate.py", "--num-random", "1", "--max-seconds", "2", "--out",
        str(tmp_path / "eval"), "--no-progress", "--no-shipped", "--marl-models",
        str(run_dir / "model.zip"))
    rows = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert "ppo-shared-residual(shield-trained 256)+shield" in {r["policy"] for r in rows}


def test_parallel_evaluation_gives_the_same_rows():
    from dbb_gym.evaluation import PolicySpec, evaluate, evaluation_scenarios

    specs = [PolicySpec("nominal", shield=True), PolicySpec("decentralised-nominal", True)]
    scenarios = evaluation_scenarios(1, seed=7)[-2:]
    kwargs = {"max_seconds": 1.0, "progress": False}
    one, two = evaluate(specs, scenarios, **kwargs), evaluate(specs, scenarios, jobs=2, **kwargs)
    assert [r["policy"] for r in one] == [r["policy"] for r in two]
    for a, b in zip(one, two, strict=True):
        a.pop("wall_time_per_step"), b.pop("wall_time_per_step")
        assert a == b


def test_train_refuses_the_per_gripper_sensing_option():
    out = subprocess.run([sys.executable, str(ROOT / "agents" / "train.py"), "--agent-sensing",
                          "shared"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode != 0 and "per-gripper agents' option" in out.stderr


def test_evaluate_refuses_an_unknown_policy_name(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "agents" / "evaluate.py"), "--out",
                          str(tmp_path), "--no-shipped", "--policies", "nominal+shield",
                          "nominal+sheild"], capture_output=True, text=True, cwd=ROOT,
                         timeout=300)
    assert out.returncode != 0
    assert "--policies: unknown ['nominal+sheild']" in out.stderr
    assert "'nominal+shield'" in out.stderr  # the names it knows


@pytest.mark.slow
def test_default_evaluation_is_collision_free_for_the_shielded_baselines(tmp_path):
    checked = ("nominal+shield", "random+shield")
    run("evaluate.py", "--out", str(tmp_path), "--no-progress", "--no-shipped", "--jobs", "2",
        "--policies", *checked, timeout=1800)
    rows = json.loads((tmp_path / "results.json").read_text())
    assert {row["policy"] for row in rows} == set(checked)
    assert len(rows) == 2 * 35  # every scenario of the default set
    for row in rows:
        assert row["collision_rate"] == 0.0, row


@pytest.mark.slow
@pytest.mark.parametrize("mode,seeds", [("dbb", (1, 2, 3)), ("grippers", (1,))])
def test_shielded_training_is_violation_free_over_seeds(tmp_path, mode, seeds):
    """PPO learning under the shield finds the states a shield leaks in (it found the
    folding leak, docs/safety.md): 0 violations (radius) on every seed. In "dbb" mode the
    same budget without the shield collides on at least 2 of the 3 seeds (a claim about
    the seeds, not one run's count)."""
    budget = ["--total-timesteps", "50000", "--out", str(tmp_path), "--no-progress",
              "--action-mode", mode, "--max-episode-seconds", "60"]
    for seed in seeds:
        run("train.py", *budget, "--shield", "--seed", str(seed), "--exp-name", f"s{seed}",
            timeout=1200)
        if len(seeds) > 1:
            run("train.py", *budget, "--seed", str(seed), "--exp-name", f"raw{seed}",
                timeout=1200)
    summaries = {p.name.split("__")[1]: json.loads((p / "summary.json").read_text())
                 for p in tmp_path.iterdir()}
    for seed in seeds:
        shielded = summaries[f"s{seed}_ppo_{mode}_shield"]
        assert shielded["safety_violations"] == 0, shielded
        assert shielded["steps"] >= 50000
    if len(seeds) > 1:
        raw = [summaries[f"raw{seed}_ppo_{mode}"]["safety_violations"] for seed in seeds]
        assert sum(v > 0 for v in raw) >= 2, raw


@pytest.mark.slow
def test_the_documented_recipe_is_safe_and_beats_random(tmp_path):
    """The shipped models' recipe (``--recipe residual``) at a small budget: 0 violations
    (radius) while training, and closer to the targets than random actions under the
    shield on held-out tasks. The comparison is over 7 tasks with a wide margin (measured:
    mean final e_c 0.97 m against 13.8 m for random actions, successes 5/7 against 0/7),
    so one training run's chaos does not decide it."""
    run("train.py", "--recipe", "residual", "--total-timesteps", "60000", "--out",
        str(tmp_path), "--no-progress", "--exp-name", "recipe", timeout=1200)
    (run_dir,) = tmp_path.iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["safety_violations"] == 0, summary
    assert summary["args"]["recipe"] == "residual" and summary["args"]["residual"] == "fast"
    assert summary["args"]["vec_normalize"] and summary["args"]["shield"]
    assert (run_dir / "vecnormalize.pkl").exists()
    out = tmp_path / "eval"
    run("evaluate.py", "--out", str(out), "--no-progress", "--no-shipped", "--num-random", "4",
        "--scenario-seed", "99", "--max-seconds", "90", "--jobs", "2", "--models",
        str(run_dir / "model.zip"), timeout=1800)
    rows = json.loads((out / "summary.json").read_text())
    by_name = {r["policy"]: r for r in rows}
    learned = by_name["ppo-dbb-residual(shield-trained 60k)+shield"]
    random = by_name["random+shield"]
    assert learned["collision_rate"] == 0.0
    assert learned["error_center"] < random["error_center"]
    assert learned["success_rate"] >= random["success_rate"]


def test_constrained_comparison_trains_reuses_and_tabulates(tmp_path):
    """agents/constrained.py: its runs, the table, the figure; a second call reuses the
    finished runs (same method, seed and budget) instead of training again."""
    args = ("--total-timesteps", "256", "--seeds", "0", "--methods", "shield-trained",
            "PPO-Lagrangian d=0", "--num-random", "1", "--runs", str(tmp_path / "runs"),
            "--out", str(tmp_path / "out"), "--no-progress")
    stdout = run("constrained.py", *args)
    assert "| PPO-Lagrangian d=0 | 1 |" in stdout and "| shield-trained | 1 | 0 [0, 0] |" in stdout
    runs = sorted((tmp_path / "runs").iterdir())
    assert len(runs) == 2
    lagrangian = json.loads(next(r for r in runs if "lag0" in r.name).joinpath(
        "summary.json").read_text())
    assert lagrangian["args"]["lagrangian"] and not lagrangian["args"]["shield"]
    assert lagrangian["multiplier"] is not None
    study = json.loads((tmp_path / "out" / "constrained.json").read_text())
    assert [row["method"] for row in study["table"]] == ["shield-trained", "PPO-Lagrangian d=0"]
    assert {r["policy"] for r in study["rows"]} == {"shield-trained", "PPO-Lagrangian d=0"}
    assert (tmp_path / "out" / "curves.png").stat().st_size > 10_000
    run("constrained.py", *args)
    assert sorted((tmp_path / "runs").iterdir()) == runs  # reused, not trained again


def test_train_with_the_deadlock_resolver_and_its_refusal_without_the_shield(tmp_path):
    run("train.py", "--recipe", "residual", "--deadlock", "--held-targets",
        "--total-timesteps", "128", "--num-envs", "2", "--out", str(tmp_path), "--no-progress")
    (run_dir,) = tmp_path.iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["args"]["deadlock"] and summary["args"]["held_targets"]
    assert summary["safety_violations"] == 0
    out = subprocess.run([sys.executable, str(ROOT / "agents" / "train.py"), "--deadlock",
                          "--total-timesteps", "64"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode != 0 and "--deadlock" in out.stderr and "--shield" in out.stderr


def test_evaluate_runs_models_with_the_resolver_too(trained, tmp_path):
    single = next(p for p in trained.iterdir() if "parallel" not in p.name)
    shared = next(p for p in trained.iterdir() if "parallel" in p.name)
    run("evaluate.py", "--num-random", "1", "--no-presets", "--max-seconds", "3", "--out",
        str(tmp_path), "--no-progress", "--no-shipped", "--no-unshielded", "--resolver",
        "--models", str(single / "model.zip"), "--marl-models", str(shared / "model.zip"),
        "--held-targets")
    names = {r["policy"] for r in json.loads((tmp_path / "results.json").read_text())}
    assert {"ppo-dbb(shield-trained 256)+shield",
            "ppo-dbb(shield-trained 256)+shield+deadlock"} <= names
    # the per-gripper policy too (the rows of make benchmarl-sensing's resolver tables)
    assert sum(name.startswith("ppo-shared") for name in names) == 2
    assert any(name.startswith("ppo-shared") and name.endswith("+shield+deadlock")
               for name in names)


def test_evaluate_draws_the_random_tasks_at_the_given_difficulty(tmp_path):
    """--difficulty: the travel is 6 + 6 d m, so after 2 s the paper's controller is still
    about that far away."""
    far = {}
    for d in ("0.0", "1.0"):
        run("evaluate.py", "--num-random", "1", "--no-presets", "--no-shipped", "--max-seconds",
            "2", "--difficulty", d, "--policies", "nominal", "--no-progress", "--out",
            str(tmp_path / d))
        (row,) = json.loads((tmp_path / d / "results.json").read_text())
        far[d] = row["error_center"]
    assert 5.0 < far["0.0"] < 6.5 and 11.0 < far["1.0"] < 12.5
