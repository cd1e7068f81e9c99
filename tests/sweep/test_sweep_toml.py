"""TOML specifications and the ``kdiff sweep`` command line."""

from __future__ import annotations

import os

import numpy as np
import pytest
from sweep_specs import FRONT, sweep_toml

from kdiff import cli, sweep

WIDTHS = "controller.avoid.widths"

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


TOML = sweep_toml(
    tasks=2,
    max_steps=30,
    sweep={"method": "grid"},
    axes=[
        {"path": FRONT, "values": [50, 300]},
        {"path": WIDTHS, "mode": "scale", "low": 0.5, "high": 2.0, "num": 2},
    ],
)


def test_toml_specification_builds_the_sweep():
    import tomllib

    s = sweep.spec_from_toml(tomllib.loads(TOML))
    assert s.num_scenarios == 2 and s.config.sim.max_steps == 30
    assert [a.path for a in s.axes] == [FRONT, WIDTHS]
    np.testing.assert_array_equal(sweep.design(s)[WIDTHS], [0.5, 2.0, 0.5, 2.0])


@pytest.mark.parametrize(
    "old, new, match",
    [
        (
            "values = [50, 300]",
            'values = [50, "far"]',
            "values must be a number, got 'far'",
        ),
        ("values = [50, 300]", "values = [-50, 300]", r"ranges_mm\[1\]' = -50.0"),
        ('path = "sensors.ranges_mm[1]"', 'path = "sensors.range"', "no field 'range'"),
        ("max_steps = 30", "max_steps = 0", "max_steps must be an int >= 1, got 0"),
        ('method = "grid"', 'method = "sobol"', "sweep.method.*'sobol'"),
        ('method = "grid"', 'methd = "grid"', "unknown key 'methd'"),
        ("high = 2.0", "high = 0.1", "low=0.5 > high=0.1"),
        ("[sweep]", "[sweeps]", r"unknown section \[sweeps\]"),
        ('mode = "scale"', 'mode = "times"', "mode must be one of"),
        (
            "start = [0, 0]\ntarget = [300, 400]",
            "start = [100, 100]\ntarget = [300, 400]",
            "inside obstacle",
        ),
        ("[sweep]", "[sweep", "invalid TOML"),
    ],
)
def test_bad_toml_exits_with_one_line_naming_the_field_and_value(
    tmp_path, capsys, old, new, match
):
    assert old in TOML
    path = tmp_path / "bad.toml"
    path.write_text(TOML.replace(old, new, 1))
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("kdiff: error: ")
    assert __import__("re").search(match, err), err
    assert not os.path.exists(tmp_path / "out" / "sweep.csv")


def test_cli_sweep_writes_the_same_csv_as_the_library(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(TOML)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out), "--quiet"]) == 0
    expected = sweep.run_sweep(sweep.load_toml(str(path)), progress=False).table
    assert (out / "sweep.csv").read_text() == sweep.csv_text(expected)
    assert {"sweep.csv", "sweep.json", "manifest.json", "chunks"} <= set(
        os.listdir(out)
    )


def test_cli_reports_a_missing_config_file(tmp_path, capsys):
    assert cli.main(["sweep", str(tmp_path / "none.toml"), "--out", str(tmp_path)]) == 2
    assert "no such file" in capsys.readouterr().err


def test_example_toml_is_a_valid_specification():
    s = sweep.load_toml(os.path.join(ROOT, "experiments", "sweeps", "example.toml"))
    assert len(sweep.design(s)[FRONT]) * s.num_scenarios == 96


RANDOM_TOML = """[base]
preset = "paper"
max_steps = 5

[scenarios]
random = 2
seed = 0

[sweep]
method = "grid"
seed = 0

[[axis]]
path = "robot.dt_s"
values = [0.01, 0.05]
"""


def test_a_period_axis_at_the_float32_value_of_its_bound_is_accepted():
    import tomllib

    s = sweep.spec_from_toml(tomllib.loads(RANDOM_TOML))
    np.testing.assert_allclose(sweep.design(s)["robot.dt_s"], [0.01, 0.05])


@pytest.mark.parametrize(
    "old, new, match",
    [
        ("seed = 0\n\n[sweep]", "seed = 4294967296\n\n[sweep]", r"\[scenarios\].seed"),
        (
            "seed = 0\n\n[sweep]",
            "seed = 99999999999999999999\n\n[sweep]",
            "seed must be",
        ),
        ("seed = 0\n\n[sweep]", "seed = -1\n\n[sweep]", r"\[scenarios\].seed.*>= 0"),
        ("seed = 0\n\n[[axis]]", "seed = 4294967296\n\n[[axis]]", "sweep.seed.*<="),
        ("random = 2", "random = 10000000000000000000000", r"\[scenarios\].random"),
        ("random = 2", "random = 2\narena_mm = -500", r"arena_mm must be in \(0,"),
        ("random = 2", "random = 2\nmin_distance_mm = -1", "min_distance_mm"),
        ("random = 2", "random = 2\nnum_obstacles = [1, 4097]", r"num_obstacles\[1\]"),
        ("random = 2", "random = 2\nnum_obstacles = [true, 2]", "num_obstacles"),
        ("[[axis]]", "[ga]\nseed = 4294967296\n\n[[axis]]", "ga.seed"),
        ("[[axis]]", "[ga]\npopulation_size = 4294967296\n\n[[axis]]", "population"),
        ('method = "grid"', 'method = "lhs"\nsamples = 4294967296', "samples"),
        ("[0.01, 0.05]", "[" * 30 + "0.01" + "]" * 30, "nested deeper than 16"),
        ("[0.01, 0.05]", "[" * 5000 + "]" * 5000, "nested too deep"),
    ],
)
def test_every_toml_value_out_of_range_exits_2_in_one_line(
    tmp_path, capsys, old, new, match
):
    assert old in RANDOM_TOML
    path = tmp_path / "bad.toml"
    path.write_text(RANDOM_TOML.replace(old, new, 1))
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("kdiff: error: "), err
    assert __import__("re").search(match, err), err
