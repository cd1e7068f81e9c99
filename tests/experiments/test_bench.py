"""The benchmark scripts run at toy size and write the JSON they promise.

Speed is measured, never asserted: these tests check structure only.
"""

from __future__ import annotations

import json

from experiments import bench_optim, bench_rollout, reproduce


def test_bench_rollout_writes_rows_and_the_grad_cost_ratio(tmp_path):
    bench_rollout.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_rollout.json").read_text())
    assert [r["batch"] for r in data["rows"]] == [1, 8]
    assert all(r["robot_steps_per_s"] > 0 for r in data["rows"])
    assert all(r["kernel"] == "fast" for r in data["rows"])
    assert data["reference_rows"][0]["kernel"] == "ref"
    assert data["khepera_rows"][0]["preset"] == "khepera"
    assert not any(r["approx_math"] for r in data["rows"] + data["khepera_rows"])
    approx = data["approx_math_rows"]
    assert [r["preset"] for r in approx] == ["paper", "khepera"]
    assert all(r["approx_math"] and r["kernel"] == "fast" for r in approx)
    assert data["grad_cost_ratio_approx_math"] > 0
    assert [r["approx_math"] for r in data["sharded_rows"]] == [False, True]
    assert data["fusions_per_step"]["paper_fast_approx"] > 0
    row = data["rows"][0]
    assert row["rate_best"] >= row["rate_median"] >= row["rate_worst"] > 0
    assert isinstance(row["busy"], bool)
    assert data["grad_cost_ratio"] > 0
    assert data["limit"]["transcendentals_per_robot_step"] > 0
    assert data["fusions_per_step"]["paper_fast"] > 0
    assert 0.0 <= data["ga_overhead"]["overhead_share"] < 1.0
    assert data["sharded_rows"][0]["devices"] >= 1
    assert {"revision", "dirty"} <= set(data["provenance"]["git"])
    section = reproduce.bench_section(str(tmp_path))
    assert "robot-steps/s" in section


def test_bench_optim_measures_ga_evosax_and_full_horizon(tmp_path):
    bench_optim.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_optim.json").read_text())
    rows = data["rows"]
    assert rows["kdiff_ga"]["generations_per_s"] > 0
    assert rows["full_horizon_own_gate"]["steps_per_s"] > 0
    assert "evosax_simple_ga" in rows
    for name in ("k_adam_zeroth_order_k1_n16_fast", "memetic_p16_r2"):
        assert rows[name]["robot_steps_per_s"] > 0
        assert rows[name]["fraction_of_ga"] > 0
