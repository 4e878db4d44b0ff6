"""The evaluation's figures: outcomes per task, colours, and the files on a small table."""

import math

import pytest

from dbb_gym.evaluation import summarise, with_horizon
from dbb_gym.figures import (
    plot_summary,
    plot_task_map,
    policy_colour,
    policy_family,
    policy_marker,
    task_outcomes,
)

pytest.importorskip("matplotlib")


def _row(policy, scenario, success=0.0, collision=0.0, stall=0.0, time=None, episodes=1,
         grippers=4):
    return {"policy": policy, "scenario": scenario, "episodes": episodes,
            "success_rate": success, "collision_rate": collision, "stall_rate": stall,
            "time_to_target": time, "worst_clearance": 0.1 - collision,
            "error_center": 0.05 if success else 2.0, "error_yaw": 0.01,
            "interventions_per_step": 0.5, "grippers": grippers, "success_at_horizon": None}


ROWS = [_row("nominal+shield", "static", 1.0, time=40.0),
        _row("nominal+shield", "random-0", stall=1.0),
        _row("nominal+shield", "random-1"),
        _row("nominal", "static", 1.0, collision=1.0, time=20.0),
        _row("nominal", "random-0", 1.0, time=30.0),
        _row("nominal", "random-1", 1.0, time=70.0),
        # one pooled policy, two seeds: one reached random-0, the other did not
        _row("ppo-dbb-residual(shield-trained 1M)+shield", "static", 1.0, time=25.0),
        _row("ppo-dbb-residual(shield-trained 1M)+shield", "static", 1.0, time=35.0),
        _row("ppo-dbb-residual(shield-trained 1M)+shield", "random-0", 1.0, time=50.0),
        _row("ppo-dbb-residual(shield-trained 1M)+shield", "random-0", stall=1.0),
        _row("ppo-dbb-residual(shield-trained 1M)+shield", "random-1"),
        _row("ppo-dbb-residual(shield-trained 1M)+shield", "random-1", stall=0.0)]


def test_task_outcomes_worked_values():
    out = task_outcomes(ROWS)
    assert out[("nominal+shield", "static")] == ("success", 40.0)
    assert out[("nominal+shield", "random-0")][0] == "stall"
    assert out[("nominal+shield", "random-1")][0] == "timeout"
    assert out[("nominal", "static")] == ("collision", 20.0)  # a collision outranks success
    pooled = "ppo-dbb-residual(shield-trained 1M)+shield"
    assert out[(pooled, "static")] == ("success", 30.0)  # the seeds' mean time
    assert out[(pooled, "random-0")] == ("success", 50.0)  # half the episodes reached it
    assert out[(pooled, "random-1")][0] == "timeout"
    assert math.isnan(out[(pooled, "random-1")][1])


def test_a_policy_keeps_its_colour_across_stacks_and_seeds():
    residual = "ppo-dbb-residual(shield-trained 1M)"
    assert policy_family(f"{residual} s2+shield+deadlock") == residual
    assert policy_colour(f"{residual}+shield") == policy_colour(f"{residual} s1+shield") \
        == policy_colour("ppo-dbb(trained 200k)") != policy_colour("ppo-shared-residual")
    assert policy_colour("nominal") == policy_colour("nominal+shield+deadlock")
    assert policy_colour("fast-nominal+shield") != policy_colour("nominal+shield")
    assert policy_colour("something-new") == policy_colour("something-new+shield")
    assert [policy_marker(p) for p in ("nominal", "nominal+shield", "nominal+shield+deadlock",
                                       "nominal+dshield(fixed)")] == ["x", "o", "s", "D"]


def test_success_within_the_horizon_from_one_episode_rows():
    rows = with_horizon(ROWS[:6], 60.0)
    assert [r["success_at_horizon"] for r in rows] == [1.0, 0.0, 0.0, 1.0, 1.0, 0.0]
    assert ROWS[0]["success_at_horizon"] is None  # the input rows are left as they were
    with pytest.raises(ValueError, match="rerun with --horizon"):
        with_horizon([_row("a", "b", 1.0, time=5.0, episodes=2)], 60.0)
    with pytest.raises(ValueError, match="horizon"):
        with_horizon(ROWS, 0.0)


@pytest.mark.parametrize("horizon", [False, True])
def test_the_figures_are_written_for_a_small_table(tmp_path, horizon):
    rows = with_horizon(ROWS, 60.0) if horizon else ROWS
    summary = summarise(rows)
    assert plot_summary(summary, tmp_path / "summary.png", title="small").stat().st_size \
        > 5000
    assert plot_task_map(rows, tmp_path / "map.png", title="small").stat().st_size > 5000
    one = [r for r in rows if r["policy"] == "nominal"][:1]  # one policy, one task
    assert plot_summary(summarise(one), tmp_path / "one.png").exists()
    assert plot_task_map(one, tmp_path / "one_map.png").exists()
