"""experiments/distribution.py at toy size: every output written and loadable."""

import csv
import json

import numpy as np
import pytest

from experiments import distribution
from kdiff import cli
from kdiff.optim import distribution as dist

# The baselines (the GA, CMA-ES, OpenAI-ES, Adam on the ranked zeroth-order
# estimate) and the one method that uses the simulator's gradient.
METHODS = ("ga", "cma_es", "open_es", "smoothed_adam", "first_order", "guided_es")
GRADIENT = ("first_order", "guided_es")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("distribution")
    results = distribution.main(["--quick", "--out", str(out)])
    return out, results


@pytest.mark.slow
def test_quick_run_writes_every_output(quick_run):
    out, results = quick_run
    for name in (
        "distribution.csv",
        "distribution_history.csv",
        "distribution_provenance.json",
        "distribution.md",
        "distribution.png",
        "trained_conclusions_paper.npz",
        "trained_conclusions_paper.json",
    ):
        assert (out / name).stat().st_size > 0, name
    with open(out / "distribution.csv", newline="") as f:
        variants = {r["variant"] for r in csv.DictReader(f)}
    methods = METHODS
    assert {"default", *(f"trained:{m}" for m in methods)} <= variants
    # Every seed's run is there too (quick mode: two seeds).
    assert {f"trained:{m}/seed{s}" for m in methods for s in (0, 1)} <= variants
    assert (
        "Targets for the distribution-trained conclusions"
        in (out / "distribution.md").read_text()
    )


@pytest.mark.slow
def test_outcomes_count_every_held_out_run_of_the_judged_variants(quick_run):
    out, _ = quick_run
    with open(out / "distribution.csv", newline="") as f:
        rows = {r["variant"]: r for r in csv.DictReader(f)}
    with open(out / "distribution_outcomes.csv", newline="") as f:
        outcomes = list(csv.DictReader(f))
    judged = ["default", *(f"trained:{m}" for m in METHODS)]
    assert [r["variant"] for r in outcomes[::3]] == judged
    for variant in judged:
        mine = {r["kind"]: r for r in outcomes if r["variant"] == variant}
        assert list(mine) == ["success", "collision", "timeout"]
        assert sum(int(r["n"]) for r in mine.values()) == int(rows[variant]["n"])
        for kind in mine:
            count = "successes" if kind == "success" else kind + "s"
            assert int(mine[kind]["n"]) == int(rows[variant][count])
            # A kind that happened has its medians, one that did not has none.
            happened = int(mine[kind]["n"]) > 0
            assert (mine[kind]["median_speed_mm_s"] != "") == happened
    assert "How the held-out runs fail" in (out / "distribution.md").read_text()


def test_outcome_rows_take_medians_per_kind():
    metrics = {
        "v": {
            "reached": np.array([True, True, False, False]),
            "collided": np.array([False, True, False, True]),
            "mean_speed_mm_s": np.array([50.0, 10.0, 5.0, 20.0]),
            "final_distance_mm": np.array([1.0, 100.0, 40.0, 200.0]),
            "min_clearance_mm": np.array([9.0, -0.1, 4.0, -0.3]),
            "path_length_mm": np.array([300.0, 50.0, 80.0, 20.0]),
        }
    }
    rows = distribution.outcome_rows("paper", metrics, ["v"])
    assert rows[0] == ["paper", "v", "success", 1, "50", "1", "9", "300"]
    assert rows[1] == ["paper", "v", "collision", 2, "15", "150", "-0.2", "35"]
    assert rows[2] == ["paper", "v", "timeout", 1, "5", "40", "4", "80"]


