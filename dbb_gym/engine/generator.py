"""The ``random`` scenario: a seeded generator of transport tasks for learning.

Each draw keeps the paper's sheet (or, optionally, a random material) held at its four
corners (or, with ``team_sizes``, by a team of 3, 4 or 5 drawn per task, each in its
:data:`TEAM_GRASPS` layout) and places a start pose, a target and obstacles at random:

* travel distance ``6 + 6 d`` m in a random direction (d = ``difficulty`` in [0, 1]);
* target dimensions within ``+-20 d`` % of the rest sheet, target yaw within ``+-(pi/2) d``
  of the start yaw, start yaw uniform; with ``held_targets``, the target's d_x, d_y are
  instead the box of the sheet hanging still from its grasp stretched by that much
  (:func:`~dbb_gym.sim.sheet.held_dims`), a box the team can hold: a sheet shrunk in
  both dimensions bulges past its grippers, so that some of the plain draws (e.g. 0.93 x
  0.90 of the sheet) are boxes no formation holds;
* ``round(1 + 3 d)`` obstacles near the straight route (lateral offset below the sheet's
  half diagonal, so the route collides), each moving with probability ``d`` at a
  constant velocity up to ``0.05 + 0.1 d`` m/s; radii 0.2-0.6 m, safety margin 0.25-0.35 m;
* obstacles are rejected (redrawn) while their safety sphere reaches the start or the
  target box, moving ones over the whole duration.

Duration: the time the paper's nominal translation loop needs for the distance (about
15 s per metre) plus 60 s, capped at 240 s.

**Traps** (``traps``, the share of draws that are one; off by default): the obstacles
near the route are replaced by one of the layouts a shield that certifies each obstacle
alone, one step ahead, can be caught in (:data:`TRAP_KINDS`):

* ``"closing_gap"``: two obstacles start on either side of the route and move towards it,
  closing the way from both sides;
* ``"chaser"``: a static blocker on the route and an obstacle that follows the sheet from
  behind along the route;
* ``"crossing"``: two obstacles cross the route from opposite sides at different points.

Every trap obstacle moves at most :data:`TRAP_SPEED_MAX` (a third of the box's 0.5 m/s
speed limit, so that the box can always move away) and starts clear of the start box.
:func:`trap_obstacles` maps a parameter vector in ``[0, 1]^TRAP_PARAMETERS`` to a trap, and
:func:`trap_scenario` a vector in ``[0, 1]^TASK_PARAMETERS`` to a whole trap task (route,
start yaw, target and trap), so that a search (``dbb-gym falsify``,
:mod:`dbb_gym.analysis.falsify`) can move through the tasks the generator draws.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from dbb_gym import _validation as check
from dbb_gym.control.nominal import Target
from dbb_gym.scenarios import Scenario, preset
from dbb_gym.sim.obstacles import Obstacle
from dbb_gym.sim.sheet import (
    GraspLayout,
    SheetConfig,
    grasp_reach,
    held_dims,
    settled_rest_state,
)

#: The trap layouts of :class:`RandomScenarioGenerator` (module docstring).
TRAP_KINDS = ("closing_gap", "chaser", "crossing")
#: The task kinds of :func:`trap_scenario` and ``dbb-gym falsify``: the traps, and one
#: obstacle on the route (``"on_route"``: static, or moving along or across the route),
#: the task of the grasp adversaries (docs/safety.md). The generator draws traps only.
TASK_KINDS = (*TRAP_KINDS, "on_route")
#: Fastest trap obstacle (m/s): a third of the box's speed limit (``center_speed_max``).
TRAP_SPEED_MAX = 0.15
#: The default share of traps at difficulty 1 (:func:`default_trap_share`).
TRAP_SHARE_AT_HARDEST = 0.25
#: The grasp of a random task's team of N grippers (``RandomScenarioGenerator.team_sizes``).
#: Three hold two corners of a short side and the middle of the other: the paper's three
#: (``"three"``) let the 2 x 3 m sheet hang beyond the shield's d_z^max at every stretch
#: the deformation envelope allows, so no shielded task with it can succeed (the shield
#: refuses such a task; docs/beyond.md, "Teams of 3, 4 and 5").
TEAM_GRASPS = {3: "three-short", 4: "corners", 5: "five"}


def default_trap_share(difficulty: float) -> float:
    """Share of traps when ``traps`` is not given: 0 up to difficulty 0.75, then up to 1/4."""
    return TRAP_SHARE_AT_HARDEST * max(0.0, (float(difficulty) - 0.75) / 0.25)


#: Length of the parameter vector of :func:`trap_obstacles`.
TRAP_PARAMETERS = 6
#: Length of the parameter vector of :func:`trap_scenario`: the trap's, then heading,
#: start yaw, route length, target yaw and the target's two dimensions.
TASK_PARAMETERS = TRAP_PARAMETERS + 6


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
        traps: share in [0, 1] of the draws that are traps (module docstring); 0 draws
            none (the stream of tasks is then the one before traps existed); ``None``
            (default): :func:`default_trap_share` of the difficulty, none up to 0.75 and a
            quarter at 1, so that training at high difficulty meets them.
        trap_kinds: the trap layouts drawn (a non-empty subset of :data:`TRAP_KINDS`).
        team_sizes: the team sizes drawn, uniformly, one per task (a non-empty tuple of
            :data:`TEAM_GRASPS`' keys), each held in its layout; ``None`` (default): the
            base preset's grasp, no draw. An environment's spaces fix its team, so an
            environment takes one size (``(3,)``); several are for evaluation sets
            (:func:`dbb_gym.evaluation.evaluation_scenarios`).
        held_targets: the target's d_x, d_y are the held box of the drawn stretch
            (module docstring), each reachable by construction; the same draws as
            without, so starts, routes and obstacles stay. Costs a settle of the sheet
            per task (about 40 ms).
    """

    difficulty: float = 0.5
    base: str = "dynamic"
    random_material: bool = False
    random_grasp: bool = False
    traps: float | None = None
    trap_kinds: tuple[str, ...] = TRAP_KINDS
    team_sizes: tuple[int, ...] | None = None
    held_targets: bool = False

    def __post_init__(self) -> None:
        check.in_range("difficulty", self.difficulty, 0.0, 1.0)
        check.boolean("held_targets", self.held_targets)
        if self.traps is not None:
            check.in_range("traps", self.traps, 0.0, 1.0)
        kinds = self.trap_kinds
        if isinstance(kinds, str) or not kinds or any(k not in TRAP_KINDS for k in kinds):
            raise ValueError(f"trap_kinds must be a non-empty tuple of {TRAP_KINDS}, got "
                             f"{kinds!r}")
        object.__setattr__(self, "trap_kinds", tuple(kinds))
        sizes = self.team_sizes
        if sizes is not None:
            if isinstance(sizes, (str, int)) or not sizes or any(
                    isinstance(n, bool) or n not in TEAM_GRASPS for n in sizes):
                raise ValueError(f"team_sizes must be a non-empty tuple of {list(TEAM_GRASPS)}, "
                                 f"got {sizes!r}")
            sizes = tuple(int(n) for n in sizes)
            if self.random_grasp and sizes != (4,):
                raise ValueError("random_grasp moves the four corner grippers: it needs "
                                 f"team_sizes None or (4,), got {sizes!r}")
            object.__setattr__(self, "team_sizes", sizes)

    def __call__(self, rng: np.random.Generator) -> Scenario:
        """One random task."""
        d = self.difficulty
        base = preset(self.base)
        sizes = self.team_sizes
        if sizes is not None:  # a draw only when there is a choice: the stream stays
            size = sizes[int(rng.integers(len(sizes)))] if len(sizes) > 1 else sizes[0]
            base = base.replace(grasp=TEAM_GRASPS[size])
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
        dims = rest_dims[:2] * scale
        if self.held_targets:
            layout = replace(base, sheet=sheet, grasp=grasp).grasp_layout()
            dims = held_dims(sheet, layout, tuple(rest_dims[:2] * (scale - 1.0)))[:2]
        target = Target(position=tuple(goal), dims=(float(dims[0]), float(dims[1]),
                                                    rest_dims[2]),
                        yaw=float(start_yaw + rng.uniform(-np.pi / 2, np.pi / 2) * d))
        duration = float(min(60.0 + 15.0 * distance, 240.0))
        half_diag = 0.5 * float(np.hypot(*sheet.size))
        fields: dict[str, Any] = {"sheet": sheet, "grasp": grasp, "start_position": (0.0, 0.0),
                                  "start_yaw": start_yaw, "target": target,
                                  "duration": duration}
        share = self.trap_share
        if share > 0.0 and rng.uniform() < share:  # no draw when off
            kind = self.trap_kinds[int(rng.integers(len(self.trap_kinds)))]
            params = rng.uniform(0.0, 1.0, TRAP_PARAMETERS)
            task = replace(base, name=f"trap-{kind}", **fields)
            return task.replace(obstacles=trap_obstacles(kind, params, task))
        obstacles: list[Obstacle] = []
        for _ in range(int(round(1 + 3 * d))):
            for _attempt in range(100):
                candidate = self._obstacle(rng, start, goal, half_diag, sheet.gripper_height, d)
                if self._clear(candidate, start, goal, max(target.dims[:2]) / 2 + 0.1,
                               half_diag + 0.1, duration, obstacles):
                    obstacles.append(candidate)
                    break
        return replace(base, name="random", obstacles=tuple(obstacles), **fields)

    @property
    def trap_share(self) -> float:
        """The share of draws that are traps (``traps``, else :func:`default_trap_share`)."""
        return default_trap_share(self.difficulty) if self.traps is None else self.traps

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


