"""Scenario presets of the paper's Section V and their validated dict form.

A :class:`Scenario` bundles everything one transport task needs: the sheet, the grasp
layout, start pose, target configuration, obstacles and sensing range, the nominal gains,
the CBF-QP parameters, the robots' model and the run's duration. Presets:

``static``     V-B: 2 x 3 m sheet, [0, 0] -> [12, 5], keep d and theta, 3 static obstacles.
``dynamic``    V-C: same sheet, [0, 0] -> [12, 5], d_x +20 %, d_y -20 %, theta -> 0,
               2 moving and 1 static obstacle.
``realistic``  V-D: 0.40 x 0.55 m cloth on unicycle robots (look-ahead point, 0.05 m/s
               saturation, 0.01 m position noise), bottom-left -> top-right,
               d_x, d_y +20 %, one static robot as obstacle.

The paper gives no obstacle coordinates: these are placed so that the straight route
from start to target collides (``dbb-gym reproduce static --no-shield`` shows it) and, for
V-C, so that the paper's timeline holds (obstacles out of range after ~80 s, the second
obstacle's pass at 55-60 s). Target d_z is not steered (the paper steers d_x, d_y): each
preset's is the sag the sheet settles to at the target d_x, d_y (tests/test_reproduce.py
measures it), so that e_dz measures hysteresis only.
Margins: every obstacle's physical radius is smaller than its safety distance D_j by at
least the virtual points' spacing (about 0.2 m for L = 488 on the 2 x 3 x 1 m box,
0.05 m for L = 152 on the cloth) plus a few centimetres for the model's prediction
error, so keeping the box faces at D_j keeps the mesh out (docs/design.md §7).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dbb_gym import _validation as check
from dbb_gym.cbf.filter import FilterConfig, SafetyLimits
from dbb_gym.cbf.rows import ClassK
from dbb_gym.control.nominal import GAIN_PRESETS, NominalGains, Target
from dbb_gym.model.bbox import YAW_METHODS
from dbb_gym.sim.obstacles import Obstacle
from dbb_gym.sim.sheet import GraspLayout, SheetConfig

GRASP_LAYOUTS = ("corners", "three", "five", "three-short")
#: Control periods (s) the DBB model and the CBF-QP serve. Both hold one input for one
#: period and certify the next state only; from 0.4 s the closed loop of the ``dynamic``
#: preset diverges within 60 s, while 0.2 and 0.3 s stay safe on every preset under random
#: and nominal actions (120 s each). The upper end keeps a factor 2 from the divergence;
#: at the lower end, 1 ms (checked on ``static`` and ``realistic``), an episode second is
#: already 1000 steps.
CONTROL_DT_RANGE = (0.001, 0.2)


def control_period(name: str, value: Any) -> float:
    """``value`` as a control period (s) within :data:`CONTROL_DT_RANGE`, else raise."""
    value = check.number(name, value)
    low, high = CONTROL_DT_RANGE
    if not low <= value <= high:
        raise ValueError(f"{name} must lie in [{low}, {high}] s (the DBB model and the CBF-QP "
                         f"certify one control period ahead; longer periods let the closed "
                         f"loop diverge), got {value!r}")
    return value


@dataclass(frozen=True)
class RobotModel:
    """How the robots realise the grippers' accelerations.

    Attributes:
        kind: ``"double_integrator"`` (the paper's model) or ``"unicycle"`` (V-D).
        lookahead: unicycle look-ahead distance l of the near-identity diffeomorphism (m).
        max_speed: unicycle linear speed saturation (m/s); ``inf`` = none.
        position_noise: amplitude of uniform noise on measured positions (m).
    """

    kind: str = "double_integrator"
    lookahead: float = 0.05
    max_speed: float = float("inf")
    position_noise: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("double_integrator", "unicycle"):
            raise ValueError(f"robot.kind must be 'double_integrator' or 'unicycle', "
                             f"got {self.kind!r}")
        check.positive("robot.lookahead", self.lookahead)
        if not self.max_speed > 0:
            raise ValueError(f"robot.max_speed must be > 0, got {self.max_speed!r}")
        check.non_negative("robot.position_noise", self.position_noise)


@dataclass(frozen=True)
class Scenario:
    """One transport task (see the module docstring).

    Attributes:
        name: label.
        sheet: material and geometry of the simulated sheet.
        grasp: ``"corners"``, ``"three"`` (the paper's), ``"five"``, ``"three-short"``
            (:meth:`~dbb_gym.sim.sheet.GraspLayout.three_short`) or a tuple of node indices.
        start_position: ``(2,)`` planar position of the sheet's grid centre at t = 0 (m).
        start_yaw: yaw of the sheet's x side at t = 0 (rad).
        target: target configuration (eqs. 1-3).
        obstacles: spherical obstacles.
        sensing_range: R (m).
        gains: nominal PD gains (eqs. 15-17).
        filter: CBF-QP parameters.
        robot: how the robots move.
        duration: episode length (s).
        control_dt: control period (s).
        yaw_method: bounding-box yaw estimator.
        rate_time_constant: low-pass time constant applied to the finite-difference rates
            of eqs. (6), (8) before the controllers use them (s); 0 = raw differences.
        rate_source: ``"mesh"``: c' and d' are the finite differences of the mesh's box
            (eqs. 6, 8, the paper); ``"grasp"``: theta', c'_xy, d'_x and d'_y come from
            the robots' own velocities (:func:`dbb_gym.engine.plant.grasp_rates`), which
            keeps the sheet's swing and the position noise out of the rates
            (docs/design.md §11); d'_z stays the mesh's finite difference.
        identification_samples: S of the O1-maximising design used to identify J.
        seed: seed of the identification design and of measurement noise.
    """

    name: str
    sheet: SheetConfig
    target: Target
    grasp: str | tuple[int, ...] = "corners"
    start_position: tuple[float, float] = (0.0, 0.0)
    start_yaw: float = 0.0
    obstacles: tuple[Obstacle, ...] = ()
    sensing_range: float = 4.0
    gains: NominalGains = field(default_factory=NominalGains)
    filter: FilterConfig = field(default_factory=FilterConfig)
    robot: RobotModel = field(default_factory=RobotModel)
    duration: float = 200.0
    control_dt: float = 0.05
    yaw_method: str = "grasp"
    rate_time_constant: float = 0.0
    rate_source: str = "mesh"
    identification_samples: int = 7
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.grasp, str):
            if self.grasp not in GRASP_LAYOUTS:
                raise ValueError(f"grasp must be one of {GRASP_LAYOUTS} or node indices, "
                                 f"got {self.grasp!r}")
        else:
            object.__setattr__(self, "grasp", tuple(
                check.integer_at_least(f"grasp[{i}]", n, 0) for i, n in enumerate(self.grasp)))
        self.grasp_layout().validate(self.sheet)
        object.__setattr__(self, "start_position", tuple(
            check.finite_array("start_position", self.start_position, (2,)).tolist()))
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        object.__setattr__(self, "start_yaw", float(check.finite_array("start_yaw",
                                                                       self.start_yaw, ())))
        self._refuse_impossible()
        check.positive("sensing_range", self.sensing_range)
        check.positive("duration", self.duration)
        control_period("control_dt", self.control_dt)
        check.non_negative("rate_time_constant", self.rate_time_constant)
        check.integer_at_least("identification_samples", self.identification_samples, 3)
        if self.rate_source not in ("mesh", "grasp"):
            raise ValueError(f"rate_source must be 'mesh' or 'grasp', "
                             f"got {self.rate_source!r}")
        if self.yaw_method not in YAW_METHODS:
            raise ValueError(f"yaw_method must be one of {YAW_METHODS}, got {self.yaw_method!r}")

    def _refuse_impossible(self) -> None:
        """Refuse scenarios that cannot work.

        An obstacle inside the sheet's start volume (the episode would start in
        collision); target dims outside the filter's limits (the shield never lets the box
        reach them).
        """
        c, s = np.cos(self.start_yaw), np.sin(self.start_yaw)
        half = np.asarray(self.sheet.size) / 2.0
        for k, o in enumerate(self.obstacles):
            if not isinstance(o, Obstacle):
                raise ValueError(f"obstacles[{k}] must be an Obstacle, got {type(o).__name__}")
            rel = np.asarray(o.position[:2]) - np.asarray(self.start_position)
            local = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]])
            gap_xy = np.maximum(np.abs(local) - half, 0.0)  # to the sheet's footprint
            z = o.position[2]
            gap_z = max(-z, z - self.sheet.gripper_height, 0.0)  # floor to grippers
            if float(np.sqrt(gap_xy @ gap_xy + gap_z * gap_z)) < o.radius:
                raise ValueError(
                    f"obstacles[{k}] (centre {list(o.position)}, radius {o.radius}) reaches "
                    "into the sheet's start volume (its footprint at start_position, "
                    "start_yaw, from the floor to the grippers): the episode would start "
                    "in collision")
        lim = self.filter.limits
        dims = np.asarray(self.target.dims)
        if np.any(dims < np.asarray(lim.dims_min)) or np.any(dims > np.asarray(lim.dims_max)):
            raise ValueError(f"target.dims {dims.tolist()} must lie within the filter's "
                             f"limits [{list(lim.dims_min)}, {list(lim.dims_max)}] "
                             "(filter.limits.dims_min, dims_max): the shield would "
                             "never let the box reach it")

    def grasp_layout(self) -> GraspLayout:
        """The grasp layout on this scenario's sheet."""
        if isinstance(self.grasp, str):
            factory = {"corners": GraspLayout.corners, "three": GraspLayout.paper_three,
                       "five": GraspLayout.paper_five,
                       "three-short": GraspLayout.three_short}[self.grasp]
            return factory(self.sheet)
        return GraspLayout.from_nodes(self.grasp)

    @property
    def num_steps(self) -> int:
        """Control steps in :attr:`duration`."""
        return int(round(self.duration / self.control_dt))

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    # ---------------------------------------------------------------- dict form
    def to_dict(self) -> dict[str, Any]:
        """Plain (JSON/YAML-serialisable) form; :func:`scenario_from_dict` inverts it."""
        out = dataclasses.asdict(self)
        out["grasp"] = self.grasp if isinstance(self.grasp, str) else list(self.grasp)
        return _jsonable(out)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


