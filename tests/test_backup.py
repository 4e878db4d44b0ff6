"""The gatekeeper's certificate (dbb_gym.cbf.backup): geometry, plans, the guarantee."""

from __future__ import annotations

import numpy as np
import pytest

from dbb_gym.cbf.backup import (
    BackupConfig,
    Gatekeeper,
    backup_input,
    footprint_distance,
    plan_margin,
)
from dbb_gym.model.bbox import DBBState

J = np.array([[0.8, -0.1, 0.0], [-0.2, 0.9, 0.0], [0.3, 0.3, 0.0], [0.05, -0.04, 0.7]])
BOUND = np.ones(5)
DT = 0.05


def brute_distance(c, d, yaw, q, n=4001):
    """Distance from q to the rectangle, by sampling its boundary (0 inside)."""
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    local = R.T @ (q - c)
    if abs(local[0]) <= d[0] / 2 and abs(local[1]) <= d[1] / 2:
        return 0.0
    s = np.linspace(-0.5, 0.5, n)
    edges = np.concatenate([np.stack([s * d[0], np.full(n, sgn * d[1] / 2)], 1)
                            for sgn in (-1, 1)]
                           + [np.stack([np.full(n, sgn * d[0] / 2), s * d[1]], 1)
                              for sgn in (-1, 1)])
    return float(np.min(np.linalg.norm(edges - local, axis=1)))


def test_footprint_distance_against_sampling_and_its_gradient():
    rng = np.random.default_rng(3)
    for _ in range(200):
        c, d = rng.uniform(-2, 2, 2), rng.uniform(0.5, 3.0, 2)
        yaw, q = rng.uniform(-np.pi, np.pi), rng.uniform(-4, 4, 2)
        cs, sn = np.cos(yaw), np.sin(yaw)
        dist, nx, ny = footprint_distance(c[0], c[1], d[0], d[1], cs, sn, q[0], q[1])
        assert dist == pytest.approx(brute_distance(c, d, yaw, q), abs=2e-3)
        if dist > 1e-3:  # n (box axes) is the distance's gradient in q, rotated
            eps = 1e-6
            grad = [(footprint_distance(c[0], c[1], d[0], d[1], cs, sn, *(q + e))[0]
                     - footprint_distance(c[0], c[1], d[0], d[1], cs, sn, *(q - e))[0])
                    / (2 * eps) for e in (np.array([eps, 0]), np.array([0, eps]))]
            n_world = np.array([[cs, -sn], [sn, cs]]) @ [nx, ny]
            np.testing.assert_allclose(grad, n_world, atol=1e-6)


def state_vector(c=(0.0, 0.0), v=(0.0, 0.0), d=(2.0, 3.0), dd=(0.0, 0.0), yaw=0.0, w=0.0):
    return np.array([*c, *v, *d, *dd, yaw, w], dtype=float)


def plan(x0, q, qv, D, target=(0.0, 0.0), first=None, steps=120):
    first_u = np.zeros(5) if first is None else np.asarray(first, float)
    brake = np.linalg.pinv(J[[0, 1, 3]])
    return plan_margin(x0, first_u, first is not None, target[0], target[1], J, brake,
                       BOUND, np.asarray(q, float), np.asarray(qv, float),
                       np.asarray(D, float), np.ones(len(q), bool), DT, steps)


def test_braking_plan_stops_where_the_double_integrator_says():
    """Moving at 0.5 m/s towards a static obstacle, braking at 1 m/s^2: 0.125 m."""
    gap = 3.0  # from the front face (x = 1) to the obstacle's centre
    x0 = state_vector(v=(0.5, 0.0))
    margin, settled = plan(x0, [[1.0 + gap, 0.0, 0.0]], [[0, 0, 0]], [1.0])
    # Deadbeat braking at the bound: stops after 0.5 s, 0.125 m on. The nearest step's
    # allowance is A dt^2 / 8, A = 1 m/s^2 plus (0.05 m/s)^2 over the distance; the check's
    # resolution (1e-4 m) is added back.
    stop = gap - 0.125 - 1.0
    expected = stop - (1.0 + 0.05**2 / stop) * DT**2 / 8 + 1e-4
    assert margin == pytest.approx(expected, abs=1e-6)
    assert settled