def trap_obstacles(kind: str, params: Any, scenario: Scenario) -> tuple[Obstacle, ...]:
    """The obstacles of a trap of ``kind`` on ``scenario``'s route (module docstring).

    Args:
        kind: one of :data:`TASK_KINDS` (the generator draws :data:`TRAP_KINDS`).
        params: ``(TRAP_PARAMETERS,)`` in [0, 1]: where along the route, sizes, speeds
            (up to :data:`TRAP_SPEED_MAX`) and distances, each scaled to its range below.
        scenario: the task whose start, target and sheet place the trap.

    Returns:
        The trap's obstacles; each starts with its safety sphere at least 0.3 m clear of
        the sheet's start footprint (its half diagonal around the start).
    """
    check.one_of("kind", kind, TASK_KINDS)
    u = check.finite_array("params", params, (TRAP_PARAMETERS,))
    if np.any(u < 0.0) or np.any(u > 1.0):
        raise ValueError(f"params must lie in [0, 1], got {u.tolist()}")
    start = np.asarray(scenario.start_position, dtype=float)
    route = np.asarray(scenario.target.position, dtype=float) - start
    length = float(np.linalg.norm(route))
    if length < 1e-6:
        raise ValueError("a trap needs a route: the scenario's target is at its start")
    along_route = route / length
    normal = np.array([-along_route[1], along_route[0]])
    half_diag = 0.5 * float(np.hypot(*scenario.sheet.size))
    z = scenario.sheet.gripper_height - 0.5
    margin = 0.3

    def obstacle(xy: Any, radius: float, velocity: Any = (0.0, 0.0)) -> Obstacle:
        return Obstacle((float(xy[0]), float(xy[1]), z), radius, radius + margin,
                        velocity=(float(velocity[0]), float(velocity[1]), 0.0))

    radius = lambda x: float(0.2 + 0.4 * x)  # noqa: E731 - m, the random tasks' range
    speed = lambda x, low: float(low + (TRAP_SPEED_MAX - low) * x)  # noqa: E731 - m/s
    if kind == "on_route":  # 3-7 m ahead, within 1 m of the route, D = rho + 0.26 m
        r = float(0.3 + 0.3 * u[2])
        ahead = min(3.0 + 4.0 * u[0], length)
        xy = start + ahead * along_route + (2.0 * u[1] - 1.0) * normal
        moving = u[3] >= 1.0 / 3.0  # a third static, the rest up to TRAP_SPEED_MAX
        v = TRAP_SPEED_MAX * (1.5 * u[3] - 0.5) if moving else 0.0
        direction = normal if u[4] < 0.5 else -along_route  # across, or towards the start
        xy = xy - v * (ahead / 0.3) * direction * (u[4] < 0.5)  # crosses as the box passes
        return (Obstacle((float(xy[0]), float(xy[1]), float(1.0 + 0.4 * u[5])), r, r + 0.26,
                         velocity=(float(v * direction[0]), float(v * direction[1]), 0.0)),)
    if kind == "closing_gap":
        centre = start + (0.3 + 0.4 * u[0]) * route
        out = []
        for side, r in ((1.0, radius(u[1])), (-1.0, radius(u[2]))):
            offset = half_diag + r + margin + 0.5 + 2.5 * u[3]  # m from the route
            out.append(obstacle(centre + side * offset * normal, r,
                                -side * speed(u[4], 0.03) * normal))
        return tuple(out)
    if kind == "chaser":
        r_block, r_chase = radius(u[2]), radius(u[5])
        # On the route, its safety sphere clear of the start and (where the route is long
        # enough) of the target footprints.
        low = half_diag + r_block + margin + 0.3
        target_half_diag = 0.5 * float(np.hypot(*scenario.target.dims[:2]))
        high = max(length - (target_half_diag + r_block + margin + 0.2), low)
        block = (start + (low + (high - low) * u[0]) * along_route
                 + (u[1] - 0.5) * 0.6 * half_diag * normal)
        behind = half_diag + r_chase + margin + 1.0 + 2.0 * u[3]  # m behind the start
        return (obstacle(block, r_block),
                obstacle(start - behind * along_route, r_chase,
                         speed(u[4], 0.05) * along_route))
    out = []
    for side, where, r in ((1.0, 0.25 + 0.25 * u[0], radius(u[4])),
                           (-1.0, 0.5 + 0.25 * u[1], radius(u[5]))):
        offset = half_diag + r + margin + 1.0 + 4.0 * u[3]
        out.append(obstacle(start + where * route + side * offset * normal, r,
                            -side * speed(u[2], 0.05) * normal))
    return tuple(out)


