"""Tables: CSV text and provenance, aggregation, plots."""

from __future__ import annotations

import json
import os

import numpy as np

from kdiff import sweep
from kdiff.analysis import stats
from kdiff.sweep import plots as sweep_plots

FRONT = "sensors.ranges_mm[1]"
WIDTHS = "controller.avoid.widths"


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
