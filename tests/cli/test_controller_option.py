"""``--controller FILE`` in ``simulate`` and ``drive``: a whole controller file."""

from __future__ import annotations

import json

import numpy as np
import pytest

import kdiff
from kdiff import cli
from kdiff.cli import args as cli_args
from kdiff.io import save_controller

CMD = ["simulate", "--start", "0,0", "--target", "300,0", "--max-steps", "60"]


@pytest.fixture(scope="module")
def five_sets(tmp_path_factory):
    path = tmp_path_factory.mktemp("controller") / "five.npz"
    save_controller(path, kdiff.preset("paper", sets_per_input=5))
    return path


def test_simulate_runs_a_whole_controller_file(five_sets, capsys):
    assert cli.main([*CMD, "--json"]) == 0
    paper = json.loads(capsys.readouterr().out)
    assert cli.main([*CMD, "--json", "--controller", str(five_sets)]) == 0
    finer = json.loads(capsys.readouterr().out)
    # The 5-set controller starts from the paper's surface: close, not equal.
    assert finer["path_length_mm"] != paper["path_length_mm"]
    assert abs(finer["path_length_mm"] - paper["path_length_mm"]) < 30.0


def test_the_controller_file_replaces_the_memberships_and_the_rules(five_sets):
    ns = cli_args.argparse.Namespace(conclusions=None, controller=str(five_sets))
    cfg = cli_args.apply_controller(ns, kdiff.preset("paper"))
    assert np.shape(cfg.controller.avoid.centers) == (3, 5)
    assert np.shape(cfg.controller.avoid.conclusions) == (125, 2)


def test_bad_controller_options_are_one_line_usage_errors(five_sets, tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    for extra in (
        ["--controller", str(bad)],
        ["--controller", str(tmp_path / "missing.npz")],
        ["--controller", str(five_sets), "--conclusions", str(five_sets)],
    ):
        assert cli.main([*CMD, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1, err
        assert "--controller" in err, err


def test_drive_takes_the_option_too():
    import argparse

    from kdiff.cli import hardware

    parser = argparse.ArgumentParser()
    hardware.add_parsers(parser.add_subparsers(dest="command"))
    ns = parser.parse_args(["drive", "--port", "loop://", "--target", "1,1"])
    assert ns.controller is None and ns.conclusions is None


def test_optimize_refuses_a_controller_file_it_could_not_write_back(five_sets, capsys):
    cmd = ["optimize", "--start", "0,0", "--target", "300,0", "--method", "ga"]
    assert cli.main([*cmd, "--budget", "200000", "--controller", str(five_sets)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--controller" in err
