"""Sensing on the real robot: IR readings <-> distances, calibration, mapping.

**IR response model** (per sensor ``i``, distance ``d`` in mm from the sensor
to a white surface, reading in ADC counts 0-1023, higher = closer)::

    r_i(d) = clip(ambient_i + gain_i * (q_i(d) - q_i(R)), 0, 1023)   d < R
    r_i(d) = ambient_i                                                d >= R
    q_i(d) = (d + offset_i) ** -2

an inverse-square law (light out and back) with an offset that makes it
finite at contact, truncated to the ambient floor at the range ``R`` (50 mm,
the paper's "about 5 cm"); the defaults are a fit to real-robot logs
(:func:`default_ir_model`). Near contact the reading saturates at 1023 (when
``ambient + gain q(0)`` exceeds it): the inverse then returns the largest
distance that saturates, the best a reading can tell.

**Inverse** (:func:`ir_distance`): readings within ``threshold_i`` counts of
the floor mean "nothing seen" and return ``R`` (so noise on the floor does not
trigger the avoidance controller); above it, the closed-form inverse of the
curve, clipped to ``[0, R]``.

**Calibration** (:func:`fit_ir_model` from a sweep of :func:`record_sweep`;
:func:`calibrate_floor` for the floor, which drifts with the room's light;
:func:`save_ir_model`, :func:`load_ir_model`): see :func:`fit_ir_model`.

**Mapping to the controllers' inputs** (:class:`SensorMapping`): ``N``
returns sensors 0 left side, 1 left 45 deg, 2 front-left, 3 front-right,
4 right 45 deg, 5 right side, 6 rear-right, 7 rear-left (protocol.md; the
order :data:`kdiff.model.sensors.KHEPERA_IR_ANGLES_DEG` uses). With the eight-sensor
layout (``khepera`` preset) the controller's left input ``d_g`` is the
minimum of sensors 0-1, the front ``d_a`` of 2-3, the right ``d_d`` of 4-5,
exactly :func:`kdiff.model.sensors.khepera_ir_layout`'s groups; the rear pair is
unused. With the paper's three rays at +-30 deg (``paper`` preset) left is
sensor 1, front 2-3, right 4 (the nearest real directions). A sensor that
sees nothing reports its input's range, as in :func:`kdiff.model.sensors.read_inputs`.

**Long-range front sensor** (section 4.1's extra 30 cm sensor, optional, our
choice of part): :class:`LongRangeModel`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

from kdiff.hardware import protocol
from kdiff.io import provenance

SATURATION = protocol.ADC_MAX
DEFAULT_RANGE_MM = 50.0
DEFAULT_OFFSET_MM = 11.0
DEFAULT_CONTACT_COUNTS = 950.0  # above the floor at d = 0 (pykhepera logs)
EIGHT_GROUPS = ((0, 1), (2, 3), (4, 5))
THREE_RAY_GROUPS = ((1,), (2, 3), (4,))
IR_FORMAT = "kdiff-ir-calibration-1"  # the "format" of a saved calibration


def _per_sensor(name: str, value, positive: bool) -> np.ndarray:
    a = np.broadcast_to(np.asarray(value, dtype=float), (protocol.NUM_IR,)).copy()
    if not np.all(np.isfinite(a)) or np.any(a < 0) or (positive and np.any(a <= 0)):
        bound = "> 0" if positive else ">= 0"
        raise ValueError(f"IRModel.{name} must be finite and {bound}, got {a.tolist()}")
    return a


@dataclasses.dataclass(frozen=True)
class IRModel:
    """The response curve of the eight IR sensors (module docstring).

    Attributes:
        gain: per-sensor gain, counts mm^2, shape (8,).
        ambient: per-sensor floor, counts, shape (8,).
        offset_mm: per-sensor offset of the inverse square, shape (8,).
        threshold: per-sensor counts above the floor that mean "seen", (8,).
        range_mm: beyond this distance a sensor reads its floor.
    """

    gain: np.ndarray
    ambient: np.ndarray
    offset_mm: np.ndarray
    threshold: np.ndarray
    range_mm: float = DEFAULT_RANGE_MM

    def __post_init__(self):
        for name, positive in (
            ("gain", True),
            ("ambient", False),
            ("offset_mm", True),
            ("threshold", False),
        ):
            object.__setattr__(
                self, name, _per_sensor(name, getattr(self, name), positive)
            )
        if not (math.isfinite(self.range_mm) and self.range_mm > 0):
            raise ValueError(f"IRModel.range_mm must be > 0, got {self.range_mm!r}")


def default_ir_model(
    ambient=0.0,
    contact_counts=DEFAULT_CONTACT_COUNTS,
    offset_mm=DEFAULT_OFFSET_MM,
    range_mm: float = DEFAULT_RANGE_MM,
    threshold=0.5,
) -> IRModel:
    """The curve fitted to the real-robot logs; ``ambient`` 0 is the ideal.

    protocol.md's sources disagree on the curve; we
    fit this form to the real-robot logs (nihakue/pykhepera: about 950 counts
    above the floor at contact, 230 at 10 mm, 100 at 20 mm, the floor from 40-50
    mm), which gives ``offset = 11 mm`` and ``gain = 950 / (q(0) - q(R))`` (the
    defaults of :func:`default_ir_model`). Enki's rational curve and the
    RoadNarrows table reach farther (150 counts at 50 mm) and Webots' is linear;
    any of them is one calibration fit away.
    """
    off = np.asarray(offset_mm, dtype=float)
    span = off**-2.0 - (range_mm + off) ** -2.0
    return IRModel(
        gain=np.asarray(contact_counts, dtype=float) / span,
        ambient=ambient,
        offset_mm=offset_mm,
        threshold=threshold,
        range_mm=range_mm,
    )


def ir_reading(model: IRModel, distance_mm) -> np.ndarray:
    """Noise-free reading (float counts, in [0, 1023]) at distances (8,) mm."""
    d = np.maximum(np.asarray(distance_mm, dtype=float), 0.0)
    off = model.offset_mm
    excess = model.gain * ((d + off) ** -2.0 - (model.range_mm + off) ** -2.0)
    r = model.ambient + np.where(d < model.range_mm, excess, 0.0)
    return np.clip(r, 0.0, SATURATION)


def ir_distance(model: IRModel, reading) -> np.ndarray:
    """Calibrated inverse: distances (8,) mm from readings (8,) counts."""
    r = np.asarray(reading, dtype=float)
    off, rng = model.offset_mm, model.range_mm
    excess = np.minimum(r, SATURATION) - model.ambient
    seen = excess > model.threshold
    q = np.where(seen, excess, 1.0) / model.gain + (rng + off) ** -2.0
    d = np.clip(q**-0.5 - off, 0.0, rng)
    return np.where(seen, d, rng)


@dataclasses.dataclass(frozen=True)
class LongRangeModel:
    """The optional long-range front sensor on an ADC channel (module docstring).

    **Long-range front sensor** (section 4.1's extra 30 cm sensor, optional): an
    analogue ranger on ADC channel ``channel`` (``I,ch``), modelled as a Sharp
    GP2D120-class part, ``V(d) = k / (d + offset) + v0`` volts for ``d`` in
    ``[min, R]`` (flat outside), 2.75 V at 40 mm and 0.4 V at 300 mm by default;
    it joins the front group. The paper does not name the part (our choice).

    Attributes:
        channel: ADC channel (``I,channel``) it is wired to (our choice: 0).
        k_v_mm: ``k`` of ``V = k / (d + offset) + v0``, volt mm.
        offset_mm: ``offset``, mm.
        v0: ``v0``, volts.
        min_mm: closer than this the output stays at its peak.
        range_mm: beyond this the output stays at its floor (the paper's 300).
        threshold: ADC counts above the floor that mean "seen".
    """

    channel: int = 0
    k_v_mm: float = 120.0
    offset_mm: float = 4.0
    v0: float = 0.0
    min_mm: float = 40.0
    range_mm: float = 300.0
    threshold: float = 0.5

    def __post_init__(self):
        if not (0 <= self.channel <= 15):
            raise ValueError(
                f"LongRangeModel.channel must be 0-15, got {self.channel!r}"
            )
        if not (0 < self.min_mm < self.range_mm):
            raise ValueError(
                "LongRangeModel needs 0 < min_mm < range_mm, got "
                f"{self.min_mm!r}, {self.range_mm!r}"
            )


def long_range_reading(model: LongRangeModel, distance_mm: float) -> float:
    """ADC counts (float) of the long-range sensor at ``distance_mm``."""
    d = min(max(float(distance_mm), model.min_mm), model.range_mm)
    volts = model.k_v_mm / (d + model.offset_mm) + model.v0
    counts = volts * (protocol.ADC_MAX + 1) / protocol.ADC_FULL_SCALE_V
    return float(min(max(counts, 0.0), protocol.ADC_MAX))


def long_range_distance(model: LongRangeModel, counts: float) -> float:
    """Inverse of :func:`long_range_reading`, clipped to ``[min, range]``."""
    floor = long_range_reading(model, model.range_mm)
    if counts - floor <= model.threshold:
        return model.range_mm
    volts = protocol.adc_to_volts(counts) - model.v0
    if volts <= 0:
        return model.range_mm
    d = model.k_v_mm / volts - model.offset_mm
    return float(min(max(d, model.min_mm), model.range_mm))


@dataclasses.dataclass(frozen=True)
class SensorMapping:
    """Which sensors feed the controllers' inputs (left, front, right).

    Attributes:
        groups: IR sensor indices of each input, e.g. ``((0, 1), (2, 3), (4, 5))``.
        ranges_mm: range of each input (what "nothing seen" reports), (3,).
        long_range: the long-range front sensor, or None.
    """

    groups: tuple[tuple[int, ...], ...] = EIGHT_GROUPS
    ranges_mm: tuple[float, float, float] = (50.0, 50.0, 50.0)
    long_range: LongRangeModel | None = None


def mapping_for(cfg) -> SensorMapping:
    """The mapping that matches a :class:`kdiff.config.Config`'s sensor layout.

    Eight-sensor layouts use :data:`EIGHT_GROUPS`, the paper's three rays
    :data:`THREE_RAY_GROUPS`; a long front input adds the long-range sensor
    (for the three-ray ``long`` layout it is the only front sensor).
    """
    from kdiff.model import sensors

    ranges = tuple(float(r) for r in np.asarray(sensors.input_ranges(cfg.sensors)))
    long_range = None
    eight = cfg.sensors.name.startswith("ir8")
    groups = EIGHT_GROUPS if eight else THREE_RAY_GROUPS
    if ranges[1] > ranges[0]:
        long_range = LongRangeModel(range_mm=ranges[1])
        if not eight:
            groups = (groups[0], (), groups[2])
    return SensorMapping(groups=groups, ranges_mm=ranges, long_range=long_range)


def controller_inputs(
    mapping: SensorMapping,
    ir_distances_mm,
    ir_range_mm: float,
    long_distance_mm: float | None = None,
) -> np.ndarray:
    """``(d_g, d_a, d_d)`` in mm from the eight IR distances (and the ADC one).

    A sensor at or beyond its own range (``ir_range_mm``, or the long sensor's)
    saw nothing and reports the input's range.
    """
    d = np.asarray(ir_distances_mm, dtype=float)
    out = []
    for i, group in enumerate(mapping.groups):
        rng = mapping.ranges_mm[i]
        seen = [float(d[j]) for j in group if d[j] < ir_range_mm]
        if i == 1 and mapping.long_range is not None and long_distance_mm is not None:
            if long_distance_mm < mapping.long_range.range_mm:
                seen.append(float(long_distance_mm))
        out.append(min(seen, default=rng))
    return np.array(out)


# -- calibration -----------------------------------------------------------


def fit_ir_model(
    distances_mm,
    readings,
    range_mm: float = DEFAULT_RANGE_MM,
    offsets_mm=None,
) -> IRModel:
    """Fit the curve per sensor from a sweep (module docstring).

    **Calibration** (:func:`fit_ir_model`): from a logged sweep, the robot facing
    a wall and stepped back (:func:`record_sweep`, distances by odometry), per
    sensor: the floor is the median of the readings at ``d >= R``, the threshold
    three standard deviations of them (at least half a count), and the offset
    (grid search) and gain (linear least squares, closed form) fit the
    unsaturated readings nearer than ``R``. A sensor that never saw the wall keeps
    the default curve with its own floor; a sweep in which no sensor rose above
    its floor (no wall in view) is refused. Saved as a small JSON file
    (:func:`save_ir_model`, :func:`load_ir_model`). The floor drifts with the
    room's light, so :func:`calibrate_floor` re-measures it (and the threshold)
    from readings in open space, keeping the fitted curve.

    Args:
        distances_mm: distance of each sample from the wall, shape (M,).
        readings: the ``N`` readings of each sample, shape (M, 8).
        range_mm: the model's range.
        offsets_mm: candidate offsets (default 1-40 mm in 0.25 mm steps).

    Raises:
        ValueError: for mismatched shapes, non-finite values, a sweep with
            no sample at or beyond ``range_mm`` (the floor is then unknown), or
            one in which no sensor rose above its floor (nothing to fit).
    """
    d = np.asarray(distances_mm, dtype=float)
    r = np.asarray(readings, dtype=float)
    if d.ndim != 1 or r.shape != (d.shape[0], protocol.NUM_IR):
        raise ValueError(
            f"sweep must be distances (M,) and readings (M, 8), got {d.shape} "
            f"and {r.shape}"
        )
    if not (np.all(np.isfinite(d)) and np.all(np.isfinite(r))):
        raise ValueError("sweep contains NaN or inf")
    far = d >= range_mm
    if not far.any():
        raise ValueError(
            f"sweep has no sample at or beyond range_mm={range_mm}: no floor"
        )
    grid = np.arange(1.0, 40.0001, 0.25) if offsets_mm is None else offsets_mm
    default = default_ir_model(range_mm=range_mm)
    gains, offsets, ambient, threshold = [], [], [], []
    seen = False
    for i in range(protocol.NUM_IR):
        floor = float(np.median(r[far, i]))
        noise = float(np.std(r[far, i]))
        thr = max(0.5, 3.0 * noise)
        near = (d < range_mm) & (r[:, i] < SATURATION) & (r[:, i] - floor > thr)
        best = (default.gain[i], default.offset_mm[i])
        if near.sum() >= 2:
            seen = True
            y = r[near, i] - floor
            err_best = math.inf
            for off in grid:
                b = (d[near] + off) ** -2.0 - (range_mm + off) ** -2.0
                g = float(b @ y / (b @ b))
                err = float(np.sum((g * b - y) ** 2))
                if g > 0 and err < err_best:
                    err_best, best = err, (g, float(off))
        gains.append(best[0])
        offsets.append(best[1])
        ambient.append(floor)
        threshold.append(thr)
    if not seen:
        raise ValueError(
            "no sensor rose above its floor in the sweep (no wall in view?): "
            "nothing to fit"
        )
    return IRModel(
        gain=np.array(gains),
        ambient=np.array(ambient),
        offset_mm=np.array(offsets),
        threshold=np.array(threshold),
        range_mm=range_mm,
    )


def calibrate_floor(model: IRModel, readings, k_sd: float = 3.0) -> IRModel:
    """The model with its floor and threshold measured in open space.

    ``readings`` (M, 8) are taken with nothing within range of any sensor
    (the floor drifts with the room's light: take them at the start of a
    run). The floor is their median, the threshold ``k_sd`` standard
    deviations (at least half a count); gains and offsets are kept.
    """
    r = np.asarray(readings, dtype=float)
    if r.ndim != 2 or r.shape[1] != protocol.NUM_IR or r.shape[0] < 1:
        raise ValueError(f"floor readings must have shape (M, 8), got {r.shape}")
    return dataclasses.replace(
        model,
        ambient=np.median(r, axis=0),
        threshold=np.maximum(0.5, k_sd * np.std(r, axis=0)),
    )


def save_ir_model(model: IRModel, path: str) -> None:
    """Write the calibration as a small JSON file (atomically)."""
    data = {
        "format": IR_FORMAT,
        "range_mm": model.range_mm,
        **{
            name: getattr(model, name).tolist()
            for name in ("gain", "ambient", "offset_mm", "threshold")
        },
    }
    with provenance.atomic_path(path, suffix=".json") as tmp:
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=1)


def load_ir_model(path: str) -> IRModel:
    """Read a calibration written by :func:`save_ir_model`.

    The file must be a JSON object of :data:`IR_FORMAT` whose ``range_mm`` is
    a number and whose four curves are each a number or 8 numbers (JSON
    ``true``/``false`` are not numbers).

    Raises:
        ValueError: naming the file and the field for a malformed file.
    """
    if not os.path.isfile(path):
        raise ValueError(f"IR calibration {path!r}: no such file")
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
        if not isinstance(data, dict) or data.get("format") != IR_FORMAT:
            got = data.get("format") if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"not a {IR_FORMAT} file (format {got!r})")
        fields = {}
        for name in ("gain", "ambient", "offset_mm", "threshold", "range_mm"):
            value = data[name]
            items = value if isinstance(value, list) and name != "range_mm" else [value]
            if len(items) not in (1, protocol.NUM_IR) or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in items
            ):
                raise ValueError(f"{name} must be a number or 8, got {value!r}")
            fields[name] = value
        return IRModel(**fields)
    except KeyError as e:
        raise ValueError(f"IR calibration {path!r}: no field {e}") from None
    except (OSError, TypeError, ValueError) as e:  # JSON and UTF-8 errors too
        raise ValueError(f"IR calibration {path!r}: {e}") from None


def record_sweep(
    client, step_mm: float = 5.0, num_steps: int = 16, samples: int = 5, clock=None
):
    """Log a calibration sweep: the robot starts touching a wall, steps back.

    At each step it reads ``samples`` proximity vectors; between steps it
    backs off ``step_mm`` with the position controller (``C``) and waits for
    it (``K``). Distances come from the counters (``H``), so the wall must be
    square to the front sensors at the start. The motors are stopped
    (``D,0,0``) at the end and on any exception (``KeyboardInterrupt``
    included), which is re-raised with ``motors_stopped`` set on it as
    :func:`kdiff.hardware.runner.drive` does.

    Returns:
        ``(distances_mm (M,), readings (M, 8))`` for :func:`fit_ir_model`.
    """
    import time

    sleep = time.sleep if clock is None else (lambda s: clock.sleep(s))
    distances, readings = [], []
    try:
        client.reset_counters()
        for k in range(num_steps + 1):
            left, right = client.read_counters_mm()
            travelled = -0.5 * (left + right)
            for _ in range(samples):
                distances.append(travelled)
                readings.append(client.read_proximity())
                sleep(0.02)
            if k < num_steps:
                ticks = client.units.mm_to_ticks(-(k + 1) * step_mm)
                client.move_to(ticks, ticks)
                for _ in range(200):
                    if client.on_target():
                        break
                    sleep(0.02)
        client.stop()
    except BaseException as e:  # Ctrl-C included: a move may be under way
        e.motors_stopped = client.stop_quietly()
        raise
    return np.array(distances), np.array(readings, dtype=float)