@pytest.mark.slow
def test_every_method_spends_the_same_robot_steps(quick_run):
    out, _ = quick_run
    with open(out / "distribution.csv", newline="") as f:
        rows = {r["variant"]: r for r in csv.DictReader(f)}
    spent = {v: r["robot_steps"] for v, r in rows.items()}
    trained = [v for v in rows if v.startswith("trained:")]
    assert len(trained) == 3 * len(METHODS)
    # The evolution strategies validate x0 first and then run as many steps
    # as Adam: one validation batch (8 tasks x 40 steps) more than the GA.
    # Guided ES also runs a value-and-gradient rollout of the step's 2 tasks
    # in each of its 3 steps.
    es = [v for v in trained if "cma_es" in v or "open_es" in v]
    guided = [v for v in trained if "guided_es" in v]
    same = [v for v in trained if v not in es + guided]
    assert {spent[v] for v in same} == {spent["trained:ga"]}
    assert {int(spent[v]) for v in es} == {int(spent["trained:ga"]) + 8 * 40}
    assert {int(spent[v]) for v in guided} == {
        int(spent["trained:ga"]) + 8 * 40 + 3 * 2 * 40
    }
    assert spent["trained:ga"] != ""
    # The trained conclusions fail on no more validation tasks than the seed.
    bound = int(rows["default"]["validation_failures"])
    for v in trained:
        assert int(rows[v]["validation_failures"]) <= bound
    # trained:<method> is the seed dist.select keeps on the selection tasks,
    # and the saved conclusions the run it keeps among those.
    n = 16  # the quick run's selection tasks
    judged = {}
    for m in METHODS:
        seeds = [rows[f"trained:{m}/seed{s}"] for s in (0, 1)]
        costs = [float(r["selection_cost"]) for r in seeds]
        fails = [int(r["selection_failures"]) for r in seeds]
        kept = seeds[dist.select(costs, fails, n)]
        judged[m] = rows[f"trained:{m}"]
        for column in ("selection_cost", "validation_cost", "success_rate"):
            assert judged[m][column] == kept[column]
    costs = [float(r["selection_cost"]) for r in judged.values()]
    fails = [int(r["selection_failures"]) for r in judged.values()]
    best = list(judged)[dist.select(costs, fails, n)]
    meta = json.loads((out / "trained_conclusions_paper.json").read_text())
    assert meta["method"] == best and meta["selection_n"] == n
    assert rows["default"]["selection_failures"] != ""


@pytest.mark.slow
def test_trained_conclusions_load_in_the_simulate_cli(quick_run, capsys):
    out, _ = quick_run
    npz = out / "trained_conclusions_paper.npz"
    with np.load(npz) as data:
        assert data["avoid"].shape == (27, 2) and data["goal"].shape == (9, 2)
    meta = json.loads((out / "trained_conclusions_paper.json").read_text())
    assert meta["preset"] == "paper" and meta["units"] == "mm/s"
    # In-process: the CLI's own exit codes and messages, without two more
    # interpreter and JAX start-ups.
    cmd = ["simulate", "--start", "0,0", "--target", "300,0", "--max-steps", "50"]
    assert cli.main([*cmd, "--json", "--conclusions", str(npz)]) == 0
    json.loads(capsys.readouterr().out)
    assert cli.main([*cmd, "--conclusions", str(out / "nope.npz")]) == 2
    err = capsys.readouterr().err
    assert "--conclusions" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_the_gradient_method_is_read_at_the_best_baselines_three_budgets(quick_run):
    out, _ = quick_run
    with open(out / "distribution_budgets.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(out / "distribution.csv", newline="") as f:
        judged = {r["variant"]: r for r in csv.DictReader(f)}
    budgets = ["forward", "equivalents", "wall", "half_wall"]
    assert [r["budget"] for r in rows] == ["own", *budgets, *budgets]
    own = rows[0]
    assert own["method"] not in GRADIENT and own["method"] == own["baseline"]
    assert [r["method"] for r in rows[1:]] == [m for m in GRADIENT for _ in budgets]
    # The baseline's own row is its judged run's held-out result.
    assert (
        own["mean_excess_pct"] == judged[f"trained:{own['method']}"]["mean_excess_pct"]
    )
    for method, mine in zip(GRADIENT, (rows[1:5], rows[5:]), strict=True):
        forward, equiv, wall, half = mine
        # Forward: the first order's whole run, as judged (equal robot-steps);
        # guided ES's gradient rollouts are forward robot-steps too.
        if method == "first_order":
            assert (
                forward["success_rate"] == judged["trained:first_order"]["success_rate"]
            )
            assert int(forward["steps"]) == 3  # --quick: 2 steps + 1
        assert int(forward["steps"]) <= 3
        assert float(forward["robot_steps"]) <= float(own["baseline_robot_steps"])
        assert float(forward["ratio"]) > 1.0
        assert int(equiv["steps"]) <= int(forward["steps"])
        assert float(forward["equivalents"]) > float(forward["robot_steps"])
        if int(equiv["steps"]) > 0:
            assert float(equiv["equivalents"]) <= float(own["baseline_robot_steps"])
        assert int(half["steps"]) <= int(wall["steps"])
    text = (out / "distribution.md").read_text()
    assert "At three budgets" in text and "half its wall time" in text
    assert "| paper | guided_es | half_wall |" in text
