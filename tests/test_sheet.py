from dataclasses import replace

import numpy as np
import pytest

from dbb_gym.model.configurations import PAPER_SHEET
from dbb_gym.sim import kernels
from dbb_gym.sim.sheet import GraspLayout, SheetConfig, SheetSim, settled_rest_state


def mechanical_energy(sim: SheetSim) -> float:
    """Kinetic + spring + gravitational energy of env 0 (J)."""
    cfg, top = sim.config, sim.topology
    x, v = sim.nodes[0], sim.node_velocities[0]
    length = np.linalg.norm(x[top.second] - x[top.first], axis=1)
    spring = 0.5 * np.sum(top.stiffness * (length - top.rest_length) ** 2)
    return float(0.5 * cfg.nodal_mass * np.sum(v**2) + spring
                 + cfg.nodal_mass * cfg.gravity * np.sum(x[:, 2]))


@pytest.mark.parametrize("stiffness", [20.0, 200.0])
def test_sheet_settles_without_drift_or_blow_up(stiffness):
    cfg = replace(PAPER_SHEET, stiffness=stiffness)
    grasp = GraspLayout.corners(cfg)
    sim = SheetSim(cfg, grasp, num_envs=2)
    start = sim.nodes.copy()
    zero = np.zeros((2, 4, 2))
    for _ in range(400):  # 20 s held still
        diverged = sim.step(zero)
    assert not diverged.any()
    assert np.max(np.abs(sim.node_velocities)) < 1e-3
    assert np.max(np.abs(sim.nodes - start)) < 1e-3


def test_damping_removes_energy():
    cfg = PAPER_SHEET  # spring-axis damping only, no air drag
    sim = SheetSim(cfg, GraspLayout.corners(cfg), initial_state="flat")
    zero = np.zeros((1, 4, 2))
    energies = [mechanical_energy(sim)]
    for _ in range(200):  # 10 s: the flat sheet falls and swings
        sim.step(zero)
        energies.append(mechanical_energy(sim))
    energies = np.array(energies)
    # Non-increasing up to the integrator's small O(h) energy error...
    assert np.all(np.diff(energies) < 1e-3 * (energies[0] - energies.min()))
    # ...and clearly dissipative overall.
    assert energies[-1] < energies[0] - 0.5 * (energies[0] - energies.min())


@pytest.mark.parametrize(
    ("bending", "stiffness", "expected_sag"),
    # Settled sag (m) of the paper's 2 x 3 m sheet at 1.7 m, corners held (docs table).
    [(False, 20.0, 0.954), (True, 20.0, 0.769), (False, 200.0, 0.412)],
)
def test_settled_sag(bending, stiffness, expected_sag):
    cfg = replace(PAPER_SHEET, bending=bending, stiffness=stiffness)
    rest = settled_rest_state(cfg, GraspLayout.corners(cfg))
    sag = cfg.gripper_height - rest[:, 2].min()
    assert sag == pytest.approx(expected_sag, abs=0.005)


def test_grasped_nodes_follow_grippers_and_batch_is_independent(rng):
    cfg = PAPER_SHEET
    grasp = GraspLayout.paper_five(cfg)
    batch = SheetSim(cfg, grasp, num_envs=3)
    singles = [SheetSim(cfg, grasp, num_envs=1) for _ in range(3)]
    for _ in range(20):
        acc = rng.uniform(-0.3, 0.3, size=(3, 5, 2))
        batch.step(acc)
        for k, sim in enumerate(singles):
            sim.step(acc[k:k + 1])
    for k, sim in enumerate(singles):
        np.testing.assert_allclose(batch.nodes[k], sim.nodes[0], atol=1e-12)
    held = batch.nodes[:, list(grasp.nodes)]
    np.testing.assert_allclose(held[..., :2], batch.gripper_positions)
    np.testing.assert_allclose(held[..., 2], cfg.gripper_height)


def test_gripper_is_a_double_integrator():
    cfg = PAPER_SHEET
    sim = SheetSim(cfg, GraspLayout.corners(cfg))
    p0 = sim.gripper_positions.copy()
    a = np.tile([0.2, -0.1], (1, 4, 1))
    for _ in range(10):
        sim.step(a)
    t = 10 * sim.control_dt
    np.testing.assert_allclose(sim.gripper_positions, p0 + 0.5 * a * t**2, atol=1e-12)
    np.testing.assert_allclose(sim.gripper_velocities, a * t, atol=1e-12)


def test_floor_stops_nodes_at_zero():
    cfg = SheetConfig(size=(2.0, 3.0), grid=(7, 11), gripper_height=0.5, shear=False)
    rest = settled_rest_state(cfg, GraspLayout.corners(cfg))
    assert rest[:, 2].min() >= 0.0
    assert np.isclose(rest[:, 2].min(), 0.0)  # structural-only sags to the floor


