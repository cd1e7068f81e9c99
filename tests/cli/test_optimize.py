"""Tests of ``python -m kdiff optimize``: input errors, the summary, --out,
--plot, progress, Table 2's seed keys, Ctrl-C and --resume.

Every run is tiny: Table 2's first row over 40-step rollouts, the GA of
Table 2 (64 robots) for two generations, two seeds, in-process, so the GA's
kernels compile once for the whole file.
"""

from __future__ import annotations

import contextlib
import io
import json
import os

import jax
import numpy as np
import pytest

import kdiff
from kdiff import cli
from kdiff.io import checkpoint
from kdiff.io import conclusions as conclusion_files
from kdiff.model.controllers import Conclusions
from kdiff.optim.genetic import default_ga_params, genetic
from kdiff.optim.objective import ObjectiveWeights
from kdiff.studies import compare, protocol

MAX_STEPS = 40
BUDGET = (64 + 2 * 62) * MAX_STEPS + 39  # two generations fit, a third does not
TINY = ["--table2-row", "1", "--max-steps", str(MAX_STEPS), "--method", "ga"]
RUN = [*TINY, "--budget", str(BUDGET), "--seeds", "2", "--checkpoint-every", "1"]


def run_main(*args):
    """``(exit status, stdout, stderr)`` of ``python -m kdiff optimize ARGS``."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(["optimize", *args])
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """One uninterrupted run with --json, --out and --plot."""
    tmp = tmp_path_factory.mktemp("optimize")
    out, plot = tmp / "a.npz", tmp / "a.png"
    rc, stdout, stderr = run_main(
        *RUN, "--json", "--out", str(out), "--plot", str(plot)
    )
    assert rc == 0, stderr
    return json.loads(stdout), stderr, out, plot


def test_json_reports_the_method_budget_and_every_seed(full_run):
    result, _, out, plot = full_run
    assert result["method"] == "ga" and result["budget"] == BUDGET
    assert result["num_steps"] == 2
    assert result["robot_steps"] == (64 + 2 * 62) * MAX_STEPS <= BUDGET
    assert result["robot_steps_total"] == 2 * result["robot_steps"]
    assert result["seeds"] == 2 and len(result["per_seed"]) == 2
    assert result["table2_row"] == 1 and result["tasks"] is None
    assert result["out"] == str(out) and result["plot"] == str(plot)
    for row in result["per_seed"]:
        assert set(row) >= {"best_cost", "cost", "distance_mm", "success_rate"}
        assert row["best_cost"] <= result["default"]["cost"]
    best = min(r["best_cost"] for r in result["per_seed"])
    assert result["best_cost"] == best
    assert result["config"]["max_steps"] == MAX_STEPS


def test_the_runs_are_table2s_ga_row_bit_for_bit(full_run):
    """The seed keys, GA and re-simulation Table 2's GA row uses, called directly."""
    result, _, out, _ = full_run
    cfg = kdiff.preset("paper", max_steps=MAX_STEPS)
    row = kdiff.paper.table2()[0]
    radius = float(cfg.robot.radius_mm)
    scenario = kdiff.make_scenario(
        (0.0, 0.0), row.target_mm, [row.obstacle_mm], robot_radius_mm=radius
    )
    budgets = compare.Budgets(
        ga_generations=2, ga_params=default_ga_params(), ga_seeds=2
    )
    keys = compare.seed_keys(jax.random.fold_in(jax.random.key(0), 0), budgets)
    x0 = Conclusions.of(cfg.controller)
    problem = (cfg, scenario, ObjectiveWeights())
    runs = protocol.run_seeds(
        genetic(cfg, scenario, budgets.ga_params), keys, x0, 2, problem=problem
    )
    with np.load(out) as saved:
        for s, best in enumerate(runs.best):
            np.testing.assert_array_equal(saved[f"seed{s}/avoid"], best.avoid)
            np.testing.assert_array_equal(saved[f"seed{s}/goal"], best.goal)
            m = compare.resimulate(cfg, scenario, best)
            assert result["per_seed"][s]["distance_mm"] == float(m.path_length_mm)
        np.testing.assert_array_equal(
            saved["history/best_cost"], runs.history["best_cost"]
        )
    assert result["robot_steps"] == runs.robot_steps


