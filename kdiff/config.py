"""Resolved configurations and the named presets.

A :class:`Config` bundles everything a rollout needs besides the scenario: the
robot (:class:`kdiff.model.robot.RobotParams`), its sensors
(:class:`kdiff.model.sensors.SensorLayout`), both controllers
(:class:`kdiff.model.controllers.ControllerParams`) and the episode settings
(:class:`SimParams`). It is a pytree: any numeric leaf can be differentiated,
swept or vmapped; the static fields (step budget, integrator, gate) are not.

Presets (``kdiff.preset(name, sensor=...)``):

- ``"paper"``: section 4 of the paper. The robot is a particle (radius 0), the
  three sensors sit at its centre, a collision is the centre entering a square.
- ``"khepera"``: the real Khepera II body (35 mm radius); the sensors are on
  the rim and a collision is the body touching a square.

``sensor`` is ``"short"`` (50 mm on every ray, the robot's own IR range) or
``"long"`` (a front ray of 300 mm, the paper's added sensor). The ray layout is
the paper's three rays (left/front/right at +30/0/-30 deg) for ``paper`` and
the Khepera II's eight IR directions, grouped into the same three inputs, for
``khepera``: a 70 mm body needs its side sensors to pass an obstacle.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kdiff import validate as validate_mod
from kdiff.model import controllers, fuzzy, learnable, partitions, sensors
from kdiff.model.robot import RobotParams
from kdiff.pytree import pytree_dataclass, static_field

PRESETS = ("paper", "khepera")
SENSORS = ("short", "long")
LAYOUTS = ("three", "ir8")
KHEPERA_RADIUS_MM = 35.0
SHORT_RANGE_MM = 50.0
LONG_RANGE_MM = 300.0


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class SimParams:
    """Episode settings.

    Attributes:
        goal_tolerance_mm: the target counts as reached within this distance.
        max_steps: step budget of a rollout (static; the scan length).
        time_of_impact: the move that arrives counts in the path length only
            up to the tolerance circle (static; default False, today's
            behaviour: the whole last step). Its gradient contract is in
            :mod:`kdiff.sim`.
    """

    goal_tolerance_mm: float = 2.0
    max_steps: int = static_field(1200)
    time_of_impact: bool = static_field(False)

    def __post_init__(self):
        # The static fields are never tracers: check them on every rebuild.
        validate_mod.integer(
            "SimParams.max_steps", self.max_steps, 1, validate_mod.MAX_STEPS
        )
        if not isinstance(self.time_of_impact, bool):
            raise ValueError(
                f"SimParams.time_of_impact must be a bool, got {self.time_of_impact!r}"
            )


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class Config:
    """The whole resolved configuration of a simulation."""

    robot: RobotParams
    sensors: sensors.SensorLayout
    controller: controllers.ControllerParams
    sim: SimParams
    preset: str = static_field("paper")
    sensor: str = static_field("short")


def preset(
    name: str = "paper",
    sensor: str = "short",
    *,
    layout: str | None = None,
    gate: str = "hard",
    integrator: str = "paper",
    dt_s: float = 0.05,
    max_steps: int = 1200,
    goal_tolerance_mm: float = 2.0,
    sets_per_input: int = 3,
) -> Config:
    """A named, fully resolved configuration (what the CLI prints).

    Args:
        name: ``"paper"`` (particle robot) or ``"khepera"`` (35 mm body).
        sensor: ``"short"`` (50 mm) or ``"long"`` (front ray 300 mm).
        layout: ``"three"`` (the paper's three rays) or ``"ir8"`` (the
            Khepera II's eight IR directions); default three for ``paper``,
            ir8 for ``khepera``.
        gate: controller switch, ``"hard"``, ``"smooth"`` or
            ``"straight_through"`` (:mod:`kdiff.model.controllers`).
        integrator: ``"paper"`` or ``"arc"``.
        dt_s: sample period T in seconds, in
            :data:`kdiff.validate.DT_RANGE_S` ([0.01, 1] s).
        max_steps: rollout step budget, in [1, :data:`kdiff.validate.MAX_STEPS`].
        goal_tolerance_mm: reach tolerance, > 0 and at most the span of the
            coordinate range.
        sets_per_input: Gaussian memberships per input of both controllers,
            one of :data:`kdiff.model.partitions.SETS_PER_INPUT`; 3 is the
            paper's; 5 and 7 start from the 3-set controller's surface, their
            conclusions fitted by least squares
            (:func:`kdiff.model.partitions.finer_controller`).

    Numbers may be Python, NumPy or JAX scalars of any width
    (:mod:`kdiff.validate`); bools and strings are rejected by name.
    """
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {name!r}")
    if sensor not in SENSORS:
        raise ValueError(f"sensor must be one of {SENSORS}, got {sensor!r}")
    dt_s = validate_mod.number("dt_s", dt_s, *validate_mod.DT_RANGE_S, unit="s")
    goal_tolerance_mm = validate_mod.number(
        "goal_tolerance_mm",
        goal_tolerance_mm,
        0.0,
        2 * validate_mod.COORD_LIMIT_MM,
        low_open=True,
        unit="mm",
    )
    max_steps = validate_mod.integer("max_steps", max_steps, 1, validate_mod.MAX_STEPS)
    radius = KHEPERA_RADIUS_MM if name == "khepera" else 0.0
    robot = RobotParams(radius_mm=radius, dt_s=float(dt_s), integrator=integrator)
    if layout is None:
        layout = "ir8" if name == "khepera" else "three"
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    front = LONG_RANGE_MM if sensor == "long" else SHORT_RANGE_MM
    if layout == "ir8":
        rays = sensors.khepera_ir_layout(
            SHORT_RANGE_MM,
            mount_radius_mm=radius,
            long_front_range_mm=front if sensor == "long" else None,
        )
    else:
        rays = sensors.three_ray_layout(front, SHORT_RANGE_MM, mount_radius_mm=radius)
    ranges = tuple(float(r) for r in np.asarray(sensors.input_ranges(rays)))
    ctrl = controllers.ControllerParams(
        goal=controllers.default_goal_params(),
        avoid=controllers.default_avoid_params(ranges),
        gate=gate,
    )
    if sets_per_input not in partitions.SETS_PER_INPUT:
        raise ValueError(
            f"sets_per_input must be one of {partitions.SETS_PER_INPUT}, "
            f"got {sets_per_input!r}"
        )
    if sets_per_input != 3:
        ctrl = partitions.default_finer(ctrl, ranges, sets_per_input)
    cfg = Config(
        robot=robot,
        sensors=rays,
        controller=ctrl,
        sim=SimParams(goal_tolerance_mm=float(goal_tolerance_mm), max_steps=max_steps),
        preset=name,
        sensor=sensor,
    )
    check(cfg)
    return cfg


def check(cfg: Config) -> None:
    """Check a configuration's values before tracing (ValueError naming the field).

    Values must be finite in float32 (the simulation's dtype), and ``robot.dt_s``
    within :data:`kdiff.validate.DT_RANGE_S` as float32 resolves it
    (:func:`kdiff.validate.outside_float32`: float32(0.01) is 0.01); leaves
    may be arrays (a sweep's).
    """
    checks = {
        "robot.wheel_base_mm": (cfg.robot.wheel_base_mm, False),
        "robot.dt_s": (cfg.robot.dt_s, False),
        "robot.max_wheel_speed_mm_s": (cfg.robot.max_wheel_speed_mm_s, False),
        "robot.radius_mm": (cfg.robot.radius_mm, True),
        "sensors.mount_radius_mm": (cfg.sensors.mount_radius_mm, True),
        "sim.goal_tolerance_mm": (cfg.sim.goal_tolerance_mm, False),
    }
    for field, (val, zero_ok) in checks.items():
        v = np.asarray(val, dtype=float)
        with np.errstate(over="ignore"):
            finite32 = np.all(np.isfinite(v.astype(np.float32)))
        if not finite32 or np.any(v < 0) or (not zero_ok and np.any(v == 0)):
            bound = ">= 0" if zero_ok else "> 0"
            raise ValueError(f"{field} must be finite and {bound}, got {val!r}")
    low, high = validate_mod.DT_RANGE_S
    if validate_mod.outside_float32(cfg.robot.dt_s, low, high):
        raise ValueError(
            f"robot.dt_s must be in [{low:g}, {high:g}] s, got {cfg.robot.dt_s!r}"
        )
    r = np.asarray(cfg.sensors.ranges_mm, dtype=float)
    with np.errstate(over="ignore"):
        finite32 = np.all(np.isfinite(r.astype(np.float32)))
    if not finite32 or np.any(r <= 0):
        raise ValueError(f"sensors.ranges_mm must be finite and > 0, got {r.tolist()}")
    fuzzy.check_params(cfg.controller.goal, "controller.goal")
    fuzzy.check_params(cfg.controller.avoid, "controller.avoid")


def to_dict(cfg: Config) -> dict:
    """A JSON-ready description of the configuration (what the CLI prints)."""

    def plain(x):
        a = np.asarray(x)
        return a.item() if a.ndim == 0 else a.tolist()

    ranges = [float(v) for v in np.asarray(sensors.input_ranges(cfg.sensors))]
    return {
        "preset": cfg.preset,
        "sensor": cfg.sensor,
        "dt_s": plain(cfg.robot.dt_s),
        "wheel_base_mm": plain(cfg.robot.wheel_base_mm),
        "robot_radius_mm": plain(cfg.robot.radius_mm),
        "max_wheel_speed_mm_s": plain(cfg.robot.max_wheel_speed_mm_s),
        "speed_quantum_mm_s": plain(cfg.robot.speed_quantum_mm_s),
        "integrator": cfg.robot.integrator,
        "quantize": cfg.robot.quantize,
        "goal_tolerance_mm": plain(cfg.sim.goal_tolerance_mm),
        "max_steps": cfg.sim.max_steps,
        "sensor_ranges_mm": ranges,
        "sensor_layout": {
            "name": cfg.sensors.name,
            "angles_rad": plain(cfg.sensors.angles_rad),
            "ranges_mm": plain(cfg.sensors.ranges_mm),
            "mount_radius_mm": plain(cfg.sensors.mount_radius_mm),
            "groups": [list(g) for g in cfg.sensors.groups],
        },
        "gate": cfg.controller.gate,
        "gate_sharpness": plain(cfg.controller.gate_sharpness),
        "goal_controller": {
            "centers": plain(cfg.controller.goal.centers),
            "widths": plain(cfg.controller.goal.widths),
            "conclusions_mm_s": plain(cfg.controller.goal.conclusions),
        },
        "avoid_controller": {
            "centers": plain(cfg.controller.avoid.centers),
            "widths": plain(cfg.controller.avoid.widths),
            "conclusions_mm_s": plain(cfg.controller.avoid.conclusions),
        },
    }


def with_conclusions(cfg: Config, c: controllers.Conclusions) -> Config:
    """A copy of ``cfg`` with the rule conclusions of ``c`` (traceable: use
    under grad); a None field keeps the config's own."""
    return dataclasses.replace(
        cfg, controller=controllers.with_conclusions(cfg.controller, c)
    )


def with_parameters(cfg: Config, p: learnable.Learnable | controllers.Conclusions):
    """A copy of ``cfg`` with a parameter pytree written in (traceable).

    The one place an optimiser's candidate becomes a configuration: a
    :class:`kdiff.model.controllers.Conclusions` as :func:`with_conclusions`,
    a :class:`kdiff.model.learnable.Learnable` with its conclusions and its raw
    memberships decoded against ``cfg``'s own sets
    (:func:`kdiff.model.learnable.apply`; raw 0 gives ``cfg`` bit for bit).
    """
    if isinstance(p, controllers.Conclusions):
        return with_conclusions(cfg, p)  # the same program as before Learnable
    ranges = sensors.input_ranges(cfg.sensors)
    ctrl = learnable.apply(cfg.controller, p, ranges)
    return dataclasses.replace(cfg, controller=ctrl)


def learnable_of(
    cfg: Config, avoid: bool = True, goal: bool = True, memberships: bool = True
) -> learnable.Learnable:
    """``cfg``'s controller as a :class:`kdiff.model.learnable.Learnable` (its
    conclusions, zero raw memberships), after checking its sets can be moved
    (:func:`kdiff.model.learnable.check_reference`)."""
    if memberships:
        u_avoid, u_goal = learnable.universes(
            np.asarray(sensors.input_ranges(cfg.sensors))
        )
        ctrl = cfg.controller
        learnable.check_reference(ctrl.avoid, u_avoid, "controller.avoid")
        learnable.check_reference(ctrl.goal, u_goal, "controller.goal")
    return learnable.Learnable.of(cfg.controller, avoid, goal, memberships)


def with_gradient_gate(config: Config, gate: str | None, sharpness=None) -> Config:
    """``config`` with another controller gate and gate sharpness (traceable).

    The configuration a gradient is taken in (a surrogate of the evaluated
    one): ``gate`` None keeps the config's gate, ``sharpness`` None its
    sharpness (:func:`kdiff.model.controllers.with_gate_sharpness`). With
    nothing to change it returns ``config`` itself, so ``surrogate is config``
    tells a caller that the evaluated and the differentiated rollouts are one.
    """
    ctrl = config.controller
    if (gate is None or gate == ctrl.gate) and sharpness is None:
        return config
    if gate is not None:
        ctrl = dataclasses.replace(ctrl, gate=gate)
    if sharpness is not None:
        ctrl = controllers.with_gate_sharpness(ctrl, sharpness)
    return dataclasses.replace(config, controller=ctrl)
