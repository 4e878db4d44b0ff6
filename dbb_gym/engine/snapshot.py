"""What one measured state of the batch implies, computed at most once.

A step needs the obstacles' positions, the sensing test, the target errors and the affine
map of eq. (9) in several places: the shield, the reward, the observation, ``info`` and
the PettingZoo agent view. :class:`StepSnapshot` computes each on first use and keeps it
until the state changes (the task batch starts a new snapshot on every step and reset).
"""

from __future__ import annotations

from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from dbb_gym.cbf.filter import GraspEnvelope
from dbb_gym.control.nominal import errors
from dbb_gym.model import kernels as compiled
from dbb_gym.model.dbb import gripper_map, rotation_2d

if TYPE_CHECKING:
    from dbb_gym.engine.plant import TransportCore


class StepSnapshot:
    """Derived quantities of the plant's current state (each ``(B, ...)``, lazily).

    Args:
        core: the plant, read when a quantity is first asked for.
    """

    def __init__(self, core: TransportCore) -> None:
        self.core = core

    @cached_property
    def rotation(self) -> NDArray[np.float64]:
        """R(theta) ``(B, 2, 2)`` of the measured yaw (eq. 11)."""
        return rotation_2d(self.core.state.yaw)

    @cached_property
    def obstacles(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Obstacle centres and velocities ``(B, K, 3)`` at the current time."""
        return self.core.obstacles.states(self.core.time)

    @cached_property
    def sensed_by_gripper(self) -> NDArray[np.bool_]:
        """``(B, N, K)`` obstacles within each gripper's own sensing range."""
        core = self.core
        return core.obstacles.sensed_by_gripper(self.obstacles[0], core.sim.gripper_positions,
                                                core.scenario.sheet.gripper_height)

    @cached_property
    def sensed(self) -> NDArray[np.bool_]:
        """``(B, K)`` obstacles within the sensing range of some gripper."""
        return np.asarray(self.sensed_by_gripper.any(axis=1))

    @cached_property
    def errors(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """e_c ``(B, 2)``, e_d ``(B, 3)`` and e_theta ``(B,)`` of eqs. (1)-(3)."""
        return errors(self.core.state, self.core.targets)

    @cached_property
    def error_norms(self) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                   NDArray[np.float64]]:
        """``|e_c|`` (m), ``max |e_d|`` over x, y (m) and e_theta (rad), each ``(B,)``."""
        e_c, e_d, e_theta = self.errors
        return np.linalg.norm(e_c, axis=1), np.max(np.abs(e_d[:, :2]), axis=1), e_theta

    @cached_property
    def grasp_envelope(self) -> GraspEnvelope:
        """The grasp the deformation limits hold on: its spread, in the sheet's units.

        :meth:`~dbb_gym.engine.plant.TransportCore.grasp_spread` times each environment's
        :func:`~dbb_gym.engine.plant.envelope_gain` (1 for the named grasps), with its rate
        (the shield's d_x, d_y rows and the ``overstretch`` / ``fold`` costs read it).
        """
        gain = self.core.envelope_gains
        spread, rate = self.core.grasp_spread()
        return GraspEnvelope(gain * spread, gain * rate, gain)

    @cached_property
    def clearances(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Mesh clearances from the radii and from the safety distances ``(B,)`` (m)."""
        return self.core.clearances(self.obstacles[0])

    @cached_property
    def gripper_map(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Eq. (9) with the formation keeping: gripper accelerations ``= G u + f``.

        ``G (B, 2N, 5)``, ``f (B, 2N)``, at the measured state (what the plant applies).
        """
        core, st = self.core, self.core.state
        if compiled.ENABLED:
            return compiled.gripper_map(core.grippers_measured, core.sim.gripper_velocities,
                                        st.center, st.center_rate, st.yaw, st.yaw_rate,
                                        core.shape_projectors, core.formation_gain)
        G, f = gripper_map(core.grippers_measured, core.sim.gripper_velocities, st.center,
                           st.center_rate, st.yaw, st.yaw_rate)
        if core.formation_gain > 0.0:
            f = f + core.formation_correction().reshape(f.shape)
        return G, f

    @cached_property
    def gripper_map_inverse(self) -> NDArray[np.float64]:
        """``G^+ (B, 5, 2N)``, the pseudo-inverse of eq. (9)'s map.

        The box input a joint gripper acceleration commands, ``u = G^+ (a - f)`` (least
        squares).
        """
        return np.asarray(np.linalg.pinv(self.gripper_map[0]), dtype=np.float64)
