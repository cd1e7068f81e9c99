"""The reproduce driver runs stages and assembles results/README.md."""

from __future__ import annotations

import json
import os

import pytest

from experiments import reproduce
from kdiff.cli import UsageError


def test_reproduce_assembles_the_report_from_the_stages_run(tmp_path):
    reproduce.main(["--quick", "--only", "example", "--out", str(tmp_path)])
    report = (tmp_path / "README.md").read_text()
    assert report.startswith("# kdiff results")
    assert "QUICK toy-size run" in report
    assert "## Example trajectory" in report
    assert "![example trajectory](example_trajectory.png)" in report
    prov = json.loads((tmp_path / "reproduce_provenance.json").read_text())
    assert "example trajectory" in prov["timings_s"]
    assert prov["git"]["revision"]


def test_every_stage_module_exists_and_has_main():
    import importlib

    for module, _, _ in reproduce.STAGES:
        assert callable(importlib.import_module(module).main), module


def test_an_unknown_stage_name_is_an_error(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(UsageError, match="nonsense"):
        reproduce.main(["--only", "nonsense", "--out", str(out)])
    assert not out.exists()  # refused before anything is written


def _rerun_example(out, timings: dict, **record) -> dict:
    """``--quick --only example`` after a last run recording ``timings``
    (and ``record``'s fields); the new reproduce_provenance.json."""
    last = {
        "quick": True,
        "git": {"revision": "1234567" + "0" * 33, "dirty": False},
        "utc": "2026-01-01T00:00:00+00:00",
        "timings_s": timings,
        **record,
    }
    (out / "reproduce_provenance.json").write_text(json.dumps(last))
    reproduce.main(["--quick", "--only", "example", "--out", str(out)])
    return json.loads((out / "reproduce_provenance.json").read_text())


def test_a_partial_run_keeps_the_other_stages_revisions(tmp_path):
    old = "abcdef1" + "0" * 33
    prov = _rerun_example(
        tmp_path,
        {"Table 2 (optimisation)": 5.0, "example trajectory": 1.0},
        stage_revisions={"Table 2 (optimisation)": old},
    )
    now = prov["git"]["revision"]
    assert prov["stage_revisions"] == {
        "Table 2 (optimisation)": old,
        "example trajectory": now,
    }
    report = (tmp_path / "README.md").read_text()
    assert "| Table 2 (optimisation) | 5.0 | `abcdef1` |" in report
    assert "| example trajectory | " in report and f"`{now[:7]}` |" in report


def test_a_record_without_revisions_falls_back_to_each_stage_s_own(tmp_path):
    own = "feedbee" + "0" * 33
    (tmp_path / "table2_provenance.json").write_text(
        json.dumps({"git": {"revision": own, "dirty": False}})
    )
    prov = _rerun_example(
        tmp_path, {"Table 2 (optimisation)": 5.0, "gradient quality": 2.0}
    )
    revisions = prov["stage_revisions"]
    assert revisions["Table 2 (optimisation)"] == own
    # No file of its own: unknown, not the last run's (it may have been partial).
    assert revisions["gradient quality"] is None
    assert "| gradient quality | 2.0 | `?` |" in (tmp_path / "README.md").read_text()


def test_assemble_rebuilds_the_report_from_the_fragments_without_running(tmp_path):
    (tmp_path / "distribution.md").write_text("## Distribution fragment\n")
    record = {"git": {"revision": "abc1234" + "0" * 33}, "timings_s": {"total": 12.5}}
    (tmp_path / "distribution_provenance.json").write_text(json.dumps(record))
    reproduce.main(["--assemble", "--out", str(tmp_path)])
    report = (tmp_path / "README.md").read_text()
    assert "## Distribution fragment" in report and "--assemble" in report
    # The stage keeps its own provenance's time and revision; no other ran.
    assert "| conclusions fitted to a task distribution | 12.5 | `abc1234` |" in report
    assert not (tmp_path / "example.md").exists()
    with pytest.raises(UsageError, match="--assemble"):
        reproduce.main(["--assemble", "--only", "example", "--out", str(tmp_path)])


def test_the_time_section_sets_each_batch_against_the_benchmark_at_its_size(tmp_path):
    bench = {
        "rows": [
            {"batch": 1, "robot_steps_per_s": 1e5},
            {"batch": 100, "robot_steps_per_s": 1e7},
        ],
        "khepera_rows": [{"preset": "khepera", "batch": 100, "robot_steps_per_s": 5e6}],
    }
    assert reproduce.bench_rate(bench, "paper", 10) == pytest.approx(1e6)
    assert reproduce.bench_rate(bench, "paper", 1000) == pytest.approx(1e7)
    assert reproduce.bench_rate(bench, "khepera", 10) == pytest.approx(5e5)
    (tmp_path / "bench_rollout.json").write_text(json.dumps(bench))
    work = {
        "preset": "paper",
        "part": "rows",
        "method": "ga",
        "runs": 25,
        "num_steps": 22,
        "robot_steps": 2e6,
        "gradient_robot_steps": 0.0,
        "seconds": 4.0,
        "compile_s": 1.5,
        "robots_per_step": 10.0,
    }
    record = {"work": [work], "timings_s": {"total": 9.0}}
    (tmp_path / "table2_provenance.json").write_text(json.dumps(record))
    section = reproduce.time_section(str(tmp_path))
    assert section.startswith("## Where the time goes")
    assert (
        "| paper | rows | ga | 25 | 10 | 2e+06 (0) | 4.0 | 5e+05 | 1e+06 | 50.0% "
        "| 1.5 |" in section
    )
    assert "of the stage's 9 s" in section
    (tmp_path / "bench_rollout.json").unlink()  # not a whole benchmark record
    reproduce.main(["--assemble", "--out", str(tmp_path)])
    assert "## Where the time goes" in (tmp_path / "README.md").read_text()


def test_a_batch_below_half_the_benchmark_says_whether_gradients_or_the_rest():
    w = {
        "robot_steps": 1e6,
        "gradient_robot_steps": 0.0,
        "seconds": 1.0,
        "num_steps": 10,
    }
    assert reproduce.why_below_half(w, 1.5e6, 3.0) == ""  # at 67%: no reason due
    assert reproduce.why_below_half(w, None, 3.0) == ""
    # 1e6 forward robot-steps at 4e6/s: 0.25 s of rollouts, 75 ms a step else.
    assert reproduce.why_below_half(w, 4e6, 3.0) == (
        "beyond the benchmark's rollouts: 75% of its time, 75.0 ms a step"
    )
    # Half of them under value_and_grad at 3 forward each: 0.5 + 1.5 = 2e6
    # forward-equivalents, 0.5 s at 4e6/s: the gradients.
    w["gradient_robot_steps"] = 5e5
    assert reproduce.why_below_half(w, 4e6, 3.0) == (
        "gradients: 50% of its robot-steps under value_and_grad at 3.0 forward "
        "each (50% of its time)"
    )
    assert reproduce.why_below_half(w, 4e6, None) == (
        "beyond the benchmark's rollouts: 75% of its time, 75.0 ms a step; 50% of "
        "its robot-steps under value_and_grad"
    )


def test_the_stages_share_a_fresh_compilation_cache_removed_afterwards(monkeypatch):
    updates = []
    monkeypatch.setattr(
        reproduce.jax.config, "update", lambda name, value: updates.append(name)
    )
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    with reproduce.compilation_cache() as path:
        assert os.path.isdir(path)
        assert os.environ["JAX_COMPILATION_CACHE_DIR"] == path
        assert os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "0"
    assert not os.path.exists(path)
    assert "JAX_COMPILATION_CACHE_DIR" not in os.environ
    assert "jax_compilation_cache_dir" in updates
    # One already set (a test run's, a user's) is used as it is and kept.
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(path) + "-user")
    updates.clear()
    with reproduce.compilation_cache() as kept:
        assert kept == str(path) + "-user"
    assert os.environ["JAX_COMPILATION_CACHE_DIR"] == kept and not updates
