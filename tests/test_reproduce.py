"""Acceptance of the paper's method on the three presets (full runs, ~10-20 s each)."""

import json
import math

import numpy as np
import pytest

from dbb_gym.analysis.reproduce import metrics, run_scenario
from dbb_gym.cli import main
from dbb_gym.scenarios import preset

# The closed loop is chaotic and has deadlocks behind obstacles (a CBF-QP local minimum):
# one trajectory's end is not a property. Each preset runs from its start and from four
# starts 5 cm away; every run must be safe, and most must reach the target.
STARTS = [(0.0, 0.0), (0.05, 0.0), (-0.05, 0.0), (0.0, 0.05), (0.0, -0.05)]


@pytest.fixture(scope="module")
def shielded():
    runs = {}
    for name in ("static", "dynamic"):
        sc = preset(name)
        x, y = sc.start_position
        runs[name] = [metrics(run_scenario(sc.replace(start_position=(x + dx, y + dy))))
                      for dx, dy in STARTS]
    return runs


def reached(m):
    errors = m["final_errors"]
    return errors["center"] < 0.1 and errors["dims"] < 0.05 and errors["yaw"] < math.radians(2)


@pytest.mark.parametrize("name", ["static", "dynamic"])
def test_shielded_runs_are_safe_and_most_reach_the_target(shielded, name):
    for m in shielded[name]:
        assert not m["diverged"]
        assert m["min_clearance"] > 0 and not m["collided"]
        assert set(m["qp_status_counts"]) <= {"optimal", "relaxed", "fallback"}
    assert sum(reached(m) for m in shielded[name]) >= 3, [m["final_errors"]
                                                           for m in shielded[name]]


@pytest.mark.parametrize("name", ["static", "dynamic"])
def test_limits_hold_along_the_runs(shielded, name):
    """d within [d_min, d_max], |theta'| and |c'| (the controller's rates) within bounds."""
    for m in shielded[name]:
        over = m["limit_overshoot"]
        for key in ("dims_above_max", "dims_below_min", "yaw_rate_above_max",
                    "center_speed_above_max"):
            assert over[key] <= 1e-3, (key, over[key])


def test_static_without_shield_collides():
    m = metrics(run_scenario(preset("static"), shield=False))
    assert m["collided"] and m["min_clearance"] < 0


def test_realistic_is_collision_free_and_converging():
    sc = preset("realistic")
    log = run_scenario(sc)
    m = metrics(log)
    assert not m["collided"] and m["min_clearance"] > 0 and not m["diverged"]
    e_c = np.linalg.norm(log.array("center")[:, :2] - np.asarray(sc.target.position), axis=1)
    quarters = [e_c[k * len(e_c) // 4:(k + 1) * len(e_c) // 4].mean() for k in range(4)]
    assert all(a > b for a, b in zip(quarters, quarters[1:], strict=False))  # decreasing
    # README tolerances for V-D at 500 s.
    assert m["final_errors"]["center"] < 0.2
    assert m["final_errors"]["dims"] < 0.02
    assert m["final_errors"]["yaw"] < math.radians(2)


def test_reproduce_command_writes_metrics_and_figures(tmp_path, monkeypatch):
    import dbb_gym.scenarios as scenarios

    short = preset("dynamic").replace(duration=5.0)
    monkeypatch.setattr(scenarios, "preset", lambda name: short)
    main(["reproduce", "dynamic", "--out", str(tmp_path), "--quiet"])
    record = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("min_clearance", "collided", "final_errors", "steps", "sim_time",
                "qp_time_median", "qp_time_p99", "qp_status_counts"):
        assert key in record
    assert set(record["final_errors"]) == {"center", "dims", "yaw", "dz"}
    assert record["steps"] == 100
    for name in ("views.png", "clearance_errors.png"):
        assert (tmp_path / name).stat().st_size > 10_000
