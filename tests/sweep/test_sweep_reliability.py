"""Sweeps that are not silently wrong: issue 12's sweep defects, one test each.

Chunks know their sweep (a directory without its manifest never lends rows
to another configuration), corrupt files are refused by name and never
unpickled, rows are validated like ``simulate``, a sweep too large for memory
is refused before anything is allocated, one output directory takes one
sweep at a time, and the command line answers every bad input with one line
and exit status 2.
"""

from __future__ import annotations

import dataclasses
import os
import socket

import pytest
from helpers import free_port
from sweep_specs import FRONT, sweep_toml

import kdiff
from kdiff import cli, sweep
from kdiff.sweep import devices, spec_checks
from kdiff.world.scenario import make_scenario, stack

TOML = sweep_toml(tasks=1, max_steps=20, axes=[{"path": FRONT, "values": [50, 300]}])


@pytest.fixture(scope="module")
def cfg():
    return kdiff.preset("paper", "long", max_steps=30)


def scenarios():
    return stack(
        [
            make_scenario((0, 0), (300, 400), [(100, 100)]),
            make_scenario((0, 0), (400, 0), [(200, 10)]),
        ]
    )


def make_spec(cfg, fronts=(50.0, 150.0, 300.0)):
    return sweep.SweepSpec(
        cfg, scenarios(), (sweep.Axis(FRONT, values=fronts),), chunk_size=2
    )


class Interrupt(Exception):
    pass


def stop_after_first(info):
    if info.index == 0:
        raise Interrupt


def interrupted_run(spec, out) -> list[str]:
    """Store the first chunk of ``spec`` in ``out``; the chunk files."""
    with pytest.raises(Interrupt):
        sweep.run_sweep(spec, out, progress=False, on_chunk=stop_after_first)
    return sorted(os.listdir(os.path.join(out, "chunks")))


