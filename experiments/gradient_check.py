"""Audit of the paper's gradient eq. (12)/(14) against autodiff (float64).

Samples states from the real controllers (avoidance rule bases of the short-
and long-sensor paper presets, goal-seeking rule base), compares the
``analytic``, ``autodiff`` and ``paper`` conclusion gradients, measures what
the printed gradient does to one update step (9)-(10) and to the online rule
in closed loop on the Table 2 scenarios, and writes

    results/gradient_check.csv   population,metric,value
    results/gradient_check.md    derivation, errata, numbers, provenance
    results/gradient_check.png   scatter and error histograms

Usage: ``python -m experiments.gradient_check [--num-states N] [--seed S]
[--out DIR] [--quick]``. The logic is in :mod:`kdiff.studies.gradient_audit`; this
script computes and writes the CSV and provenance, and its report step
(:mod:`experiments.report.gradient_check`) writes the Markdown and the figure.
"""

from __future__ import annotations

import argparse
import os
import time

import jax

from experiments import _common
from experiments.report import gradient_check as report
from kdiff import paper
from kdiff.config import preset, to_dict
from kdiff.io import provenance
from kdiff.studies import gradient_audit
from kdiff.viz import plotting

QUICK_STATES = 200


def build_parser() -> argparse.ArgumentParser:
    parser = _common.ArgumentParser(
        prog="python -m experiments.gradient_check", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--num-states", type=int, default=10000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results")
    parser.add_argument(
        "--quick", action="store_true", help=f"toy size ({QUICK_STATES} states)"
    )
    return parser


def csv_rows(result: dict) -> list[tuple[str, str, float]]:
    """``(population, metric, value)`` rows of the whole audit.

    The closed-loop rows are named after their Table 2 scenario
    (``closed_loop target (x,y) obstacle (x,y)``) and metric
    (``{name}_baseline`` or ``{name}_{method}_eps{eps}``).
    """
    rows = []
    for pop, metrics in result["populations"].items():
        rows.extend((pop, name, value) for name, value in metrics.items())
    loop = result["closed_loop"]
    if loop is not None:
        eps = result["settings"]["closed_loop_eps"]
        for s, row in enumerate(paper.table2()):
            pop = f"closed_loop {report.scenario_label(row)}"
            for name, arr in loop["baseline"].items():
                rows.append((pop, f"{name}_baseline", float(arr[s])))
            for method in (m for m in loop if m != "baseline"):
                for e, eps_value in enumerate(eps):
                    for name, arr in loop[method].items():
                        rows.append(
                            (pop, f"{name}_{method}_eps{eps_value:g}", float(arr[e, s]))
                        )
    return rows


def _csv_text(rows) -> str:
    import csv
    import io

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(("population", "metric", "value"))
    writer.writerows((p, m, repr(float(v))) for p, m, v in rows)
    return buf.getvalue()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    num_states = QUICK_STATES if args.quick else args.num_states
    if num_states < 1:
        raise _common.UsageError(f"--num-states must be an int >= 1, got {num_states}")
    _common.prepare_out(args.out)
    t0 = time.perf_counter()
    with jax.enable_x64(True):
        config = preset("paper")
        result = gradient_audit.audit_gradients(
            jax.random.key(args.seed), num_states, config, log=print
        )
        record = provenance.provenance(
            seed=args.seed,
            num_states=num_states,
            quick=args.quick,
            settings=result["settings"],
            config=to_dict(config),
        )
    elapsed = time.perf_counter() - t0
    record["runtime_s"] = round(elapsed, 2)
    print(f"[gradient_check] computed in {elapsed:.1f} s; writing {args.out}/")
    csv_path = os.path.join(args.out, "gradient_check.csv")
    provenance.write_text_atomic(csv_path, _csv_text(csv_rows(result)))
    provenance.write_json_atomic(
        os.path.join(args.out, "gradient_check_provenance.json"), record
    )
    md_path = os.path.join(args.out, "gradient_check.md")
    provenance.write_text_atomic(md_path, report.markdown(result, record))
    fig = report.figure(result)
    plotting.save_figure(fig, os.path.join(args.out, "gradient_check.png"), dpi=100)
    for name, metrics in result["populations"].items():
        print(
            f"[gradient_check] {name}: analytic max rel err "
            f"{metrics['analytic_vs_autodiff_max_rel_err']:.2e}, paper median rel "
            f"err {metrics['paper_vs_autodiff_median_rel_err']:.3f}, cosine median "
            f"{metrics['paper_vs_autodiff_cosine_median']:.3f}, sign agreement "
            f"{metrics['paper_vs_autodiff_sign_agreement']:.3f}"
        )
    print(f"[gradient_check] done in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    _common.command_line(main, "gradient_check")
