"""The benchmark scripts run at toy size and write the JSON they promise.

Speed is measured, never asserted: these tests check structure only.
"""

from __future__ import annotations

import json
import os

import pytest

from experiments import bench_optim, bench_rollout, reproduce


@pytest.mark.slow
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
    pages = data["page_rows"]
    assert [r["glibc_tunables"] for r in pages] == ["", bench_rollout.HUGE_PAGES]
    assert all(r["ratio"] > 0 and r["minor_page_faults"] >= 0 for r in pages)
    assert data["fusions_per_step"]["paper_fast_approx"] > 0
    row = data["rows"][0]
    assert row["rate_best"] >= row["rate_median"] >= row["rate_worst"] > 0
    assert isinstance(row["busy"], bool)
    assert data["grad_cost_ratio"] > 0
    assert data["grad_cost_ratio_khepera"] > 0
    g = data["grad"]
    assert 0 < g["ratio_min"] <= data["grad_cost_ratio"] <= g["ratio_max"]
    assert data["limit"]["transcendentals_per_robot_step"] > 0
    assert data["fusions_per_step"]["paper_fast"] > 0
    g = data["ga_overhead"]
    assert 0.0 <= g["overhead_share_min"] <= g["overhead_share"] < 1.0
    assert g["overhead_share"] <= g["overhead_share_max"] < 1.0
    assert 0.0 <= g["difference_share_min"] <= g["difference_share"] < 1.0
    assert g["difference_share"] <= g["difference_share_max"] < 1.0
    assert 0 < g["no_rollout_generation"]["seconds_min"]
    assert 0 < g["one_program_generation"]["seconds_min"]
    assert 0 < g["speedup_over_one_program_min"] <= g["speedup_over_one_program"]
    assert g["speedup_over_one_program"] <= g["speedup_over_one_program_max"]
    assert data["sharded_rows"][0]["devices"] >= 1
    if hasattr(os, "sched_setaffinity"):
        pinned = data["one_core_rows"]
        assert [r["preset"] for r in pinned] == ["paper", "khepera"] * 2
        assert [r["approx_math"] for r in pinned] == [False, False, True, True]
        assert all(r["cores"] == 1 and r["robot_steps_per_s"] > 0 for r in pinned)
    assert {"revision", "dirty"} <= set(data["provenance"]["git"])
    section = reproduce.bench_section(str(tmp_path))
    assert "robot-steps/s" in section
    assert ("pinned to one core" in section) == bool(data["one_core_rows"])


@pytest.mark.slow
def test_bench_optim_measures_ga_evosax_and_full_horizon(tmp_path):
    bench_optim.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_optim.json").read_text())
    rows = data["rows"]
    assert rows["kdiff_ga"]["generations_per_s"] > 0
    assert rows["kdiff_ga_one_program"]["generations_per_s"] > 0
    assert rows["kdiff_ga"]["speedup_over_one_program"] > 0
    assert rows["full_horizon_own_gate"]["steps_per_s"] > 0
    assert "evosax_simple_ga" in rows
    for name in (
        "k_adam_k1_n4_fast",
        "k_adam_k1_n4_vmap",
        "k_adam_zeroth_order_k1_n16_fast",
        "memetic_p16_r2",
        "gradient_ga_p16_l2",
    ):
        row = rows[name]
        assert row["robot_steps_per_s"] > 0
        # The median of the rounds' ratios lies within their range.
        low_r, mid_r, high_r = (row[f"fraction_of_ga{s}"] for s in ("_min", "", "_max"))
        assert 0 < low_r <= mid_r <= high_r
        best_ratio = row["robot_steps_per_s"] / row["ga_robot_steps_per_s_in_rounds"]
        assert row["rounds"] == 1 and row["repeats"] == 3  # --quick: 1 round of 3
        low, mid, high = (row[f"seconds_{s}"] for s in ("min", "median", "max"))
        assert row["rate_best"] == pytest.approx(row["robot_steps_per_s"])
        assert 0 < low <= mid <= high and isinstance(row["busy"], bool)
        # One round: the ratio is the two best rates' ratio.
        assert mid_r == pytest.approx(best_ratio)
    gga = rows["gradient_ga_p16_l2"]
    assert isinstance(gga["gradient_taken"], bool)
    has_rate = "robot_steps_per_s_without_gradient" in gga
    assert has_rate == ("fraction_of_ga_without_gradient" in gga)
    if has_rate:
        other = gga["robot_steps_per_s_without_gradient"]
        in_rounds = gga["ga_robot_steps_per_s_in_rounds"]
        assert gga["fraction_of_ga_without_gradient"] == pytest.approx(
            other / in_rounds
        )
    for name in ("kdiff_ga", "evosax_simple_ga", "full_horizon_own_gate"):
        assert "fraction_of_ga" not in (rows[name] or {})


