"""A Khepera II emulator driven by kdiff's physics, speaking the serial protocol.

:class:`KheperaEmulator` holds the true state of one robot in one
:class:`kdiff.world.scenario.Scenario` and answers command lines
(:meth:`KheperaEmulator.handle`) the way a Khepera II without turrets does;
:mod:`kdiff.hardware.transport` puts it behind a pseudo-terminal, a local
TCP socket or an in-process link, on a clock of :mod:`kdiff.hardware.clock`.

**Physics.** Between two commands the state is advanced to the clock's time
in ticks of ``physics_dt_s`` (10 ms, the robot's own control period): the
onboard speed controller brings each wheel's speed towards the commanded one
with a first-order lag (time constant ``lag_s``); the ground moves by that
speed times ``1 + slip`` (``slip ~ N(0, slip_sd)`` per wheel and tick) on the
exact constant-speed arc (:func:`kdiff.model.robot.step_arc`); the counters count
the wheels' own travel in ticks plus ``N(0, encoder_noise_ticks)`` per tick,
wrapping as 32-bit registers (:func:`kdiff.hardware.protocol.wrap_counter`).
A move that would put the body into an obstacle (:func:`kdiff.sim.clearance`
<= 0) is not made: the robot stalls against it (pose, wheels and counters
stay) and :attr:`KheperaEmulator.collided` is set. A robot at rest skips to
the clock's time in one step: an idle spell costs nothing at any time scale.

**Sensing** (the IR readings of :mod:`kdiff.hardware.ir` from the configuration's
rays, with floor, gain spread, noise and refresh) and the **link** (transmission
time at ``baud``): :class:`KheperaEmulator`.

**Commands** (``D``, ``E``, ``P``, ``C``, ``J``, ``K``...) and the replies to
malformed ones (:data:`kdiff.hardware.protocol.ERROR_REPLY`, nothing changed):
:meth:`KheperaEmulator.handle`.

**Ideal.** :class:`EmulatorParams` with every imperfection at zero (the
defaults) is kdiff's simulator behind the protocol: driven by the runner it
reproduces :func:`kdiff.sim.rollout` with ``integrator="arc"`` (the physics:
``"paper"``'s heading-first step is a model of it) and ``quantize=True``;
only the 8 mm/s speed units, the 0.08 mm counter ticks and the whole-count IR
readings remain (tests/hardware/test_emulator.py: under 2 mm on the path).
:func:`noisy_params` is a realistic robot scaled by one noise level.
``J``'s accelerations and the PID gains of ``A`` and ``F`` are stored and
not modelled (the lag stands for the speed controller).
"""

from __future__ import annotations

import math
import threading

import jax
import numpy as np

from kdiff import sim
from kdiff.hardware import ir, protocol
from kdiff.hardware.clock import RealClock

# Re-exported: the imperfections live in their own module.
from kdiff.hardware.emulator_params import REALISTIC as REALISTIC
from kdiff.hardware.emulator_params import EmulatorParams as EmulatorParams
from kdiff.hardware.emulator_params import noisy_params as noisy_params
from kdiff.model import robot, sensors

DEFAULT_PROFILE_UNITS = 20  # J's default maximum speed for C (our choice)
VERSION = ("5.02", "5.01")  # the K-Team FAQ's example reply


@jax.jit
def _move(x, y, a, v_left, v_right, dt_s, wheel_base_mm, scenario, radius_mm):
    """One physics tick: the arc, and the body's clearance at its end."""
    params = robot.RobotParams(
        wheel_base_mm=wheel_base_mm, radius_mm=radius_mm, dt_s=dt_s
    )
    p = robot.step_arc(robot.Pose(x, y, a), v_left, v_right, params)
    return p.x_mm, p.y_mm, p.heading_rad, sim.clearance(p, scenario, params)


