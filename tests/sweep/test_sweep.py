"""Tests of kdiff.sweep: field paths, designs, validation, rows, resume, CSV, TOML.

Device-count tests (fake CPU devices, several processes) are in
``test_sweep_sharding.py``; the experiments at ``--quick`` at the end here.
Sweeps are tiny (a few rows of 30-60 steps) and use explicit scenarios, so
that no test pays for compiling the random scenario sampler.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

import kdiff
from kdiff import cli, controllers, sensors, sim, stats, sweep
from kdiff.scenario import make_scenario, stack
from kdiff.sweep import plots as sweep_plots

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FRONT = "sensors.ranges_mm[1]"
WIDTHS = "controller.avoid.widths"


def scenarios(n: int = 3):
    """``n`` small tasks with one obstacle roughly in the way."""
    tasks = [
        ((0, 0), (300, 400), [(100, 100)]),
        ((0, 0), (400, 0), [(200, 10)]),
        ((50, 300), (350, 100), [(200, 200), (300, 300)]),
        ((0, 100), (300, 100), [(150, 90)]),
    ]
    return stack([make_scenario(s, t, o) for s, t, o in tasks[:n]])


@pytest.fixture(scope="module")
def cfg():
    return kdiff.preset("paper", "long", max_steps=40)


@pytest.fixture(scope="module")
def spec(cfg):
    return sweep.SweepSpec(
        cfg,
        scenarios(3),
        (
            sweep.Axis(FRONT, values=(50.0, 150.0, 300.0)),
            sweep.Axis(WIDTHS, values=(0.5, 1.0), mode="scale"),
        ),
    )


@pytest.fixture(scope="module")
def result(spec):
    return sweep.run_sweep(spec, progress=False)


# ---------------------------------------------------------------------------
# Field paths.


def test_parse_path_reads_dotted_names_and_indices():
    p = sweep.parse_path("controller.avoid.conclusions[3, 0]")
    assert (p.root, p.attrs, p.index) == (
        "config",
        ("controller", "avoid", "conclusions"),
        (3, 0),
    )
    assert sweep.parse_path("config.robot.dt_s").attrs == ("robot", "dt_s")
    assert sweep.parse_path("online.eps").root == "online"
    assert sweep.parse_path("scenario.target[0]").index == (0,)


@pytest.mark.parametrize(
    "text", ["", "robot.", "robot..dt_s", "a[1", "a[x]", "3abc", "online"]
)
def test_parse_path_rejects_malformed_paths(text):
    with pytest.raises(sweep.SweepError):
        sweep.parse_path(text)


def test_resolve_names_the_unknown_field_and_lists_the_known_ones(spec):
    with pytest.raises(sweep.SweepError, match="robot has no field 'speed'.*dt_s"):
        sweep.resolve(spec.base_target(), "robot.speed")


def test_resolve_tells_static_from_traced_fields(spec):
    base = spec.base_target()
    assert sweep.resolve(base, "sim.max_steps").static
    assert sweep.resolve(base, "ga.population_size").static
    assert not sweep.resolve(base, "robot.dt_s").static
    assert not sweep.resolve(base, "online.eps").static
    assert sweep.resolve(base, WIDTHS).shape == (3, 3)


@pytest.mark.parametrize(
    "path, match",
    [
        ("robot.integrator", "not numeric"),
        ("controller.gate", "not numeric"),
        ("controller.avoid", "group"),
        ("sensors.ranges_mm[3]", "out of range"),
        ("sensors.ranges_mm[0,0]", "index"),
        ("sim.max_steps[0]", "takes no index"),
    ],
)
def test_resolve_rejects_fields_that_cannot_be_swept(spec, path, match):
    with pytest.raises(sweep.SweepError, match=match):
        sweep.resolve(spec.base_target(), path)


def test_set_field_sets_an_element_and_scales_an_array(spec):
    base = spec.base_target()
    t = sweep.set_field(base, FRONT, 120.0)
    np.testing.assert_allclose(t.config.sensors.ranges_mm, [50.0, 120.0, 50.0])
    t = sweep.set_field(base, WIDTHS, 2.0, "scale")
    np.testing.assert_allclose(
        t.config.controller.avoid.widths, 2.0 * base.config.controller.avoid.widths
    )
    assert sweep.set_field(base, "sim.max_steps", 25.0).config.sim.max_steps == 25
    with pytest.raises(sweep.SweepError, match="integer"):
        sweep.set_field(base, "sim.max_steps", 2.5)


def test_avoid_universe_hook_gives_the_default_sets_of_the_new_ranges(spec, cfg):
    base = spec.base_target()
    t = sweep.keep_avoid_universe(sweep.set_field(base, FRONT, 180.0), base)
    new_ranges = np.asarray(sensors.input_ranges(t.config.sensors))
    default = controllers.default_avoid_params(tuple(new_ranges))
    np.testing.assert_allclose(t.config.controller.avoid.centers, default.centers)
    np.testing.assert_allclose(t.config.controller.avoid.widths, default.widths)


def test_avoid_universe_hook_rescales_only_the_changed_input(spec):
    base = spec.base_target()
    t = sweep.keep_avoid_universe(sweep.set_field(base, FRONT, 150.0), base)
    old, new = base.config.controller.avoid, t.config.controller.avoid
    np.testing.assert_allclose(new.centers[1], np.asarray(old.centers[1]) * 0.5)
    np.testing.assert_allclose(new.widths[1], np.asarray(old.widths[1]) * 0.5)
    np.testing.assert_array_equal(new.centers[::2], old.centers[::2])


# ---------------------------------------------------------------------------
# Designs.


def test_grid_is_the_cartesian_product_with_the_first_axis_slowest():
    pts = sweep.grid(
        [
            sweep.Axis("robot.dt_s", values=(1, 2)),
            sweep.Axis("online.eps", low=0, high=1, num=3),
        ]
    )
    np.testing.assert_array_equal(pts["robot.dt_s"], [1, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(pts["online.eps"], [0, 0.5, 1, 0, 0.5, 1])


def test_log_axis_is_geometric():
    a = sweep.Axis("online.eps", low=1e-3, high=1e-1, num=3, log=True)
    np.testing.assert_allclose(a.grid_values(), [1e-3, 1e-2, 1e-1])


@pytest.mark.parametrize("num", [1, 7, 32])
def test_latin_hypercube_puts_one_point_in_every_stratum(key, num):
    axes = [
        sweep.Axis("robot.dt_s", low=0.0, high=1.0),
        sweep.Axis("online.eps", low=2.0, high=4.0),
    ]
    pts = sweep.latin_hypercube(key, axes, num)
    for name, lo, hi in (("robot.dt_s", 0.0, 1.0), ("online.eps", 2.0, 4.0)):
        strata = np.floor((pts[name] - lo) / (hi - lo) * num).astype(int)
        np.testing.assert_array_equal(np.sort(strata), np.arange(num))


def test_random_designs_are_deterministic_in_the_key(key):
    axes = [sweep.Axis("robot.dt_s", low=0.01, high=0.1, log=True)]
    a = sweep.random_design(key, axes, 16)["robot.dt_s"]
    np.testing.assert_array_equal(a, sweep.random_design(key, axes, 16)["robot.dt_s"])
    assert np.all((a >= 0.01) & (a <= 0.1))
    assert not np.array_equal(
        a, sweep.random_design(jax.random.key(1), axes, 16)["robot.dt_s"]
    )


def test_static_axes_are_crossed_as_a_grid_with_a_sampled_design(cfg):
    s = sweep.SweepSpec(
        cfg,
        scenarios(1),
        (
            sweep.Axis("sim.max_steps", values=(20, 30)),
            sweep.Axis("robot.dt_s", low=0.02, high=0.1),
        ),
        method="lhs",
        samples=4,
    )
    pts = sweep.design(s)
    np.testing.assert_array_equal(pts["sim.max_steps"], [20] * 4 + [30] * 4)
    np.testing.assert_array_equal(pts["robot.dt_s"][:4], pts["robot.dt_s"][4:])


# ---------------------------------------------------------------------------
# Validation before tracing.


@pytest.mark.parametrize(
    "axes, kwargs, match",
    [
        ([(FRONT, {"values": (-5.0, 50.0)})], {}, r"sensors.ranges_mm\[1\].*-5.0"),
        ([(WIDTHS, {"values": (0.0,), "mode": "scale"})], {}, "widths"),
        ([("online.eps", {"values": (-1.0,)})], {}, "online.eps.*-1"),
        ([("robot.dt_s", {"values": (float("nan"),)})], {}, "not a finite"),
        ([("ga.population_size", {"values": (2,)})], {"evaluator": "ga"}, "elites"),
        ([("robot.dt_s", {"values": (0.05,)})], {"method": "lhs"}, "samples"),
        ([("robot.dt_s", {"values": (0.05,)})], {"method": "sobol"}, "method"),
        ([("robot.dt_s", {"values": (0.05,), "name": "steps"})], {}, "clash"),
        (
            [("robot.dt_s", {"values": (0.05,)}), ("robot.dt_s", {"values": (0.1,)})],
            {},
            "unique",
        ),
    ],
)
def test_bad_specifications_raise_naming_the_field_before_tracing(
    cfg, axes, kwargs, match
):
    with pytest.raises(sweep.SweepError, match=match):
        axes = tuple(sweep.Axis(path, **kw) for path, kw in axes)
        sweep.SweepSpec(cfg, scenarios(1), axes, **kwargs)


def test_axis_needs_values_or_a_range():
    with pytest.raises(sweep.SweepError, match="give values"):
        sweep.Axis("robot.dt_s")
    with pytest.raises(sweep.SweepError, match="empty range"):
        sweep.Axis("robot.dt_s", low=1.0, high=0.5)
    with pytest.raises(sweep.SweepError, match="needs num"):
        sweep.Axis("robot.dt_s", low=0.1, high=0.5).grid_values()


def test_ga_budget_fixes_the_generations_per_population_size():
    s = sweep.GASettings(population_size=8, num_elites=2, budget_robot_steps=40 * 32)
    assert s.generations(40) == (32 - 8) // 6
    assert (
        sweep.GASettings(population_size=4, budget_robot_steps=40 * 32).generations(40)
        == 14
    )
    with pytest.raises(sweep.SweepError, match="less than one population"):
        sweep.GASettings(population_size=64, budget_robot_steps=40 * 32).generations(40)


# ---------------------------------------------------------------------------
# Running.


def test_table_has_one_row_per_point_and_scenario(result, spec):
    t = result.table
    assert len(t["point"]) == 6 * 3 == result.info["rows"]
    np.testing.assert_array_equal(t["scenario"], np.tile(np.arange(3), 6))
    np.testing.assert_array_equal(
        t[FRONT], np.repeat([50.0, 50, 150, 150, 300, 300], 3)
    )
    for name in (*sim.Metrics._fields, "success", "straight_mm", "excess_straight"):
        assert len(t[name]) == 18, name
    ok = t["success"].astype(bool)
    assert np.all(np.isnan(t["excess_straight"][~ok]))
    assert np.all(t["excess_straight"][ok] >= -1e-6)


def test_rows_equal_direct_rollouts_of_the_same_configuration(result, spec):
    t = result.table
    base = spec.base_target()
    for r in (4, 13):
        target = sweep.keep_avoid_universe(
            sweep.set_field(base, FRONT, t[FRONT][r]), base
        )
        target = sweep.set_field(target, WIDTHS, t[WIDTHS][r], "scale")
        sc = jax.tree_util.tree_map(lambda x, s=t["scenario"][r]: x[s], spec.scenarios)
        m = jax.jit(sim.metrics_only)(target.config, sc)
        assert int(m.steps) == t["steps"][r]
        np.testing.assert_allclose(
            float(m.path_length_mm), t["path_length_mm"][r], rtol=1e-5
        )
        np.testing.assert_allclose(
            float(m.min_clearance_mm), t["min_clearance_mm"][r], rtol=1e-5, atol=1e-4
        )


def test_a_sweep_over_a_static_field_compiles_one_batch_per_value(cfg):
    s = sweep.SweepSpec(
        cfg, scenarios(2), (sweep.Axis("sim.max_steps", values=(15, 30)),)
    )
    t = sweep.run_sweep(s, progress=False).table
    assert np.all(t["steps"][:2] <= 15) and np.any(t["steps"][2:] > 15)


def test_online_rule_with_zero_step_is_the_plain_rollout(cfg):
    axes = (sweep.Axis("robot.dt_s", values=(0.05, 0.1)),)
    plain = sweep.run_sweep(
        sweep.SweepSpec(cfg, scenarios(2), axes), progress=False
    ).table
    s = sweep.SweepSpec(
        cfg,
        scenarios(2),
        (*axes, sweep.Axis("online.eps", values=(0.0,))),
        evaluator="online",
    )
    online = sweep.run_sweep(s, progress=False).table
    for name in sim.Metrics._fields:
        np.testing.assert_array_equal(online[name], plain[name], err_msg=name)
    np.testing.assert_array_equal(online["online_max_change_mm_s"], 0.0)


def test_progress_is_reported_once_per_chunk(spec):
    lines, infos = [], []
    sweep.run_sweep(spec, progress=True, log=lines.append, on_chunk=infos.append)
    assert len(lines) == len(infos) == infos[0].num_chunks > 1
    assert [i.index for i in infos] == list(range(len(infos)))
    assert infos[-1].rows_done == infos[-1].rows_total == 18
    assert "chunk 1/" in lines[0]


class Interrupt(Exception):
    pass


def stop_after(k):
    def hook(info):
        if info.index == k:
            raise Interrupt

    return hook


def test_an_interrupted_sweep_resumes_without_redoing_or_losing_rows(
    tmp_path, spec, result
):
    out = str(tmp_path / "run")
    with pytest.raises(Interrupt):
        sweep.run_sweep(spec, out, progress=False, on_chunk=stop_after(2))
    assert not os.path.exists(os.path.join(out, "sweep.csv"))
    chunks = sorted(os.listdir(os.path.join(out, "chunks")))
    assert len(chunks) == 3 and not any(c.startswith(".tmp") for c in chunks)
    resumed = sweep.run_sweep(spec, out, progress=False)
    assert resumed.info["rows_resumed"] == 3 * 3  # three chunks of three rows
    assert resumed.info["rows_computed"] == 18 - 9
    uninterrupted = sweep.csv_text(result.table)
    with open(os.path.join(out, "sweep.csv")) as fh:
        assert fh.read() == uninterrupted
    # A chunk lost on disk is recomputed, and only that one.
    os.remove(os.path.join(out, "chunks", chunks[1]))
    again = sweep.run_sweep(spec, out, progress=False)
    assert again.info["rows_computed"] == 3
    assert sweep.csv_text(again.table) == uninterrupted
    # Finished: nothing to do.
    assert sweep.run_sweep(spec, out, progress=False).info["rows_computed"] == 0


def test_an_output_directory_of_another_sweep_is_refused(tmp_path, spec, cfg):
    out = str(tmp_path / "run")
    sweep.run_sweep(spec, out, progress=False)
    other = sweep.SweepSpec(cfg, scenarios(3), (sweep.Axis(FRONT, values=(60.0,)),))
    with pytest.raises(sweep.SweepError, match="another sweep"):
        sweep.run_sweep(other, out, progress=False)


def test_outputs_carry_provenance_and_the_csv_reads_back(tmp_path, spec, result):
    out = str(tmp_path / "o")
    sweep.write_outputs(spec, result.table, result.info, out)
    back = sweep.read_csv(os.path.join(out, "sweep.csv"))
    assert list(back) == list(result.table)
    for name, col in result.table.items():
        # The text is the shortest that round-trips in the column's own dtype.
        np.testing.assert_array_equal(
            back[name].astype(np.asarray(col).dtype), col, err_msg=name
        )
    with open(os.path.join(out, "sweep.json")) as fh:
        record = json.load(fh)
    assert {"git", "jax", "device", "sweep", "run", "csv_sha256"} <= set(record)
    assert record["sweep"]["axes"][0]["path"] == FRONT


def test_format_value_round_trips_float32_and_specials():
    for x in (np.float32(0.1), np.float32(188.97142), np.float64(1 / 3)):
        assert type(x)(sweep.format_value(x)) == x
    assert sweep.format_value(np.float32(np.inf)) == "inf"
    assert sweep.format_value(np.float64(np.nan)) == "nan"
    assert sweep.format_value(np.bool_(True)) == "1"


# ---------------------------------------------------------------------------
# Aggregation and plots.


def test_aggregate_gives_mean_interval_and_quantiles_per_group():
    table = {
        "a": np.array([1, 1, 1, 2, 2]),
        "v": np.array([1.0, 2.0, 3.0, 5.0, np.nan]),
    }
    agg = sweep.aggregate(table, ["a"], "v")
    np.testing.assert_array_equal(agg["a"], [1, 2])
    np.testing.assert_array_equal(agg["n"], [3, 1])
    np.testing.assert_allclose(agg["mean"], [2.0, 5.0])
    interval = stats.mean_interval([1.0, 2.0, 3.0])
    np.testing.assert_allclose([agg["ci_low"][0], agg["ci_high"][0]], interval[1:3])
    np.testing.assert_allclose(agg["ci_high"][0] - 2.0, 1.959964 / np.sqrt(3))
    assert agg["ci_low"][1] == agg["ci_high"][1] == 5.0  # one value: no spread
    np.testing.assert_allclose(agg["median"], [2.0, 5.0])


def test_plots_draw_a_cell_per_combination_and_a_line_per_hue(result):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs, ys, grid = sweep_plots.pivot(result.table, WIDTHS, FRONT, "success")
    assert grid.shape == (3, 2) and np.all((grid >= 0) & (grid <= 1))
    fig, (a, b) = plt.subplots(1, 2)
    image = sweep_plots.heatmap(a, result.table, WIDTHS, FRONT, "path_length_mm")
    assert image.get_array().shape == (3, 2)
    lines = sweep_plots.line_band(b, result.table, FRONT, "path_length_mm", hue=WIDTHS)
    assert len(lines) == 2 and len(lines[0].get_xdata()) == 3
    plt.close(fig)


# ---------------------------------------------------------------------------
# TOML and the command line.

TOML = """
[base]
preset = "paper"
sensor = "long"
max_steps = 30

[[scenarios.list]]
start = [0, 0]
target = [300, 400]
obstacles = [[100, 100]]

[[scenarios.list]]
start = [0, 0]
target = [400, 0]
obstacles = [[200, 10]]

[sweep]
method = "grid"

[[axis]]
path = "sensors.ranges_mm[1]"
values = [50, 300]

[[axis]]
path = "controller.avoid.widths"
mode = "scale"
low = 0.5
high = 2.0
num = 2
"""


def test_toml_specification_builds_the_sweep():
    import tomllib

    s = sweep.spec_from_toml(tomllib.loads(TOML))
    assert s.num_scenarios == 2 and s.config.sim.max_steps == 30
    assert [a.path for a in s.axes] == [FRONT, WIDTHS]
    np.testing.assert_array_equal(sweep.design(s)[WIDTHS], [0.5, 2.0, 0.5, 2.0])


@pytest.mark.parametrize(
    "old, new, match",
    [
        ("values = [50, 300]", 'values = [50, "far"]', "values: 'far' is not a number"),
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
