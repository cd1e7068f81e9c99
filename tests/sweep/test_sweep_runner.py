"""Running sweeps: rows, static groups, evaluators, progress, resume."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

from kdiff import sim, sweep

FRONT = "sensors.ranges_mm[1]"
WIDTHS = "controller.avoid.widths"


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


def test_a_sweep_over_a_static_field_compiles_one_batch_per_value(tasks, cfg):
    s = sweep.SweepSpec(cfg, tasks(2), (sweep.Axis("sim.max_steps", values=(15, 30)),))
    t = sweep.run_sweep(s, progress=False).table
    assert np.all(t["steps"][:2] <= 15) and np.any(t["steps"][2:] > 15)


def test_online_rule_with_zero_step_is_the_plain_rollout(tasks, cfg):
    axes = (sweep.Axis("robot.dt_s", values=(0.05, 0.1)),)
    plain = sweep.run_sweep(sweep.SweepSpec(cfg, tasks(2), axes), progress=False).table
    s = sweep.SweepSpec(
        cfg,
        tasks(2),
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


def test_an_output_directory_of_another_sweep_is_refused(tasks, tmp_path, spec, cfg):
    out = str(tmp_path / "run")
    sweep.run_sweep(spec, out, progress=False)
    other = sweep.SweepSpec(cfg, tasks(3), (sweep.Axis(FRONT, values=(60.0,)),))
    with pytest.raises(sweep.SweepError, match="another sweep"):
        sweep.run_sweep(other, out, progress=False)