def test_rest_is_not_terminal_against_an_approaching_obstacle():
    x0 = state_vector()
    far_and_coming = ([[8.0, 0.0, 0.0]], [[-0.15, 0.0, 0.0]], [1.0])
    margin, settled = plan(x0, *far_and_coming)  # still clear at T = 6 s, but closing
    assert margin > 0 and not settled
    margin, settled = plan(x0, *far_and_coming, target=(-0.45, 0.0))  # escape, outrunning it
    assert margin > 0 and settled


def test_gap_closing_from_both_sides_has_no_way_out_sideways():
    x0 = state_vector()
    q = [[0.0, 3.5, 0.0], [0.0, -3.5, 0.0]]
    qv = [[0.0, -0.15, 0.0], [0.0, 0.15, 0.0]]
    assert plan(x0, q, qv, [1.0, 1.0], target=(0.0, 0.45))[0] < 0  # into one of them
    assert not plan(x0, q, qv, [1.0, 1.0])[1]  # waiting: still closing at T
    margin, settled = plan(x0, q, qv, [1.0, 1.0], target=(0.45, 0.0))  # along the gap
    assert margin > 0 and settled



def test_shrinking_sides_are_left_to_shrink_and_growing_ones_braked():
    """The backup brakes d' > 0 through J and leaves d' < 0: shrinking needs no input."""
    brake = np.linalg.pinv(J[[0, 1, 3]])
    out = np.empty(5)
    backup_input(0.0, 0.0, -0.5, -0.2, 0.0, 1.0, 0.0, 0.0, 0.0, brake, BOUND, DT, out)
    np.testing.assert_array_equal(out, 0.0)
    backup_input(0.0, 0.0, 0.3, -0.2, 0.0, 1.0, 0.0, 0.0, 0.0, brake, BOUND, DT, out)
    acc = J @ out[:3]
    assert acc[0] < 0 and acc[1] == pytest.approx(0.0, abs=1e-12)  # only d_x braked


def test_a_sagging_sheet_s_backup_brakes_the_shrinking_too():
    """``hold_sides``: both sides' rates braked to rest (shorter sides sag deeper)."""
    brake = np.linalg.pinv(J[[0, 1, 3]])
    out = np.empty(5)
    backup_input(0.0, 0.0, -0.01, -0.004, 0.0, 1.0, 0.0, 0.0, 0.0, brake, BOUND, DT, out,
                 True)
    acc = J @ out[:3]  # unsaturated: the rates reach rest in one step
    np.testing.assert_allclose(acc[[0, 1, 3]], [0.01 / DT, 0.004 / DT, 0.0], atol=1e-12)
    x0 = state_vector(dd=(-0.3, -0.2))
    q, qv, D = [[4.0, 0.5, 0.0]], [[0.0, 0.0, 0.0]], [1.0]
    brake_plan = plan_margin(x0, np.zeros(5), False, 0.0, 0.0, J, brake, BOUND,
                             np.array(q), np.array(qv), np.array(D), np.ones(1, bool), DT,
                             120, 0.0, np.inf, np.inf, True)
    assert brake_plan[1] and brake_plan[0] > 0  # still settles: sides at rest count


def test_shrinking_sides_neither_help_nor_hurt_the_plan():
    """The plan's footprint is floored at today's sides: a shrinking box's margin is a
    rigid one's less only the curvature allowance its side rates add, and its plan is
    terminal though d' < 0 at T (its footprint only shrinks after T, so no distance falls)."""
    q, qv, D = [[4.0, 0.5, 0.0], [-3.0, 0.0, 0.0]], [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], [1.0, 1.0]
    rigid = plan(state_vector(), q, qv, D, target=(0.0, 0.45))
    shrinking = plan(state_vector(dd=(-0.9, -0.4)), q, qv, D, target=(0.0, 0.45))
    assert rigid[1] and shrinking[1]
    assert rigid[0] - 1e-3 < shrinking[0] <= rigid[0]