def _build(cls: type, data: Any, where: str) -> Any:
    """Instantiate a (nested) frozen dataclass from a dict, rejecting unknown keys."""
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown key(s) in {where}: {unknown}; allowed: {sorted(fields)}")
    nested = {"sheet": SheetConfig, "target": Target, "gains": NominalGains,
              "filter": FilterConfig, "robot": RobotModel, "limits": SafetyLimits,
              "class_k": ClassK}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key in nested and not isinstance(value, nested[key]):
            value = _build(nested[key], value, f"{where}.{key}")
        elif key == "obstacles":
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"{where}.obstacles must be a list of obstacles, got "
                                 f"{type(value).__name__}")
            value = tuple(_build(Obstacle, o, f"{where}.obstacles[{i}]")
                          for i, o in enumerate(value))
        elif isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:  # missing required fields, bad values
        raise ValueError(f"{where}: {err}") from None


def scenario_from_dict(data: dict[str, Any]) -> Scenario:
    """Build a :class:`Scenario` from its dict form (``base`` names a preset to override).

    Unknown keys and bad values raise ``ValueError`` naming the key.
    """
    if not isinstance(data, dict):
        raise ValueError(f"scenario must be a mapping, got {type(data).__name__}")
    data = dict(data)
    base = data.pop("base", None)
    if base is not None:
        merged = preset(base).to_dict()
        for key, value in data.items():
            if key in merged and isinstance(merged[key], dict) and isinstance(value, dict):
                merged[key] = {**merged[key], **value}
            else:
                merged[key] = value
        data = merged
    return _build(Scenario, data, "scenario")


