"""The ``random`` scenario: a seeded generator of transport tasks for learning.

Each draw keeps the paper's sheet (or, optionally, a random material) held at its four
corners and places a start pose, a target and obstacles at random:

* travel distance ``6 + 6 d`` m in a random direction (d = ``difficulty`` in [0, 1]);
* target dimensions within ``+-20 d`` % of the rest sheet, target yaw within ``+-(pi/2) d``
  of the start yaw, start yaw uniform;
* ``round(1 + 3 d)`` obstacles near the straight route (lateral offset below the sheet's
  half diagonal, so the route collides), each moving with probability ``d`` at a
  constant velocity up to ``0.05 + 0.1 d`` m/s; radii 0.2-0.6 m, safety margin 0.25-0.35 m;
* obstacles are rejected (redrawn) while their safety sphere reaches the start or the
  target box, moving ones over the whole duration.

Duration: the time the paper's nominal translation loop needs for the distance (about
15 s per metre) plus 60 s, capped at 240 s.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import numpy as np

from dbb_gym import _validation as check
from dbb_gym.control.nominal import Target
from dbb_gym.scenarios import Scenario, preset
from dbb_gym.sim.obstacles import Obstacle
from dbb_gym.sim.sheet import GraspLayout, SheetConfig, grasp_reach, settled_rest_state


@dataclass(frozen=True)
class RandomScenarioGenerator:
    """Draws :class:`Scenario` objects from a generator (see the module docstring).

    Attributes:
        difficulty: in [0, 1]: distance, obstacle count, share of moving obstacles, speed,
            and target changes all grow with it.
        base: preset whose sheet, gains and filter the tasks use.
        random_material: also draw stiffness in [15, 200] N/m and nodal mass within
            +-30 % (in a vector env each sub-environment draws its own).
        random_grasp: also draw the four grasp nodes, each up to two nodes along the edges
            from its corner (checked against Proposition 1).
    """

    difficulty: float = 0.5
    base: str = "dynamic"
    random_material: bool = False
    random_grasp: bool = False

    def __post_init__(self) -> None:
        check.in_range("difficulty", self.difficulty, 0.0, 1.0)

    def __call__(self, rng: np.random.Generator) -> Scenario:
        """One random task."""
        d = self.difficulty
        base = preset(self.base)
        sheet = base.sheet
        if self.random_material:
            sheet = replace(sheet, stiffness=float(rng.uniform(15.0, 200.0)),
                            nodal_mass=float(sheet.nodal_mass * rng.uniform(0.7, 1.3)))
        grasp = base.grasp
        if self.random_grasp:
            options = self._grasp_options(sheet)
            grasp = tuple(corner[int(rng.integers(2))][int(rng.integers(0, 3))]
                          for corner in options)
        rest_dims = np.array([sheet.size[0], sheet.size[1], _rest_sag(base)])
        start_yaw = float(rng.uniform(-np.pi, np.pi))
        heading = rng.uniform(-np.pi, np.pi)
        distance = 6.0 + 6.0 * d
        start = np.zeros(2)
        goal = start + distance * np.array([np.cos(heading), np.sin(heading)])
        scale = 1.0 + rng.uniform(-0.2, 0.2, size=2) * d
        target = Target(position=tuple(goal), dims=(rest_dims[0] * scale[0],
                                                    rest_dims[1] * scale[1], rest_dims[2]),
                        yaw=float(start_yaw + rng.uniform(-np.pi / 2, np.pi / 2) * d))
        duration = float(min(60.0 + 15.0 * distance, 240.0))
        half_diag = 0.5 * float(np.hypot(*sheet.size))
        obstacles: list[Obstacle] = []
        for _ in range(int(round(1 + 3 * d))):
            for _attempt in range(100):
                candidate = self._obstacle(rng, start, goal, half_diag, sheet.gripper_height, d)
                if self._clear(candidate, start, goal, max(target.dims[:2]) / 2 + 0.1,
                               half_diag + 0.1, duration, obstacles):
                    obstacles.append(candidate)
                    break
        return replace(base, name="random", sheet=sheet, grasp=grasp, start_position=(0.0, 0.0),
                       start_yaw=start_yaw, target=target, obstacles=tuple(obstacles),
                       duration=duration)

    @staticmethod
    def _grasp_options(sheet: SheetConfig) -> list[list[list[int]]]:
        """Per corner, ``[along y, along x][shift]``: the node ``shift`` (0-2) nodes away."""
        nx, ny = sheet.grid
        corners = [(0, 0, 1, 1), (nx - 1, 0, -1, 1), (nx - 1, ny - 1, -1, -1),
                   (0, ny - 1, 1, -1)]
        clamp = lambda j, n: min(max(j, 0), n - 1)  # noqa: E731
        return [[[sheet.node_index(ix, clamp(iy + sy * k, ny)) for k in range(3)],
                 [sheet.node_index(clamp(ix + sx * k, nx), iy) for k in range(3)]]
                for ix, iy, sx, sy in corners]

    def largest_reach(self) -> float:
        """Largest rest distance (m) of a gripper from its grasp centroid, over the layouts."""
        base = preset(self.base)
        if not self.random_grasp:
            return grasp_reach(base.sheet, base.grasp_layout())
        options = [sorted({n for axis in corner for n in axis})
                   for corner in self._grasp_options(base.sheet)]
        return max(grasp_reach(base.sheet, GraspLayout.from_nodes(nodes))
                   for nodes in itertools.product(*options))

    @staticmethod
    def _obstacle(rng: np.random.Generator, start: np.ndarray, goal: np.ndarray,
                  half_diag: float, height: float, d: float) -> Obstacle:
        along = rng.uniform(0.3, 0.7)
        route = goal - start
        normal = np.array([-route[1], route[0]]) / np.linalg.norm(route)
        xy = start + along * route + rng.uniform(-0.8, 0.8) * half_diag * normal
        radius = float(rng.uniform(0.2, 0.6))
        margin = float(rng.uniform(0.25, 0.35))
        z = float(height - rng.uniform(0.3, 0.7))
        velocity = (0.0, 0.0, 0.0)
        if rng.uniform() < d:
            angle = rng.uniform(-np.pi, np.pi)
            speed = rng.uniform(0.02, 0.05 + 0.1 * d)
            velocity = (float(speed * np.cos(angle)), float(speed * np.sin(angle)), 0.0)
        return Obstacle((float(xy[0]), float(xy[1]), z), radius, radius + margin,
                        velocity=velocity)

    @staticmethod
    def _clear(o: Obstacle, start: np.ndarray, goal: np.ndarray, goal_radius: float,
               start_radius: float, duration: float, others: list[Obstacle]) -> bool:
        """True if the obstacle's safety sphere keeps off the start and target boxes."""
        t = np.linspace(0.0, duration, 25)
        pos, _ = o.state_at(t)
        to_start = np.linalg.norm(pos[:, :2] - start, axis=1).min()
        to_goal = np.linalg.norm(pos[:, :2] - goal, axis=1).min()
        if to_start < start_radius + o.safety_distance + 0.3:
            return False
        if to_goal < goal_radius * np.sqrt(2) + o.safety_distance + 0.2:
            return False
        for other in others:  # keep a gap the sheet can pass through, at t = 0
            gap = np.linalg.norm(np.subtract(o.position[:2], other.position[:2]))
            if gap < o.safety_distance + other.safety_distance:
                return False
        return True


def _rest_sag(base: Scenario) -> float:
    """The base sheet's d_z hanging at rest from its grasp (m, to the centimetre).

    The tasks' target d_z (not steered): 0.95 m for the paper's 2 x 3 m sheet. A preset's
    own target d_z is the sag at *its* target d_x, d_y (1.18 m for the compressed V-C
    sheet), so it is not used here.
    """
    nodes = settled_rest_state(base.sheet, base.grasp_layout())
    return round(float(np.ptp(nodes[:, 2])), 2)
