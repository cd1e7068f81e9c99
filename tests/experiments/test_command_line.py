"""Every experiment's command line: bad input is one line and exit status 2.

``python -m experiments.<name>`` runs ``_common.command_line(main, name)``,
which turns a refused option, or a value the script's checks refuse (a
UsageError naming the option and value, an unusable ``--out`` included),
into ``experiments.<name>: error: ...`` on stderr, with no traceback, before
anything is written. Any other exception keeps its traceback.
"""

from __future__ import annotations

import importlib
import pathlib
import subprocess
import sys

import pytest

from experiments import _common

ROOT = pathlib.Path(__file__).resolve().parents[2]
NAMES = sorted(
    p.stem for p in (ROOT / "experiments").glob("*.py") if not p.stem.startswith("_")
)


def _run(monkeypatch, capsys, name: str, argv: list[str]) -> tuple[int, str]:
    module = importlib.import_module(f"experiments.{name}")
    monkeypatch.setattr(sys, "argv", [f"{name}.py", *argv])
    with pytest.raises(SystemExit) as exit_info:
        _common.command_line(module.main, name)
    return exit_info.value.code, capsys.readouterr().err


@pytest.mark.parametrize("name", NAMES)
def test_every_experiment_runs_through_command_line(name):
    source = (ROOT / "experiments" / f"{name}.py").read_text()
    assert f'_common.command_line(main, "{name}")' in source
    assert "argparse.ArgumentParser(" not in source  # _common.ArgumentParser


@pytest.mark.parametrize("name", NAMES)
def test_an_unknown_option_is_one_line_and_exit_2(monkeypatch, capsys, name):
    code, err = _run(monkeypatch, capsys, name, ["--no-such-option"])
    assert code == 2
    assert err.startswith(f"experiments.{name}: error: ")
    assert "--no-such-option" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("name", "argv", "says"),
    [
        ("bench_optim", ["--population", "2"], "--population must be an int >= 3"),
        ("bench_optim", ["--repeats", "0"], "--repeats must be an int >= 1, got 0"),
        ("bench_rollout", ["--batches", "1,x"], "--batches: 'x' is not an integer"),
        ("bench_rollout", ["--grad-batch", "0"], "--grad-batch must be an int >= 1"),
        ("reproduce", ["--only", "nonsense"], "unknown stage(s) nonsense"),
        ("table2", ["--seeds", "1"], "--seeds must be an int >= 2, got 1"),
        (
            "table2",
            ["--long-generations", "22"],
            "--long-generations must be 0 (none) or more than --generations (22)",
        ),
        ("table1", ["--max-steps", "0"], "--max-steps must be an int >= 1, got 0"),
        ("montecarlo", ["--n", "1"], "--n must be an int >= 2, got 1"),
        ("montecarlo", ["--variants", "paper/nope"], "--variants: unknown variants"),
        ("distribution", ["--seeds", "0"], "--seeds must be an int >= 1, got 0"),
        ("gradient_check", ["--num-states", "0"], "--num-states must be an int >= 1"),
        ("table1", ["--presets", "x"], "--presets: 'x' is not a preset"),
        ("table2", ["--presets", "paper,y"], "--presets: 'y' is not a preset"),
        ("distribution", ["--presets", "w"], "--presets: 'w' is not a preset"),
        ("estimator_probe", ["--presets", "z"], "--presets: 'z' is not a preset"),
        ("estimator_probe", ["--rows", "x"], "--rows: 'x' is not an integer"),
        ("estimator_probe", ["--rows", "5,7"], "--rows: Table 2 has rows 1-5"),
        ("budget_floor", ["--rows", "6"], "--rows: Table 2 has rows 1-5"),
        ("budget_floor", ["--population", "2"], "--population must be an int >= 4"),
        ("endgame", ["--rows", "2,9"], "--rows: Table 2 has rows 1-5"),
        ("endgame", ["--seeds", "1"], "--seeds must be an int >= 2, got 1"),
        (
            "endgame",
            ["--conclusions", "/no/such.npz"],
            "--conclusions: '/no/such.npz' does not exist",
        ),
        ("bench_sweep", ["--devices", "1,x"], "--devices: 'x' is not an integer"),
        ("animation", ["--preset", "q"], "invalid choice: 'q'"),
    ],
)
def test_a_bad_value_names_the_option_and_writes_nothing(
    monkeypatch, capsys, tmp_path, name, argv, says
):
    out = tmp_path / "out"
    code, err = _run(monkeypatch, capsys, name, [*argv, "--out", str(out)])
    assert code == 2 and says in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize(
    ("name", "work"),
    [("bench_optim", "_ga_generation_call"), ("reliability", "run_suite")],
)
def test_an_unusable_out_fails_before_any_work(
    monkeypatch, capsys, tmp_path, name, work
):
    module = importlib.import_module(f"experiments.{name}")

    def no_work(*args, **kwargs):
        raise AssertionError(f"{work} ran before --out was checked")

    monkeypatch.setattr(module, work, no_work)
    below_a_file = tmp_path / "file"
    below_a_file.write_text("")
    argv = ["--quick", "--out", str(below_a_file / "out")]
    code, err = _run(monkeypatch, capsys, name, argv)
    assert code == 2 and err.startswith(f"experiments.{name}: error: --out ")
    assert "Not a directory" in err and len(err.strip().splitlines()) == 1


def test_exit_status_and_that_a_bug_keeps_its_traceback(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["x.py"])
    for returned, status in ((3, 3), ({"rows": []}, 0), (None, 0)):
        with pytest.raises(SystemExit) as exit_info:
            _common.command_line(lambda argv, r=returned: r, "fake")
        assert exit_info.value.code == status

    def refused(argv):
        raise _common.UsageError("--field must be >= 1, got 0\nsecond line")

    with pytest.raises(SystemExit) as exit_info:
        _common.command_line(refused, "fake")
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert err == "experiments.fake: error: --field must be >= 1, got 0\\nsecond line\n"
    for bug in (ValueError("operands could not be broadcast"), OSError("disk full")):

        def buggy(argv, bug=bug):
            raise bug

        with pytest.raises(type(bug)):  # not turned into a usage error
            _common.command_line(buggy, "fake")


def test_the_real_entry_point_exits_2_with_one_line(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.bench_optim", "--repeats", "0"]
        + ["--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "experiments.bench_optim: error: --repeats must be an int >= 1, got 0"
    ]
    assert not out.exists()