def run_cli(tmp_path, capsys, *args) -> str:
    """``kdiff sweep`` with ``args``: assert exit 2 and one line; the line."""
    assert cli.main(["sweep", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("kdiff: error: "), err
    assert "Traceback" not in err and "pickle" not in err
    return err


def write_toml(tmp_path, text=TOML) -> str:
    path = tmp_path / "s.toml"
    path.write_text(text)
    return str(path)


# ---------------------------------------------------------------------------
# Chunks carry their own fingerprint; corrupt files are refused by name.


def test_chunks_without_a_manifest_are_never_lent_to_another_sweep(tmp_path, cfg):
    out = str(tmp_path / "run")
    spec = make_spec(cfg)
    interrupted_run(spec, out)
    os.remove(os.path.join(out, "manifest.json"))
    other = make_spec(cfg, fronts=(60.0, 150.0, 300.0))  # as many rows
    with pytest.raises(sweep.SweepError, match="belongs to another sweep"):
        sweep.run_sweep(other, out, progress=False)
    # The sweep that wrote them still resumes from them.
    resumed = sweep.run_sweep(spec, out, progress=False)
    assert resumed.info["rows_resumed"] == 2
    expected = sweep.run_sweep(spec, progress=False).table
    assert sweep.csv_text(resumed.table) == sweep.csv_text(expected)


def test_a_corrupt_manifest_is_refused_by_name(tmp_path, cfg):
    out = tmp_path / "run"
    out.mkdir()
    (out / "manifest.json").write_bytes(b"\x00\x80 not json")
    with pytest.raises(sweep.SweepError, match="manifest.json is corrupt") as e:
        sweep.run_sweep(make_spec(cfg), str(out), progress=False)
    assert "pickle" not in str(e.value)


@pytest.mark.parametrize(
    "damage",
    [
        lambda data: data[: len(data) // 2],  # truncated
        lambda data: b"garbage, not an npz",  # numpy would suggest unpickling it
        lambda data: b"",  # zero bytes
    ],
    ids=["truncated", "garbage", "empty"],
)
def test_a_corrupt_chunk_is_refused_by_name_and_never_unpickled(tmp_path, cfg, damage):
    out = str(tmp_path / "run")
    spec = make_spec(cfg)
    (name,) = interrupted_run(spec, out)
    path = os.path.join(out, "chunks", name)
    with open(path, "rb") as fh:
        data = fh.read()
    with open(path, "wb") as fh:
        fh.write(damage(data))
    with pytest.raises(sweep.SweepError, match=f"{name} is not a readable chunk") as e:
        sweep.run_sweep(spec, out, progress=False)
    assert "pickle" not in str(e.value)


def test_a_corrupt_chunk_gives_one_line_on_the_command_line(tmp_path, capsys):
    toml, out = write_toml(tmp_path), str(tmp_path / "out")
    assert cli.main(["sweep", toml, "--out", out, "--quiet"]) == 0
    chunks = os.path.join(out, "chunks")
    for name in os.listdir(chunks):
        with open(os.path.join(chunks, name), "wb") as fh:
            fh.write(b"PK\x03\x04 truncated")
    err = run_cli(tmp_path, capsys, toml, "--out", out, "--quiet")
    assert "not a readable chunk" in err


# ---------------------------------------------------------------------------
# One sweep at a time in one directory.


def test_a_second_sweep_into_a_busy_directory_is_refused_at_once(tmp_path, cfg):
    out = str(tmp_path / "run")
    spec = make_spec(cfg)
    errors = []

    def start_another(info):
        if info.index == 0:
            with pytest.raises(sweep.SweepError, match="in use by another") as e:
                sweep.run_sweep(spec, out, progress=False)
            errors.append(str(e.value))

    sweep.run_sweep(spec, out, progress=False, on_chunk=start_another)
    assert len(errors) == 1 and f"process {os.getpid()}" in errors[0]
    # The lock goes with the run: the directory is free again.
    assert sweep.run_sweep(spec, out, progress=False).info["rows_computed"] == 0


# ---------------------------------------------------------------------------
# Rows are validated like `simulate`.


def one_obstacle_in_the_way():
    return stack([make_scenario((0, 100), (300, 100), [(150, 100)])])


@pytest.mark.parametrize(
    "path, values, match",
    [
        ("scenario.sides", (50.0, 350.0), "'scenario.sides' = 350.0.*: start"),
        ("scenario.start[0]", (0.0, 150.0), r"'scenario.start\[0\]' = 150.0"),
        ("scenario.target[0]", (300.0, 160.0), r"target \(160.0, 100.0\) is inside"),
        ("scenario.centers[0,0]", (150.0, 300.0), r"centers.*= 300.0.*: target"),
        ("robot.radius_mm", (0.0, 130.0), "'robot.radius_mm' = 130.0.*radius 130"),
    ],
)
def test_an_axis_that_puts_start_or_target_in_an_obstacle_is_refused(
    cfg, path, values, match
):
    axes = (sweep.Axis(path, values=values),)
    with pytest.raises(sweep.SweepError, match=match) as e:
        sweep.SweepSpec(cfg, one_obstacle_in_the_way(), axes)
    assert "inside obstacle[0]" in str(e.value) and "scenario #0" in str(e.value)


def test_axes_that_keep_every_row_clear_are_accepted(cfg):
    axes = (
        sweep.Axis("scenario.sides", values=(20.0, 60.0)),
        sweep.Axis("scenario.start[0]", low=-50.0, high=20.0, num=3),
        sweep.Axis("robot.radius_mm", values=(0.0, 60.0)),
    )
    spec = sweep.SweepSpec(cfg, one_obstacle_in_the_way(), axes)
    assert spec_checks.design_size(spec) == 12


def test_a_base_scenario_in_an_obstacle_is_refused_by_its_index(cfg):
    clear = make_scenario((0, 0), (300, 400), [(100, 100)])
    bad = dataclasses.replace(clear, start=clear.start.at[:2].set(100.0))
    with pytest.raises(sweep.SweepError, match="scenario #1: start"):
        sweep.SweepSpec(cfg, stack([clear, bad]), (sweep.Axis(FRONT, values=(50.0,)),))


# ---------------------------------------------------------------------------
# Bad values and sizes.


def test_max_steps_true_is_refused_in_toml_and_through_the_api(tmp_path, capsys, cfg):
    text = TOML.replace("max_steps = 20", "max_steps = true")
    err = run_cli(
        tmp_path, capsys, write_toml(tmp_path, text), "--out", str(tmp_path / "o")
    )
    assert "max_steps must be a number, got true" in err
    with pytest.raises(ValueError, match="max_steps"):
        sim = dataclasses.replace(cfg.sim, max_steps=True)
        sweep.SweepSpec(
            dataclasses.replace(cfg, sim=sim),
            scenarios(),
            (sweep.Axis(FRONT, values=(50.0,)),),
        )


def test_a_grid_too_large_for_memory_is_refused_before_allocating(cfg):
    axes = (
        sweep.Axis("robot.dt_s", low=0.01, high=0.1, num=10**6),
        sweep.Axis(FRONT, low=50.0, high=300.0, num=10**6),
    )
    with pytest.raises(sweep.SweepError, match=r"2,000,000,000,000 rows .* GiB"):
        sweep.SweepSpec(cfg, scenarios(), axes)


def test_the_size_estimate_counts_rows_columns_and_the_budget(cfg, monkeypatch):
    spec = make_spec(cfg)
    assert spec_checks.design_size(spec) == 3
    monkeypatch.setattr(spec_checks, "memory_budget_bytes", lambda: 1000)
    with pytest.raises(sweep.SweepError, match=r"6 rows \(3 points x 2 scenarios\)"):
        make_spec(cfg)


def test_a_toml_file_that_is_not_utf8_gives_one_line(tmp_path, capsys):
    path = tmp_path / "latin1.toml"
    path.write_bytes(TOML.replace("paper", "p\xe4per").encode("latin-1"))
    err = run_cli(tmp_path, capsys, str(path), "--out", str(tmp_path / "o"))
    assert "not UTF-8 text (byte 0xe4" in err


@pytest.mark.parametrize("below", ["file", "file/deeper"])
def test_out_below_a_file_gives_one_line(tmp_path, capsys, below):
    (tmp_path / "file").write_text("x")
    out = str(tmp_path / "file" / "run" if below == "file" else tmp_path / below / "r")
    err = run_cli(tmp_path, capsys, write_toml(tmp_path), "--out", out)
    assert "--out:" in err and "which is not a directory" in err


# ---------------------------------------------------------------------------
# The coordinator of a multi-process run is checked first.


@pytest.mark.parametrize("address", ["notaport", "host:", ":123", "h:99999", "h:x"])
def test_a_malformed_coordinator_gives_one_line(tmp_path, capsys, address):
    err = run_cli(
        tmp_path,
        capsys,
        write_toml(tmp_path),
        "--out",
        str(tmp_path / "o"),
        "--coordinator",
        address,
    )
    assert f"--coordinator: {address!r} is not HOST:PORT" in err


def test_an_unreachable_coordinator_fails_fast_with_one_line(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setattr(devices, "COORDINATOR_WAIT_S", 0.5)
    address = f"127.0.0.1:{free_port()}"  # nobody listens there
    args = ["--coordinator", address, "--num-processes", "2", "--process-id", "1"]
    err = run_cli(
        tmp_path, capsys, write_toml(tmp_path), "--out", str(tmp_path / "o"), *args
    )
    assert f"{address!r} unreachable after 0.5 s" in err


def test_process_zero_needs_its_coordinator_port_free(tmp_path, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        address = f"127.0.0.1:{busy.getsockname()[1]}"
        args = ["--coordinator", address, "--num-processes", "2", "--process-id", "0"]
        err = run_cli(
            tmp_path, capsys, write_toml(tmp_path), "--out", str(tmp_path / "o"), *args
        )
    assert "cannot listen there" in err