def test_a_weakly_actuated_shrinking_sheet_still_has_a_way_out():
    """Regression: a soft sheet (J's side rows small) collapsing at ~1 m/s, met by the random
    sheets' soak. Braking the shrinking at the bound would outlast the horizon (the plan
    never settled, the step went uncertified and the backup drove into an obstacle)."""
    weak = np.array([[-0.177, -0.361, 0.0], [0.028, 0.996, 0.0], [0.037, -0.115, 0.0],
                     [0.020, -0.009, 0.998]])
    brake = np.linalg.pinv(weak[[0, 1, 3]])
    x0 = np.array([-0.40, 0.55, -0.51, 0.54, 1.64, 3.12, -0.96, -0.38, -1.03, 0.022])
    q = np.array([[-1.87, 4.62, 1.08], [-0.14, 5.33, 1.01]])
    qv = np.array([[-0.018, -0.042, 0.0], [0.076, 0.011, 0.0]])
    margin, settled = plan_margin(x0, np.zeros(5), False, -0.45, 0.0, weak, brake, BOUND, q,
                                  qv, np.array([0.76, 0.84]), np.ones(2, bool), DT, 120, 0.1)
    assert settled and margin > 0
    # Growing at 1.1 m/s instead: braked at the bound it outlasts T, unless the side stops
    # at d^max (2.6 m, 1.3 x the 2 m rest side), as the sheet's does.
    x0[4:8] = [1.89, 3.28, 1.1, 0.10]
    args = (x0, np.zeros(5), False, -0.45, 0.0, weak, brake, BOUND, q, qv,
            np.array([0.76, 0.84]), np.ones(2, bool), DT, 120, 0.1)
    assert not plan_margin(*args)[1]
    margin, settled = plan_margin(*args, 2.6, 3.9)
    assert settled and margin > 0


def test_the_sides_cap_and_floor_bound_the_footprint_checked():
    """The margin is monotone in the cap (a larger footprint is never clearer) and a cap
    below today's sides changes nothing (today's are kept)."""
    q, qv, D = [[4.0, 0.5, 0.0]], [[0.0, 0.0, 0.0]], [1.0]
    x0 = state_vector(dd=(0.4, 0.2))
    brake = np.linalg.pinv(J[[0, 1, 3]])
    margins = [plan_margin(x0, np.zeros(5), False, 0.0, 0.0, J, brake, BOUND,
                           np.asarray(q, float), np.asarray(qv, float), np.asarray(D, float),
                           np.ones(1, bool), DT, 120, 0.0, cap, cap)[0]
               for cap in (0.1, 2.0, 2.2, 2.6, np.inf)]
    assert margins[0] == margins[1]  # a cap below the sides: today's sides
    assert all(a >= b for a, b in zip(margins, margins[1:], strict=False))
    assert margins[0] > margins[-1]

def model_step(x, u, dt=DT):
    """The box model (eqs. 4, 18), one control period at constant input: the plant."""
    cx, cy, vx, vy, dx, dy, ddx, ddy, th, w = x
    c, s = np.cos(th), np.sin(th)
    a = np.array([c * u[3] - s * u[4], s * u[3] + c * u[4]])
    acc = J @ u[:3]
    x = x.copy()
    x[0:2] += np.array([vx, vy]) * dt + a * dt * dt / 2
    x[2:4] += a * dt
    x[4:6] += np.array([ddx, ddy]) * dt + acc[:2] * dt * dt / 2
    x[6:8] += acc[:2] * dt
    x[8] += w * dt + acc[3] * dt * dt / 2
    x[9] += acc[3] * dt
    return x


def as_state(x):
    z = np.zeros(1)
    return DBBState(center=np.array([[x[0], x[1], 1.0]]), dims=np.array([[x[4], x[5], 1.0]]),
                    yaw=np.array([x[8]]), center_rate=np.array([[x[2], x[3], 0.0]]),
                    dims_rate=np.array([[x[6], x[7], 0.0]]), yaw_rate=z + x[9])


def traps(rng):
    """Random two-obstacle traps: a gap closing ahead, or a blocker ahead and a chaser."""
    r = rng.uniform(0.2, 0.6, 2)
    D = r + 0.5
    if rng.uniform() < 0.5:
        off = rng.uniform(2.5, 4.5, 2) + D
        x = rng.uniform(2.0, 5.0)
        q = [[x, off[0], 0.0], [x, -off[1], 0.0]]
        speed = rng.uniform(0.03, 0.15, 2)
        qv = [[0.0, -speed[0], 0.0], [0.0, speed[1], 0.0]]
    else:
        q = [[rng.uniform(3.0, 5.0), rng.uniform(-0.6, 0.6), 0.0],
             [-rng.uniform(3.0, 5.0), rng.uniform(-0.5, 0.5), 0.0]]
        qv = [[0.0, 0.0, 0.0], [rng.uniform(0.05, 0.15), 0.0, 0.0]]
    return np.array(q), np.array(qv), D