def test_others_cores_leaves_out_this_process_and_flags_a_busy_machine():
    from kdiff.studies import bench

    # 3 machine CPU-seconds over 2 s, 1 of them this process's: 1 other core.
    assert bench.others_cores((10.0, 1.0), (13.0, 2.0), 2.0) == 1.0
    assert bench.others_cores((10.0, 1.0), (10.5, 2.0), 2.0) == 0.0  # clamped
    assert bench.others_cores(None, (1.0, 1.0), 1.0) is None
    assert bench.machine_busy(1.5, cores=2) and not bench.machine_busy(0.5, cores=2)
    idle = bench.Timing((1.0,), 9.0, 9.0, others_cores=0.0)
    assert not idle.busy  # its own load does not make a benchmark busy
    assert bench.Timing((1.0,), 9.0, 9.0).busy  # no /proc/stat: the load decides
    cores = os.cpu_count() or 1
    assert bench.Timing((1.0,), 0.0, 0.0, others_cores=0.3 * cores).busy


def test_alternating_times_every_call_in_each_round_and_pooled_merges_them():
    from kdiff.studies import bench

    order = []
    calls = {"a": lambda: order.append("a"), "b": lambda: order.append("b")}
    timed = bench.alternating(calls, rounds=2, repeats=2)
    # Each round: a's warm-up and 2 calls, then b's; twice.
    assert order == ["a"] * 3 + ["b"] * 3 + ["a"] * 3 + ["b"] * 3
    assert [len(t.seconds) for t in timed["a"]] == [2, 2]
    merged = bench.pooled(timed["b"])
    assert merged.seconds == timed["b"][0].seconds + timed["b"][1].seconds
    assert merged.load_before == max(t.load_before for t in timed["b"])
    with pytest.raises(ValueError, match="rounds must be an int >= 1, got 0"):
        bench.alternating(calls, rounds=0)


def test_round_ratio_takes_each_rounds_best_over_best_then_the_median():
    from kdiff.studies import bench

    def t(*seconds):
        return bench.Timing(seconds, 0.0, 0.0, None)

    slow = [t(3.0, 2.0), t(9.0, 6.0), t(5.0)]  # bests 2, 6, 5
    fast = [t(1.0, 1.5), t(2.0), t(1.0)]  # bests 1, 2, 1
    # Per round 2/1, 6/2, 5/1: not the pooled bests' 2/1 or the means'.
    assert bench.round_ratio(slow, fast) == (3.0, 2.0, 5.0)
    # Rates of 10 units a call against 4: (10 / t) / (4 / t_slow) rounds.
    assert bench.round_ratio(slow, fast, 10 / 4) == (7.5, 5.0, 12.5)
    with pytest.raises(ValueError):
        bench.round_ratio(slow, fast[:2])


def test_gradient_cost_ratio_times_a_batch_of_runs_and_refuses_a_bad_batch():
    from helpers import toy_problem

    from kdiff.studies import bench

    cfg, sc = toy_problem()
    r = bench.gradient_cost_ratio(cfg, sc, "hard", rounds=1, repeats=1, batch=3)
    assert r.min <= r.median <= r.max and r.min > 0
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match=f"batch must be an int >= 1, got {bad}"):
            bench.gradient_cost_ratio(cfg, sc, batch=bad)