def test_reset_places_and_rotates():
    cfg = PAPER_SHEET
    sim = SheetSim(cfg, GraspLayout.corners(cfg), num_envs=2)
    sim.reset(positions=np.array([[1.0, 2.0], [-3.0, 0.5]]), yaws=np.array([0.0, np.pi / 2]))
    rest = settled_rest_state(cfg, GraspLayout.corners(cfg))
    np.testing.assert_allclose(sim.nodes[0, :, :2], rest[:, :2] + [1.0, 2.0])
    np.testing.assert_allclose(sim.nodes[1, :, 0], -rest[:, 1] - 3.0, atol=1e-12)


def test_diverging_simulation_is_flagged():
    cfg = PAPER_SHEET
    sim = SheetSim(cfg, GraspLayout.corners(cfg), num_envs=2)
    acc = np.zeros((2, 4, 2))
    acc[1] = 1e4  # absurd acceleration in env 1 only
    diverged = sim.step(acc)
    assert diverged.tolist() == [False, True]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"nodal_mass": 0.0}, "nodal_mass"),
        ({"nodal_mass": -1.0}, "nodal_mass"),
        ({"stiffness": 0.0}, "stiffness"),
        ({"stiffness": float("nan")}, "stiffness"),
        ({"damping": -0.1}, "damping"),
        ({"grid": (1, 5)}, "grid"),
        ({"size": (0.0, 3.0)}, "size"),
    ],
)
def test_bad_material_raises(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SheetConfig(**kwargs)


def test_bad_grasp_layouts_raise():
    cfg = PAPER_SHEET
    with pytest.raises(ValueError, match="N >= 3"):
        SheetSim(cfg, GraspLayout.from_nodes([0, 76]))
    with pytest.raises(ValueError, match=r"nodes\[1\] = 77 must lie in \[0, 76\]"):
        SheetSim(cfg, GraspLayout.from_nodes([0, 77, 76]))
    # Three nodes of the same x = -1 edge: all on one side of the centre.
    with pytest.raises(ValueError, match="Proposition 1"):
        SheetSim(cfg, GraspLayout.from_nodes([cfg.node_index(0, 0), cfg.node_index(0, 5),
                                              cfg.node_index(0, 10)]))


def test_nan_inputs_raise():
    cfg = PAPER_SHEET
    sim = SheetSim(cfg, GraspLayout.corners(cfg))
    with pytest.raises(ValueError, match="gripper_accelerations must be finite"):
        sim.step(np.full((1, 4, 2), np.nan))
    with pytest.raises(ValueError, match=r"gripper_accelerations must have shape \(1, 4, 2\)"):
        sim.step(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="positions must be finite"):
        sim.reset(positions=np.array([[np.nan, 0.0]]))


COMPILED_CASES = [
    (SheetConfig(), "corners"),
    (SheetConfig(shear=False), "corners"),  # sags onto the floor: the contact branch
    (SheetConfig(stiffness=200.0, bending=True, air_drag=0.02), "paper_three"),
    (SheetConfig(size=(0.40, 0.55), grid=(5, 7), stiffness=10.0, damping=0.05,
                 nodal_mass=0.005, gripper_height=0.5), "paper_five"),
]


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize(("config", "layout"), COMPILED_CASES)
def test_compiled_physics_is_bit_identical_to_the_numpy_reference(config, layout):
    grasp = getattr(GraspLayout, layout)(config)
    sims = [SheetSim(config, grasp, num_envs=3, backend=b) for b in ("numpy", "numba")]
    rng = np.random.default_rng(7)
    positions, yaws = rng.uniform(-2, 2, (3, 2)), rng.uniform(-1, 1, 3)
    for sim in sims:
        sim.reset(positions, yaws)
    for step in range(25):
        acc = rng.uniform(-3.0, 3.0, (3, grasp.num_grippers, 2))
        for sim in sims:
            sim.step(acc)
        if step == 10:  # a partial reset in the middle
            for sim in sims:
                sim.reset(positions, yaws, env_mask=np.array([False, True, False]))
    ref, fast = (sim.get_state() for sim in sims)
    for key in ref:
        np.testing.assert_array_equal(fast[key], ref[key], err_msg=key)
    np.testing.assert_array_equal(sims[1].grasp_forces, sims[0].grasp_forces)
    assert sims[1].backend == "numba" and sims[0].backend == "numpy"


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_the_simd_groups_of_a_large_batch_are_bit_identical_to_the_numpy_reference():
    """B = 37: two full groups of 16 environments and a short one, every environment with
    its own material (substep counts from 5 to 19 in one group: the masks) and grasp; a
    masked step holds some of them mid-group."""
    rng = np.random.default_rng(11)
    b = 2 * kernels.LANE_WIDTH + 5
    sims = [SheetSim(PAPER_SHEET, GraspLayout.corners(PAPER_SHEET), num_envs=b, backend=k)
            for k in ("numpy", "numba")]
    shifted = GraspLayout.from_nodes((1, PAPER_SHEET.node_index(6, 1),
                                      PAPER_SHEET.node_index(5, 10), PAPER_SHEET.node_index(0, 9)))
    for i in range(b):
        config = replace(PAPER_SHEET, stiffness=float(rng.uniform(5.0, 120.0)),
                         nodal_mass=float(rng.uniform(0.01, 0.05)),
                         damping=float(rng.uniform(0.1, 1.0)))
        for sim in sims:
            sim.assign(i, config, shifted if i % 3 else GraspLayout.corners(PAPER_SHEET))
    assert np.ptp(sims[1].env_substeps) >= 8
    positions, yaws = rng.uniform(-2, 2, (b, 2)), rng.uniform(-1, 1, b)
    for sim in sims:
        sim.reset(positions, yaws)
    for step in range(12):
        acc = rng.uniform(-3.0, 3.0, (b, 4, 2))
        mask = rng.random(b) < 0.7 if step % 4 == 3 else None
        for sim in sims:
            sim.step(acc, env_mask=mask)
    ref, fast = (sim.get_state() for sim in sims)
    for key in ref:
        np.testing.assert_array_equal(fast[key], ref[key], err_msg=key)
    np.testing.assert_array_equal(sims[1].grasp_forces, sims[0].grasp_forces)


BACKENDS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(
    not kernels.AVAILABLE, reason="numba is not installed"))]