@pytest.mark.parametrize("seed", range(6))
def test_under_the_exact_model_every_step_is_certified_and_clear(seed):
    """The guarantee (module docstring), with the box model as the plant.

    The candidate input is an adversary's (full push along +x into the trap, random
    deformation and yaw inputs); the gatekeeper must certify every step (recursive
    feasibility) and the footprint must keep D, less the backup's depth, from both.
    """
    rng = np.random.default_rng(seed)
    q0, qv, D = traps(rng)
    keeper = Gatekeeper(1, BackupConfig(), BOUND, 0.5)
    x = state_vector(yaw=rng.uniform(-0.3, 0.3))
    for k in range(1200):
        t = k * DT
        q = q0 + qv * t
        push = np.array([*rng.uniform(-1, 1, 3), 1.0, rng.uniform(-1, 1)])
        cert = keeper(as_state(x), q[None], qv[None], D[None], np.ones((1, 2), bool),
                      push[None], DT, J[None])
        assert cert.certified[0], f"step {k}"
        cs, sn = np.cos(x[8]), np.sin(x[8])
        for j in range(2):
            dist = footprint_distance(x[0], x[1], x[4], x[5], cs, sn, q[j, 0], q[j, 1])[0]
            assert dist >= D[j] - keeper.config.backup_depth, f"step {k}, obstacle {j}"
        x = model_step(x, cert.u[0])
        # The deformation input the adversary gives is what the backup brakes: keep the
        # sheet's size in a plausible range as the real shield's limits would.
        x[4:6] = np.clip(x[4:6], 1.0, 4.0)
        x[6:8] = np.where((x[4:6] <= 1.0) | (x[4:6] >= 4.0), 0.0, x[6:8])


def test_without_sensed_obstacles_the_input_passes_unchanged():
    keeper = Gatekeeper(2, BackupConfig(), BOUND, 0.5)
    u = np.array([[0.3, -0.2, 0.1, 1.0, -1.0], [0.0, 0.0, 0.0, 0.5, 0.5]])
    q = np.zeros((2, 1, 3))
    x = state_vector()
    st = as_state(x)
    both = DBBState(**{f: np.concatenate([getattr(st, f)] * 2) for f in
                       ("center", "dims", "yaw", "center_rate", "dims_rate", "yaw_rate")})
    cert = keeper(both, q, q, np.ones((2, 1)), np.zeros((2, 1), bool), u, DT,
                  np.stack([J, J]))
    np.testing.assert_array_equal(cert.u, u)
    assert cert.certified.all() and not cert.backup.any()


@pytest.mark.parametrize("field, value", [("horizon", 0.0), ("horizon", float("nan")),
                                          ("directions", -1), ("escape_speed", 0.0),
                                          ("escape_speed", 1.5), ("input_depth", -0.1),
                                          ("backup_depth", 0.01)])
def test_bad_config_is_refused_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        BackupConfig(**{field: value})


def test_an_inadmissible_candidate_is_replaced_by_the_backup():
    """A candidate marked inadmissible (the shield's relaxed QP answers) is never applied
    while an obstacle is sensed: the backup of a valid plan is, certified; with none
    sensed it passes (there is nothing to certify against)."""
    x = state_vector(v=(0.3, 0.0))
    q = np.array([[[6.0, 0.0, 0.0]]])
    u = np.array([[0.2, -0.1, 0.0, 0.5, 0.2]])
    for sensed in (True, False):
        out = {}
        for admissible in (True, False):
            keeper = Gatekeeper(1, BackupConfig(), BOUND, 0.5)
            out[admissible] = keeper(as_state(x), q, np.zeros_like(q), np.ones((1, 1)),
                                     np.full((1, 1), sensed), u, DT, J[None],
                                     np.array([admissible]))
        assert out[True].certified[0] and not out[True].backup[0]
        np.testing.assert_array_equal(out[True].u, u)
        if sensed:
            assert out[False].certified[0] and out[False].backup[0]
            assert not np.allclose(out[False].u, u)
        else:
            np.testing.assert_array_equal(out[False].u, u)
            assert not out[False].backup[0]