def test_out_loads_in_simulate_and_keeps_its_metadata(full_run, capsys):
    result, _, out, _ = full_run
    avoid, goal = conclusion_files.load_conclusions(str(out))
    with np.load(out) as saved:
        best = result["best_seed"]
        np.testing.assert_array_equal(avoid, saved[f"seed{best}/avoid"])
        np.testing.assert_array_equal(goal, saved[f"seed{best}/goal"])
    meta = conclusion_files.conclusion_metadata(str(out))
    assert meta["method"] == "ga" and meta["budget"] == BUDGET
    assert meta["seeds"] == 2
    assert [r["best_cost"] for r in meta["per_seed"]] == [
        r["best_cost"] for r in result["per_seed"]
    ]
    assert "git" in meta["provenance"]
    rc = cli.main(
        [
            "simulate",
            "--start",
            "0,0",
            "--target",
            "300,400",
            "--obstacle",
            "100,100",
            "--max-steps",
            str(MAX_STEPS),
            "--json",
            "--conclusions",
            str(out),
        ]
    )
    simulated = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert simulated["path_length_mm"] == pytest.approx(
        result["per_seed"][result["best_seed"]]["distance_mm"], rel=1e-5
    )


def test_plot_is_a_compact_png_and_the_checkpoints_are_gone(full_run):
    _, _, out, plot = full_run
    data = plot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) < 200_000
    assert not os.path.exists(str(out) + ".ckpt")
    assert sorted(os.listdir(out.parent)) == ["a.npz", "a.png"]


def test_progress_shows_robot_steps_per_second_and_the_best_cost(full_run):
    _, stderr, _, _ = full_run
    assert "robot-step/s" in stderr and "best=" in stderr and "seed=2/2" in stderr


def test_the_summary_is_one_line_on_stdout(tmp_path):
    rc, stdout, stderr = run_main(*RUN, "--quiet")
    assert rc == 0 and stderr == ""
    lines = stdout.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ga on Table 2 row 1: best cost ")
    assert f"{(64 + 2 * 62) * MAX_STEPS} of {BUDGET} robot-steps" in lines[0]


@contextlib.contextmanager
def interrupted_after_first_checkpoint(monkeypatch):
    """Ctrl-C right after the first checkpoint is written."""
    original = checkpoint.save

    def save_then_interrupt(*args, **kwargs):
        original(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "save", save_then_interrupt)
    yield
    monkeypatch.setattr(checkpoint, "save", original)


def test_resume_after_ctrl_c_gives_the_uninterrupted_result(
    full_run, tmp_path, monkeypatch
):
    result, _, full_out, _ = full_run
    out = tmp_path / "b.npz"
    args = [*RUN, "--json", "--quiet", "--out", str(out)]
    with interrupted_after_first_checkpoint(monkeypatch):
        rc, stdout, stderr = run_main(*args)
    assert rc == 130 and stdout == ""
    assert stderr.splitlines() == [
        f"kdiff: interrupted: --resume continues from '{out}.ckpt'"
    ]
    assert not out.exists() and os.listdir(str(out) + ".ckpt") == ["seed0"]
    # Not resumed: refused, the checkpoint kept.
    rc, _, stderr = run_main(*args)
    assert rc == 2 and stderr.startswith("kdiff: error: --out: ")
    assert "--resume" in stderr and len(stderr.splitlines()) == 1
    # Another run (another --seed): its keys differ, refused by the fingerprint.
    rc, _, stderr = run_main(*args, "--resume", "--seed", "1")
    assert rc == 2 and len(stderr.splitlines()) == 1
    assert stderr.startswith("kdiff: error: --resume: ") and "key" in stderr
    rc, stdout, stderr = run_main(*args, "--resume")
    assert rc == 0, stderr
    resumed = json.loads(stdout)
    assert resumed["resumed_seeds"] == 1
    assert resumed["per_seed"] == result["per_seed"]
    with np.load(out) as a, np.load(full_out) as b:
        assert sorted(a.files) == sorted(b.files)
        for name in a.files:
            if name != "metadata":
                np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert not os.path.exists(str(out) + ".ckpt")


