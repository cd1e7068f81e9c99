"""Provenance: the git record, with results/ left out of "dirty"."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from kdiff.io import provenance

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="no git")


def _git(cwd, *args):
    subprocess.run(
        ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
        cwd=cwd,
        check=True,
        capture_output=True,
    )


def test_dirty_counts_code_changes_but_not_results(tmp_path):
    (tmp_path / "results").mkdir()
    (tmp_path / "code.py").write_text("x = 1\n")
    (tmp_path / "results" / "table.csv").write_text("a\n1\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-qm", "one")
    clean = provenance.git_revision(str(tmp_path))
    assert clean["revision"] and clean["dirty"] is False
    # A run rewrote its outputs: still the committed code.
    (tmp_path / "results" / "table.csv").write_text("a\n2\n")
    assert provenance.git_revision(str(tmp_path))["dirty"] is False
    # The code itself changed: dirty.
    (tmp_path / "code.py").write_text("x = 2\n")
    assert provenance.git_revision(str(tmp_path))["dirty"] is True


def test_outside_a_checkout_the_record_is_unknown(tmp_path):
    assert provenance.git_revision(str(tmp_path)) == {"revision": None, "dirty": None}


def test_the_record_names_the_environment_tuning(monkeypatch):
    # The Makefile exports GLIBC_TUNABLES (huge pages for malloc); a result
    # must say whether it ran with it, as it says which XLA flags it ran with.
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=1")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=")
    record = provenance.provenance()
    assert record["glibc_tunables"] == "glibc.malloc.hugetlb=1"
    assert record["xla_flags"] == "--xla_cpu_experimental_ynn_fusion_type="
    monkeypatch.delenv("GLIBC_TUNABLES")
    assert provenance.provenance()["glibc_tunables"] == ""
