"""Tests of experiments/reliability.py's report (the suites themselves are not run)."""

from __future__ import annotations

import pytest

from experiments import reliability


def fake_suite(failed_cases: int, failed_tests: int = 0, returncode: int = 0):
    return {
        "path": "tests/fuzz",
        "returncode": returncode,
        "tests": {"tried": 5, "failed": failed_tests, "failures": []},
        "cases": {
            "cli: --dt:error": {"tried": 4, "failed": failed_cases},
            "api: start:ok": {"tried": 2, "failed": 0},
        },
        "tail": "1 failed" if returncode else "",
    }


def test_the_table_counts_cases_by_class_and_in_all():
    text = reliability.markdown({"fuzz": fake_suite(0), "fault": None}, 30)
    assert "| cli: --dt:error | 4 | 0 |" in text
    assert "| **all** | **6** | **0** |" in text
    assert "5 tests, 0 failed" in text
    assert "Suite `fault`: not present" in text


@pytest.mark.parametrize(
    "suite", [fake_suite(1), fake_suite(0, failed_tests=1), fake_suite(0, 0, 1)]
)
def test_any_failure_makes_the_stage_fail(tmp_path, monkeypatch, suite):
    monkeypatch.setattr(reliability, "run_suite", lambda path, examples: suite)
    with pytest.raises(SystemExit, match="reliability: suite"):
        reliability.main(["--out", str(tmp_path), "--quick"])
    assert "| **all** |" in (tmp_path / "reliability.md").read_text()


def test_a_clean_run_writes_the_section_and_returns_0(tmp_path, monkeypatch):
    monkeypatch.setattr(reliability, "run_suite", lambda path, ex: fake_suite(0))
    assert reliability.main(["--out", str(tmp_path)]) == 0
    assert "150 examples per test" in (tmp_path / "reliability.md").read_text()