@pytest.mark.parametrize("backend", BACKENDS)
def test_each_environment_of_a_batch_may_have_its_own_material_and_grasp(backend):
    """A batch of three different sheets steps each exactly as a single sim of it."""
    base = PAPER_SHEET
    soft = replace(base, stiffness=15.0, nodal_mass=0.03)
    stiff = replace(base, stiffness=180.0, nodal_mass=0.02, damping=0.8)
    shifted = GraspLayout.from_nodes((1, base.node_index(6, 1), base.node_index(5, 10),
                                      base.node_index(0, 9)))
    corners = GraspLayout.corners(base)
    sheets = [(base, corners), (soft, shifted), (stiff, corners)]
    batch = SheetSim(base, GraspLayout.corners(base), num_envs=3, backend=backend)
    for i, (config, grasp) in enumerate(sheets):
        batch.assign(i, config, grasp)
    assert len(set(batch.env_substeps.tolist())) == 3  # three substep counts
    singles = [SheetSim(c, g, num_envs=1, backend=backend) for c, g in sheets]
    rng = np.random.default_rng(3)
    positions, yaws = rng.uniform(-2, 2, (3, 2)), rng.uniform(-1, 1, 3)
    batch.reset(positions, yaws)
    for i, sim in enumerate(singles):
        sim.reset(positions[i:i + 1], yaws[i:i + 1])
    for _ in range(20):
        acc = rng.uniform(-2.0, 2.0, (3, 4, 2))
        batch.step(acc)
        for i, sim in enumerate(singles):
            sim.step(acc[i:i + 1])
    for i, sim in enumerate(singles):
        np.testing.assert_array_equal(batch.nodes[i], sim.nodes[0])
        np.testing.assert_array_equal(batch.gripper_positions[i], sim.gripper_positions[0])
        np.testing.assert_array_equal(batch.grasp_forces[i], sim.grasp_forces[0])


def test_assign_refuses_what_cannot_share_a_batch():
    sim = SheetSim(PAPER_SHEET, GraspLayout.corners(PAPER_SHEET), num_envs=2)
    with pytest.raises(ValueError, match=r"config.grid must equal"):
        sim.assign(0, replace(PAPER_SHEET, grid=(5, 5)), GraspLayout.corners(PAPER_SHEET))
    with pytest.raises(ValueError, match="grippers"):
        sim.assign(0, PAPER_SHEET, GraspLayout.paper_three(PAPER_SHEET))
    with pytest.raises(ValueError, match=r"env must lie in \[0, 1\]"):
        sim.assign(2, PAPER_SHEET, GraspLayout.corners(PAPER_SHEET))


def test_physics_backend_is_checked():
    with pytest.raises(ValueError, match="backend"):
        SheetSim(PAPER_SHEET, GraspLayout.corners(PAPER_SHEET), backend="fortran")


def test_bench_rows_are_measured():
    from dbb_gym.bench import format_rows, physics_step_rates

    rows = physics_step_rates(batch_sizes=(1, 2), repeats=1)
    assert {row["batch"] for row in rows} == {1, 2}
    assert all(row["env_steps_per_s"] > 0 for row in rows)
    assert "physics step" in format_rows(rows)