def load_scenario(path: str | Path) -> Scenario:
    """A scenario from a JSON or YAML file holding its dict form (``base`` allowed)."""
    path = Path(path)
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    elif path.suffix == ".json":
        import json

        data = json.loads(text)
    else:
        raise ValueError(f"scenario file must end in .json, .yaml or .yml, got {path.name!r}")
    return scenario_from_dict(data)


# ---------------------------------------------------------------- presets
PAPER_SHEET = SheetConfig()
#: V-D's cloth. The paper gives only its size; the material is ours, scaled from the paper
#: sheet so that the static sag per spring, m g / (k h), is alike (0.049 here with the 0.1 m
#: spacing, 0.041 for the paper sheet's 20 N/m, 0.025 kg, 0.3 m).
CLOTH = SheetConfig(size=(0.40, 0.55), grid=(5, 7), stiffness=10.0, damping=0.05,
                    nodal_mass=0.005, gripper_height=0.5)


def _static() -> Scenario:
    return Scenario(
        name="static",
        sheet=PAPER_SHEET,
        target=Target(position=(12.0, 5.0), dims=(2.0, 3.0, 0.95), yaw=0.0),
        obstacles=(
            # On the straight route y = 5 x / 12, slightly off it so the detour side is set.
            Obstacle((3.6, 1.3, 1.2), radius=0.30, safety_distance=0.55),
            Obstacle((7.0, 3.2, 1.2), radius=0.60, safety_distance=0.95),
            Obstacle((9.8, 3.9, 1.2), radius=0.40, safety_distance=0.65),
        ),
        sensing_range=4.0,
        gains=GAIN_PRESETS["static"],
        filter=FilterConfig(alpha=10.0, class_k=ClassK("linear", 0.5), limit_horizon=0.5),
        rate_source="grasp",
        duration=300.0,
    )


