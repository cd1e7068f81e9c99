"""The reproduce driver runs stages and assembles results/README.md."""

from __future__ import annotations

import json

import pytest

from experiments import reproduce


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
    with pytest.raises(SystemExit, match="nonsense"):
        reproduce.main(["--only", "nonsense", "--out", str(tmp_path)])
