"""The IR model, its inverse, the calibration fit and the input mapping."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import kdiff
from kdiff.hardware import ir


def _model(ambient, gain_scale):
    base = ir.default_ir_model(ambient=ambient)
    return ir.IRModel(
        gain=base.gain * np.asarray(gain_scale),
        ambient=base.ambient,
        offset_mm=base.offset_mm,
        threshold=base.threshold,
    )


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(0.0, 49.0), min_size=8, max_size=8),
    st.floats(0.0, 60.0),
    st.floats(0.7, 1.05),
)
def test_inverse_recovers_distance_from_an_unquantised_reading(d, ambient, scale):
    model = _model(ambient, scale)
    d = np.asarray(d)
    r = ir.ir_reading(model, d)
    back = ir.ir_distance(model, r)
    fine = r < ir.SATURATION
    assert np.allclose(back[fine], d[fine], atol=1e-6)


def test_integer_readings_round_trip_within_their_quantisation():
    model = ir.default_ir_model(ambient=40.0)
    d = np.linspace(2.0, 45.0, 8)
    r = np.round(ir.ir_reading(model, d))
    # the curve falls by more than one count per mm up to 45 mm
    near = ir.ir_reading(model, np.full(8, 44.0)) - ir.ir_reading(model, np.full(8, 45))
    assert np.all(near > 1.0)
    assert np.all(np.abs(ir.ir_distance(model, r) - d) < 1.0)


def test_reading_saturates_near_contact_and_falls_to_the_floor_at_range():
    model = ir.default_ir_model(ambient=100.0)
    r = ir.ir_reading(model, np.array([0.0, 1.0, 10.0, 20.0, 50.0, 80.0, 5.0, 30.0]))
    assert r[0] == ir.SATURATION > r[1]
    assert r[0] >= r[2] > r[3] > r[4]
    assert r[4] == r[5] == 100.0
    # a saturated reading returns the farthest distance that saturates
    sat = ir.ir_distance(model, np.full(8, 1023.0))
    assert np.all(ir.ir_reading(model, sat) >= ir.SATURATION - 1e-6)


def test_floor_noise_below_the_threshold_reads_as_nothing_seen():
    model = ir.default_ir_model(ambient=60.0, threshold=25.0)
    r = 60.0 + np.array([-20, -5, 0, 5, 10, 20, 24, 25.0])
    assert np.all(ir.ir_distance(model, r) == model.range_mm)
    assert np.all(ir.ir_distance(model, r + 50.0) < model.range_mm)


def test_calibration_fit_recovers_a_noisy_sweep_and_saves_as_a_small_file(tmp_path):
    rng = np.random.default_rng(0)
    true = ir.IRModel(
        gain=ir.default_ir_model().gain * np.linspace(0.8, 1.2, 8),
        ambient=np.linspace(40, 140, 8),
        offset_mm=np.linspace(9, 14, 8),
        threshold=np.zeros(8),
    )
    d = np.repeat(np.arange(0.0, 80.0, 2.5), 5)
    r = np.stack([ir.ir_reading(true, np.full(8, x)) for x in d])
    r = np.clip(np.round(r + 3.0 * rng.standard_normal(r.shape)), 0, 1023)
    fit = ir.fit_ir_model(d, r)
    assert np.allclose(fit.ambient, true.ambient, atol=2.0)
    test_d = np.linspace(5.0, 35.0, 8)
    assert np.allclose(
        ir.ir_distance(fit, ir.ir_reading(true, test_d)), test_d, atol=1.5
    )
    assert np.all(fit.threshold >= 3 * 2.0)  # about 3 sd of the floor noise
    path = tmp_path / "ir.json"
    ir.save_ir_model(fit, str(path))
    assert path.stat().st_size < 2000
    back = ir.load_ir_model(str(path))
    assert np.allclose(back.gain, fit.gain) and back.range_mm == fit.range_mm


def test_calibration_needs_samples_beyond_the_range():
    with pytest.raises(ValueError, match="no floor"):
        ir.fit_ir_model(np.array([1.0, 2.0]), np.zeros((2, 8)))
    with pytest.raises(ValueError, match="readings"):
        ir.fit_ir_model(np.array([1.0, 2.0]), np.zeros((3, 8)))


def test_a_malformed_calibration_file_names_the_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"gain": [1, 2]}')
    with pytest.raises(ValueError, match="bad.json"):
        ir.load_ir_model(str(path))


def test_eight_sensors_map_to_left_front_right_by_their_minimum():
    mapping = ir.mapping_for(kdiff.preset("khepera"))
    assert mapping.groups == ((0, 1), (2, 3), (4, 5)) and mapping.long_range is None
    d = np.array([50, 30, 50, 20, 45, 50, 5, 5.0])
    assert ir.controller_inputs(mapping, d, 50.0).tolist() == [30, 20, 45]
    assert ir.controller_inputs(mapping, np.full(8, 50.0), 50.0).tolist() == [50] * 3


def test_paper_layout_maps_its_three_rays_and_the_long_sensor_on_the_adc():
    short = ir.mapping_for(kdiff.preset("paper"))
    assert short.groups == ((1,), (2, 3), (4,))
    long = ir.mapping_for(kdiff.preset("paper", "long"))
    assert long.groups[1] == () and long.long_range.range_mm == 300.0
    d = np.full(8, 50.0)
    assert ir.controller_inputs(long, d, 50.0, 120.0).tolist() == [50, 120, 50]
    assert ir.controller_inputs(long, d, 50.0, 300.0).tolist() == [50, 300, 50]


def test_long_range_sensor_round_trips_over_its_span():
    model = ir.LongRangeModel()
    for d in (40.0, 80.0, 150.0, 250.0):
        counts = ir.long_range_reading(model, d)
        assert abs(ir.long_range_distance(model, counts) - d) < 1e-6
    floor = round(ir.long_range_reading(model, 300.0))
    assert ir.long_range_distance(model, floor) == 300.0
    assert ir.long_range_reading(model, 10.0) == ir.long_range_reading(model, 40.0)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"range_mm": True}, "range_mm must be a number"),
        ({"range_mm": "50"}, "range_mm must be a number"),
        ({"format": "kdiff-ir-calibration-2"}, "format 'kdiff-ir-calibration-2'"),
        ({"format": None}, "format None"),
        ({"gain": [True] * 8}, "gain must be a number or 8"),
        ({"threshold": [1.0] * 7}, "threshold must be a number or 8"),
        ({"offset_mm": None}, "offset_mm must be a number or 8"),
    ],
)
def test_a_calibration_file_of_another_format_or_with_non_numbers_is_refused(
    tmp_path, change, message
):
    path = tmp_path / "ir.json"
    ir.save_ir_model(ir.default_ir_model(), str(path))
    data = {**json.loads(path.read_text()), **change}
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=re.escape(message)) as info:
        ir.load_ir_model(str(path))
    assert "ir.json" in str(info.value)


@pytest.mark.parametrize("text", ["[1, 2]", "", "\udcff", '{"format": 1}'])
def test_a_calibration_file_that_is_not_an_object_is_refused_by_name(tmp_path, text):
    path = tmp_path / "ir.json"
    path.write_bytes(text.encode("utf-8", "surrogateescape"))
    with pytest.raises(ValueError, match="ir.json"):
        ir.load_ir_model(str(path))


def test_a_sweep_in_which_no_sensor_rose_above_its_floor_is_refused():
    d = np.repeat(np.arange(0.0, 80.0, 5.0), 2)
    r = 60.0 + np.random.default_rng(0).normal(0, 2, (len(d), 8)).round()
    with pytest.raises(ValueError, match="no sensor rose above its floor"):
        ir.fit_ir_model(d, r)