def _dynamic() -> Scenario:
    return Scenario(
        name="dynamic",
        sheet=PAPER_SHEET,
        start_yaw=np.pi / 6,
        target=Target(position=(12.0, 5.0), dims=(2.4, 2.4, 1.18), yaw=0.0),
        obstacles=(
            # Crosses the route from below while the sheet passes x ~ 4.5 m (t ~ 15-30 s).
            Obstacle((4.5, -3.0, 1.2), radius=0.30, safety_distance=0.55,
                     velocity=(0.0, 0.12, 0.0)),
            # Comes from beyond the target, across the sheet's front at t ~ 55-60 s (the
            # paper's "small bounces ... when the second obstacle approaches"), and away.
            Obstacle((21.3, 17.0, 1.2), radius=0.60, safety_distance=0.95,
                     velocity=(-0.18, -0.24, 0.0)),
            # Below the route, passed by t ~ 40 s: out of every robot's range R by t ~ 80 s
            # (the paper's robots stop detecting obstacles at t = 84 s).
            Obstacle((5.4, 1.2, 1.2), radius=0.40, safety_distance=0.65),
        ),
        gains=GAIN_PRESETS["dynamic"],
        filter=FilterConfig(alpha=15.0, class_k=ClassK("linear", 0.5), limit_horizon=0.5),
        rate_source="grasp",
        duration=300.0,
    )


def _realistic() -> Scenario:
    return Scenario(
        name="realistic",
        sheet=CLOTH,
        start_position=(0.0, 0.0),
        target=Target(position=(1.5, 1.2), dims=(0.48, 0.66, 0.10), yaw=0.0),
        # Between start and target, 0.3 m to the right of the straight route (on it, the
        # box slid along it for 100+ s: docs/design.md §10).
        obstacles=(Obstacle((0.94, 0.37, 0.45), radius=0.07, safety_distance=0.14),),
        sensing_range=5.0,
        gains=GAIN_PRESETS["realistic"],
        filter=FilterConfig(
            alpha=0.05, class_k=ClassK("cubic", 5000.0), weights=(0.2,) * 5,
            limits=SafetyLimits(dims_max=(0.6, 0.9, 1.0), dims_min=(0.15, 0.15, 0.01),
                                yaw_rate_max=1.8, center_speed_max=0.05),
            num_points=152, box_dims=(0.4, 0.55, 0.1),
        ),
        robot=RobotModel(kind="unicycle", lookahead=0.05, max_speed=0.05, position_noise=0.01),
        rate_source="grasp",
        duration=500.0,
    )


_PRESETS = {"static": _static, "dynamic": _dynamic, "realistic": _realistic}
PRESET_NAMES = tuple(_PRESETS)


def preset(name: str) -> Scenario:
    """A named scenario preset (see the module docstring)."""
    if name not in _PRESETS:
        raise ValueError(f"scenario preset must be one of {PRESET_NAMES}, got {name!r}")
    return _PRESETS[name]()