def trap_scenario(kind: str, params: Any, base: str = "dynamic",
                  duration: float = 120.0) -> Scenario:
    """A trap task of ``kind`` from ``params`` in ``[0, 1]^TASK_PARAMETERS``.

    ``params[:TRAP_PARAMETERS]`` place the trap (:func:`trap_obstacles`); the rest set the
    route's heading (uniform over the circle), the start yaw (likewise), the route's length
    (6-12 m, the generator's range), the target yaw (within +-pi/2 of the start) and the
    target d_x, d_y (within +-20 % of the rest sheet), each as the generator draws them at
    difficulty 1. ``base``: the preset whose sheet, gains and filter the task uses.
    """
    check.one_of("kind", kind, TASK_KINDS)
    x = check.finite_array("params", params, (TASK_PARAMETERS,))
    if np.any(x < 0.0) or np.any(x > 1.0):
        raise ValueError(f"params must lie in [0, 1], got {x.tolist()}")
    check.positive("duration", duration)
    task = preset(base)
    heading, start_yaw, length, turn, sx, sy = x[TRAP_PARAMETERS:]
    heading, start_yaw = np.pi * (2.0 * heading - 1.0), float(np.pi * (2.0 * start_yaw - 1.0))
    goal = (6.0 + 6.0 * length) * np.array([np.cos(heading), np.sin(heading)])
    rest = (task.sheet.size[0], task.sheet.size[1], _rest_sag(task))
    target = Target(position=(float(goal[0]), float(goal[1])),
                    dims=(rest[0] * (0.8 + 0.4 * sx), rest[1] * (0.8 + 0.4 * sy), rest[2]),
                    yaw=float(start_yaw + np.pi / 2 * (2.0 * turn - 1.0)))
    task = replace(task, name=f"trap-{kind}", start_position=(0.0, 0.0), start_yaw=start_yaw,
                   target=target, duration=float(duration))
    return task.replace(obstacles=trap_obstacles(kind, x[:TRAP_PARAMETERS], task))


def _rest_sag(base: Scenario) -> float:
    """The base sheet's d_z hanging at rest from its grasp (m, to the centimetre).

    The tasks' target d_z (not steered): 0.95 m for the paper's 2 x 3 m sheet. A preset's
    own target d_z is the sag at *its* target d_x, d_y (1.18 m for the compressed V-C
    sheet), so it is not used here.
    """
    nodes = settled_rest_state(base.sheet, base.grasp_layout())
    return round(float(np.ptp(nodes[:, 2])), 2)