@jax.jit
def _rays(x, y, a, layout, centers, sides, heights):
    return sensors.read_rays(robot.Pose(x, y, a), layout, centers, sides, heights)


def _wrap(ticks: float) -> float:
    """A counter value (float inside) wrapped as the 32-bit register wraps."""
    return (ticks - protocol.COUNTER_MIN) % 2**32 + protocol.COUNTER_MIN


def ray_assignment(layout: sensors.SensorLayout):
    """For each of the 8 IR sensors the layout's rays it reports, and the long ray.

    Returns:
        ``(rays_per_sensor, long_ray)``: a tuple of 8 tuples of ray indices
        and the index of the long-range front ray (or None).
    """
    ranges = np.asarray(layout.ranges_mm, dtype=float)
    short = float(ranges.min())
    if layout.name.startswith("ir8"):
        k = len(layout.groups[0]) // 2
        per = tuple(tuple(range(i * k, (i + 1) * k)) for i in range(protocol.NUM_IR))
        long_ray = 8 * k if len(ranges) > 8 * k else None
        return per, long_ray
    front = () if ranges[1] > short else (1,)
    per = ((), (0,), front, front, (2,), (), (), ())
    return per, (1 if ranges[1] > short else None)


class KheperaEmulator:
    """One emulated robot (module docstring).

    **Sensing.** The IR distances are :func:`kdiff.model.sensors.read_rays` for the
    configuration's layout, one IR sensor per beam (the minimum of its rays; for
    the paper's three rays, left on sensor 1, front on 2 and 3, right on 4, see
    :mod:`kdiff.hardware.ir`); the readings are
    :func:`kdiff.hardware.ir.ir_reading` with a per-sensor floor
    ``ir_ambient_counts``, per-sensor gains spread by ``ir_gain_spread`` (relative
    sd, drawn once), Gaussian noise ``ir_noise_counts``, rounded and clipped to
    0-1023. They are refreshed every ``ir_refresh_s`` (20 ms on the robot): ``N``
    returns the values sampled at the last refresh instant. A long front ray
    (``sensor="long"``) is the long-range sensor on its ADC channel (``I``).

    **Link.** At ``baud`` > 0 each command waits for its own transmission time
    and then the reply's (11 bits a character) before the reply is written
    (:mod:`kdiff.hardware.transport`).

    Args:
        config: a :class:`kdiff.config.Config` (robot body, wheel base, sensor
            layout).
        scenario: the unbatched scenario (start pose and obstacles; the target
            is the client's business).
        params: the imperfections.
        clock: a :class:`kdiff.hardware.clock.ManualClock` or
            :class:`kdiff.hardware.clock.RealClock` (default: real time).
    """

    def __init__(self, config, scenario, params=EmulatorParams(), clock=None):
        self.config = config
        self.scenario = scenario
        self.params = params
        self.clock = RealClock() if clock is None else clock
        self.rng = np.random.default_rng(params.seed)
        layout = config.sensors
        self._rays_per_sensor, self._long_ray = ray_assignment(layout)
        self._ranges = np.asarray(layout.ranges_mm, dtype=float)
        self.ir_range_mm = float(self._ranges.min())
        gains = 1.0 + params.ir_gain_spread * self.rng.standard_normal(protocol.NUM_IR)
        base = ir.default_ir_model(range_mm=self.ir_range_mm)
        self.ir_model = ir.IRModel(
            gain=base.gain * np.clip(gains, 0.2, None),
            ambient=params.ir_ambient_counts,
            offset_mm=base.offset_mm,
            threshold=base.threshold,
            range_mm=self.ir_range_mm,
        )
        self.long_model = (
            None
            if self._long_ray is None
            else ir.LongRangeModel(range_mm=float(self._ranges[self._long_ray]))
        )
        self.lock = threading.Lock()
        self.reset()
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile the physics now, not inside the client's first timeout."""
        self._move(0.0, 0.0, self.params.physics_dt_s)
        self.true_distances()

    def _move(self, v_left, v_right, dt):
        x, y, a = self.pose
        out = _move(
            x,
            y,
            a,
            v_left,
            v_right,
            dt,
            float(self.config.robot.wheel_base_mm),
            self.scenario,
            float(self.config.robot.radius_mm),
        )
        return tuple(float(v) for v in out)

    def reset(self) -> None:
        """Back to the scenario's start, motors off, counters zero."""
        start = np.asarray(self.scenario.start, dtype=float)
        self.pose = [float(start[0]), float(start[1]), float(start[2])]
        self.wheel_mm_s = [0.0, 0.0]  # actual wheel speeds
        self.target_mm_s = [0.0, 0.0]  # commanded (speed or PWM mode)
        self.counters = [0.0, 0.0]  # ticks, float inside
        self.mode = 1  # 1 speed, 0 position
        self.position_target = [0, 0]
        self.profile_units = [DEFAULT_PROFILE_UNITS, DEFAULT_PROFILE_UNITS]
        self.pid = {"A": (3800, 800, 100), "F": (3000, 20, 4000)}
        self.leds = [0, 0]
        self.bus = bytearray(256)
        self.collided = False
        self.commands = 0
        self.path_length_mm = 0.0
        self.min_clearance_mm = math.inf
        self.t_s = self.clock.now()
        self._sensed_pose = list(self.pose)
        self._sensed_index = self._refresh_index(self.t_s)
        self._ir_cache: tuple[int, np.ndarray, float] | None = None

    # -- physics -----------------------------------------------------------

    def _refresh_index(self, t_s: float) -> int:
        p = self.params.ir_refresh_s
        return 0 if p <= 0 else int(math.floor(t_s / p + 1e-9))

    def _wheel_command(self, side: int, dt: float) -> float:
        if self.mode == 1:
            return self.target_mm_s[side]
        # Position mode: the profile's maximum speed, slowed to land on the
        # target within this tick (no overshoot without lag).
        err_mm = (
            _wrap(self.position_target[side] - self.counters[side])
            * self.params.tick_mm
        )
        vmax = self.profile_units[side] * self.params.speed_unit_mm_s
        return math.copysign(min(vmax, abs(err_mm) / dt), err_mm)

    def advance(self, t_s: float) -> None:
        """Integrate the physics from the last update to ``t_s``."""
        if t_s <= self.t_s:
            return  # a clock never runs backwards for the physics
        p = self.params
        if self._at_rest():  # nothing moves: jump (an idle spell costs nothing)
            self.t_s = t_s
            index = self._refresh_index(t_s)
            if index != self._sensed_index:
                self._sensed_index, self._sensed_pose = index, list(self.pose)
            return
        dt_total = t_s - self.t_s
        while dt_total > 1e-12:
            dt = min(p.physics_dt_s, dt_total)
            dt_total -= dt
            self.t_s += dt
            self._tick(dt)
            if p.ir_refresh_s > 0:
                index = self._refresh_index(self.t_s)
                if index != self._sensed_index:
                    self._sensed_index = index
                    self._sensed_pose = list(self.pose)
        self.t_s = t_s

    def _at_rest(self) -> bool:
        """Wheels stopped and commanded to stay so (no tick would change a thing)."""
        return all(
            self.wheel_mm_s[s] == 0.0 and self._wheel_command(s, 1.0) == 0.0
            for s in (0, 1)
        )

    def _tick(self, dt: float) -> None:
        p = self.params
        alpha = 1.0 if p.lag_s <= 0 else 1.0 - math.exp(-dt / p.lag_s)
        for s in (0, 1):
            cmd = self._wheel_command(s, dt)
            self.wheel_mm_s[s] += alpha * (cmd - self.wheel_mm_s[s])
            if abs(cmd - self.wheel_mm_s[s]) < 1e-9:  # the lag has settled
                self.wheel_mm_s[s] = cmd
        wheel = list(self.wheel_mm_s)
        if wheel[0] == 0.0 and wheel[1] == 0.0:
            return
        ground = list(wheel)
        if p.slip_sd > 0:
            ground = [w * (1.0 + p.slip_sd * self.rng.standard_normal()) for w in wheel]
        x, y, _ = self.pose
        nx, ny, na, gap = self._move(ground[0], ground[1], dt)
        if gap <= 0.0:
            self.collided = True
            self.wheel_mm_s = [0.0, 0.0]
            return
        self.min_clearance_mm = min(self.min_clearance_mm, gap)
        self.path_length_mm += math.hypot(nx - x, ny - y)
        self.pose = [nx, ny, na]
        for s in (0, 1):
            travel = wheel[s] * dt / p.tick_mm
            if p.encoder_noise_ticks > 0:
                travel += p.encoder_noise_ticks * self.rng.standard_normal()
            self.counters[s] = _wrap(self.counters[s] + travel)

    # -- sensing -----------------------------------------------------------

    def true_distances(self, pose=None):
        """IR distances (8,) mm and the long ray's (or None) at ``pose``."""
        x, y, a = self.pose if pose is None else pose
        rays = np.asarray(
            _rays(
                x,
                y,
                a,
                self.config.sensors,
                self.scenario.centers,
                self.scenario.sides,
                self.scenario.heights,
            )
        )
        d = np.full(protocol.NUM_IR, self.ir_range_mm)
        for i, members in enumerate(self._rays_per_sensor):
            if members:
                d[i] = min(float(rays[j]) for j in members)
        long_d = None if self._long_ray is None else float(rays[self._long_ray])
        return d, long_d

    def _sensor_values(self) -> tuple[np.ndarray, float]:
        p = self.params
        if p.ir_refresh_s > 0:
            index, pose = self._sensed_index, self._sensed_pose
            if self._ir_cache is not None and self._ir_cache[0] == index:
                return self._ir_cache[1], self._ir_cache[2]
        else:
            index, pose = None, self.pose
        d, long_d = self.true_distances(pose)
        r = ir.ir_reading(self.ir_model, d)
        if p.ir_noise_counts > 0:
            r = r + p.ir_noise_counts * self.rng.standard_normal(protocol.NUM_IR)
        r = np.clip(np.round(r), 0, protocol.ADC_MAX).astype(int)
        adc = 0.0
        if self.long_model is not None:
            adc = ir.long_range_reading(self.long_model, long_d)
            if p.ir_noise_counts > 0:
                adc += 0.1 * p.ir_noise_counts * self.rng.standard_normal()
            adc = float(min(max(round(adc), 0), protocol.ADC_MAX))
        if index is not None:
            self._ir_cache = (index, r, adc)
        return r, adc

    # -- the protocol --------------------------------------------------------

    def handle(self, line: str) -> str:
        """The reply line (no terminator) to one command line.

        **Speeds.** ``D`` takes integers of ``speed_unit_mm_s`` (8 mm/s: the client
        rounds, so speeds are quantised); ``E`` returns the measured speeds rounded to
        units; ``P`` (PWM, -255..255) drives open loop at ``pwm / 255`` of 127 units;
        ``C`` and ``J`` run a position controller at ``J``'s maximum speed (default
        20 units), slowing to land on the target and ``K`` reports
        ``k,on_target_l,mode_l,error_l,on_target_r,mode_r,error_r`` (mode 0 position,
        1 speed; error in ticks).

        **Malformed commands.** An unknown letter (``T`` included: no turret), a
        wrong argument count, a non-integer argument, a ``D`` beyond +-127, a ``P``
        beyond +-255, an LED other than 0/1 or an action other than 0-2, an ADC
        channel other than 0-15, or a bus address or byte outside 0-255 all get
        :data:`kdiff.hardware.protocol.ERROR_REPLY` and change nothing.
        """
        with self.lock:
            self.commands += 1
            self.advance(self.clock.now())
            parsed = protocol.parse_command(line)
            if parsed is None:
                return self.params.error_reply
            letter, args = parsed
            reply = getattr(self, f"_cmd_{letter}")(args)
            return self.params.error_reply if reply is None else reply

    def _units(self, mm_s: float) -> int:
        return round(mm_s / self.params.speed_unit_mm_s)

    def _cmd_A(self, args):
        self.pid["A"] = args
        return "a"

    def _cmd_B(self, args):
        return ",".join(("b", *VERSION))

    def _cmd_C(self, args):
        self.mode = 0
        self.position_target = list(args)
        return "c"

    def _cmd_D(self, args):
        if any(abs(u) > protocol.MAX_SPEED_UNITS for u in args):
            return None
        self.mode = 1
        self.target_mm_s = [u * self.params.speed_unit_mm_s for u in args]
        return "d"

    def _cmd_E(self, args):
        return "e,{},{}".format(*(self._units(v) for v in self.wheel_mm_s))

    def _cmd_F(self, args):
        self.pid["F"] = args
        return "f"

    def _cmd_G(self, args):
        self.counters = [float(a) for a in args]
        if self.mode == 0:
            self.position_target = list(args)
        return "g"

    def _cmd_H(self, args):
        return "h,{},{}".format(
            *(protocol.wrap_counter(round(c)) for c in self.counters)
        )

    def _cmd_I(self, args):
        (channel,) = args
        if not 0 <= channel <= 15:
            return None
        value = 0
        if self.long_model is not None and channel == self.long_model.channel:
            value = int(self._sensor_values()[1])
        return f"i,{value}"

    def _cmd_J(self, args):
        vmax_l, _acc_l, vmax_r, _acc_r = args
        if not (0 < vmax_l <= protocol.MAX_SPEED_UNITS) or not (
            0 < vmax_r <= protocol.MAX_SPEED_UNITS
        ):
            return None
        self.profile_units = [vmax_l, vmax_r]
        return "j"

    def _cmd_K(self, args):
        vals = []
        for s in (0, 1):
            err = protocol.wrap_counter(
                round(self.position_target[s] - self.counters[s])
            )
            on_target = int(self.mode == 0 and abs(err) <= 1)
            vals += [on_target, self.mode, err if self.mode == 0 else 0]
        return "k," + ",".join(str(v) for v in vals)

    def _cmd_L(self, args):
        led, action = args
        if led not in (0, 1) or action not in (0, 1, 2):
            return None
        self.leds[led] = 1 - self.leds[led] if action == 2 else action
        return "l"

    def _cmd_N(self, args):
        return "n," + ",".join(str(v) for v in self._sensor_values()[0])

    def _cmd_O(self, args):
        light = np.full(protocol.NUM_IR, float(self.params.ambient_light))
        if self.params.ir_noise_counts > 0:
            light += self.params.ir_noise_counts * self.rng.standard_normal(8)
        light = np.clip(np.round(light), 0, protocol.ADC_MAX).astype(int)
        return "o," + ",".join(str(v) for v in light)

    def _cmd_P(self, args):
        if any(abs(v) > 255 for v in args):
            return None
        self.mode = 1
        full = protocol.MAX_SPEED_UNITS * self.params.speed_unit_mm_s
        self.target_mm_s = [v / 255.0 * full for v in args]
        return "p"

    def _cmd_R(self, args):
        (address,) = args
        if not 0 <= address <= 255:
            return None
        return f"r,{self.bus[address]}"

    def _cmd_W(self, args):
        address, value = args
        if not (0 <= address <= 255 and 0 <= value <= 255):
            return None
        self.bus[address] = value
        return "w"

    def true_pose(self) -> tuple[float, float, float]:
        with self.lock:
            return tuple(self.pose)