def test_ctrl_c_without_out_says_nothing_was_written(tmp_path, monkeypatch):
    from kdiff import optim

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(optim, "run", interrupt)
    monkeypatch.chdir(tmp_path)
    rc, stdout, stderr = run_main(*RUN, "--quiet")
    assert rc == 130 and stdout == "" and os.listdir(tmp_path) == []
    assert stderr == "kdiff: interrupted: nothing written\n"


@pytest.mark.slow  # compiles the GA for a batch of tasks
def test_tasks_mode_minimises_the_mean_cost_over_random_tasks():
    rc, stdout, stderr = run_main(
        "--tasks",
        "2",
        "--seed",
        "3",
        "--max-steps",
        str(MAX_STEPS),
        "--budget",
        str((64 + 62) * 2 * MAX_STEPS),
        "--json",
        "--quiet",
    )
    assert rc == 0, stderr
    result = json.loads(stdout)
    assert result["tasks"] == 2 and result["num_steps"] == 1
    assert result["robot_steps"] == (64 + 62) * 2 * MAX_STEPS
    assert 0.0 <= result["per_seed"][0]["success_rate"] <= 1.0


@pytest.mark.parametrize(
    "extra, option",
    [
        (["--budget", "0"], "--budget"),
        (["--budget", "lots"], "--budget"),
        (["--budget", "100"], "--budget"),  # not one generation
        (["--seeds", "0"], "--seeds"),
        (["--seed", "-1"], "--seed"),
        (["--method", "simplex"], "--method"),
        (["--method", "online"], "--method"),  # registered, no budget
        (["--table2-row", "6"], "--table2-row"),
        (["--obstacle", "100,100"], "--table2-row"),
        (["--tasks", "0"], "--tasks"),
        (["--tasks", "3"], "--tasks"),  # with --table2-row
        (["--max-steps", "0"], "--max-steps"),
        (["--dt", "fast"], "--dt"),
        (["--checkpoint-every", "0"], "--checkpoint-every"),
        (["--resume"], "--resume"),
        (["--out", "missing/a.npz"], "--out"),
        (["--plot", "."], "--plot"),
        (["--preset", "turtle"], "--preset"),
        (["--conclusions", "none.npz"], "--conclusions"),
    ],
)
def test_bad_input_exits_2_with_one_line_naming_the_option(
    tmp_path, monkeypatch, extra, option
):
    monkeypatch.chdir(tmp_path)
    rc, stdout, stderr = run_main(*TINY, "--budget", str(BUDGET), *extra)
    assert rc == 2 and stdout == ""
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("kdiff: error: ") and option in lines[0], lines[0]
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    "args, option",
    [
        (["--budget", "5000"], "--start"),
        (["--start", "0,0", "--budget", "5000"], "--target"),
        (["--start", "0,0", "--target", "0,x", "--budget", "5000"], "--target"),
        (["--start", "0,0", "--target", "30,0"], "--budget"),  # required
    ],
)
def test_a_scenario_needs_start_target_and_a_budget(capsys, args, option):
    rc, stdout, stderr = run_main(*args)
    assert rc == 2 and stdout == ""
    assert len(stderr.splitlines()) == 1 and option in stderr


def test_a_scenario_by_its_options_uses_row_ones_keys(full_run):
    """The same scene given by --start/--target/--obstacle: the same runs."""
    result, _, _, _ = full_run
    scene = ["--start", "0,0", "--target", "300,400", "--obstacle", "100,100"]
    rc, stdout, stderr = run_main(
        *scene, *RUN[2:], "--json", "--quiet"
    )  # RUN without --table2-row 1
    assert rc == 0, stderr
    assert json.loads(stdout)["per_seed"] == result["per_seed"]
