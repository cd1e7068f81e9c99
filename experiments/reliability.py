"""Reliability: run the fuzz and fault suites, count the cases, write the table.

Each suite is a pytest folder (``tests/fuzz``, and ``tests/fault`` where it
exists), run in a subprocess with a JUnit XML report (tests passed and failed)
and ``$KDIFF_FUZZ_LOG`` set, where the fuzz generators
(``tests/fuzz/fuzz_cases.py``) record every case they check with its class
(the option or field fuzzed, and whether it succeeded or was refused). Writes
``reliability.md`` (the section for results/README.md), ``reliability.json``
(the counts and their provenance) and exits non-zero when any case failed.
Usage: ``python -m experiments.reliability [--quick] [--out results]``.
"""

from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET

from experiments import _common
from kdiff.io import provenance

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SUITES = (("fuzz", "tests/fuzz"), ("fault", "tests/fault"))
EXAMPLES = {False: 150, True: 30}  # hypothesis examples per fuzz test (--quick)


def run_suite(path: str, examples: int) -> dict:
    """Run one pytest folder; its tests (JUnit) and recorded cases by class."""
    with tempfile.TemporaryDirectory() as tmp:
        junit, log = os.path.join(tmp, "junit.xml"), os.path.join(tmp, "cases.jsonl")
        env = dict(
            os.environ,
            KDIFF_FUZZ_LOG=log,
            KDIFF_FUZZ_EXAMPLES=str(examples),
            PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
        )
        proc = subprocess.run(
            [sys.executable, "-m", "pytest", path, "-q", "-p", "no:cacheprovider"]
            + [f"--junitxml={junit}"],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
        )
        tests = {"tried": 0, "failed": 0, "failures": []}
        if os.path.exists(junit):
            for case in ET.parse(junit).getroot().iter("testcase"):
                tests["tried"] += 1
                if case.find("failure") is not None or case.find("error") is not None:
                    tests["failed"] += 1
                    tests["failures"].append(case.get("name"))
        cases = collections.defaultdict(lambda: {"tried": 0, "failed": 0})
        if os.path.exists(log):
            with open(log) as fh:
                for line in fh:
                    r = json.loads(line)
                    c = cases[f"{r['suite']}: {r['class']}"]
                    c["tried"] += 1
                    c["failed"] += 0 if r["ok"] else 1
    return {
        "path": path,
        "returncode": proc.returncode,
        "tests": tests,
        "cases": dict(sorted(cases.items())),
        "tail": proc.stdout[-2000:] if proc.returncode else "",
    }


def markdown(results: dict, examples: int) -> str:
    lines = [
        "## Reliability",
        "",
        "Property-based fuzz (hypothesis, derandomized, "
        f"{examples} examples per test) of the command line (`main(argv)` "
        "in-process) and of the public constructors, with numbers at the "
        "float32 and supported-range edges, empty, unicode, huge, negative "
        "and NaN text. A case passes when it succeeds with standard JSON "
        "(no NaN or Infinity) or is refused naming the option or field (CLI: "
        "exit 2, one stderr line); never a traceback or a warning. Classes: "
        "the option or field fuzzed, `:ok` accepted, `:error` refused.",
        "",
        "Fault injection (`tests/fault`, kill points drawn from a fixed seed): "
        "`kill` cases SIGKILL a GA run, a trajopt run (the optimiser driver "
        "with a checkpoint) or a command-line sweep between steps, in the "
        "middle of a file write (a torn temporary, zero bytes included) or "
        "just after one; a case passes when the resumed run is byte-identical "
        "to an uninterrupted one and no temporary file is left. `damage` "
        "cases damage a checkpoint, a sweep manifest or a chunk (empty, "
        "truncated, garbage, a flipped byte, a directory, JSON of the wrong "
        "shape); a case passes when it is refused naming the file in one "
        "line (never unpickled) or, if the damage cannot matter, gives the "
        "same answer. The `lock` case runs a sweep into a directory another "
        "process holds (refused in one line) and again once that process is "
        "killed (it runs).",
        "",
    ]
    for name, r in results.items():
        if r is None:
            lines += [f"Suite `{name}`: not present in this revision.", ""]
            continue
        t = r["tests"]
        lines += [
            f"Suite `{name}` (`{r['path']}`): {t['tried']} tests, "
            f"{t['failed']} failed.",
            "",
        ]
        if r["cases"]:
            lines += ["| class | cases tried | failed |", "|---|---|---|"]
            lines += [
                f"| {cls} | {c['tried']} | {c['failed']} |"
                for cls, c in r["cases"].items()
            ]
            total = sum(c["tried"] for c in r["cases"].values())
            failed = sum(c["failed"] for c in r["cases"].values())
            lines += [f"| **all** | **{total}** | **{failed}** |", ""]
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = _common.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--quick", action="store_true", help="fewer examples")
    args = parser.parse_args(argv)
    examples = EXAMPLES[args.quick]
    _common.prepare_out(args.out)
    results = {}
    for name, path in SUITES:
        exists = os.path.isdir(os.path.join(ROOT, path))
        results[name] = run_suite(path, examples) if exists else None
    provenance.write_text_atomic(
        os.path.join(args.out, "reliability.md"), markdown(results, examples)
    )
    provenance.write_json_atomic(
        os.path.join(args.out, "reliability.json"),
        {
            "suites": results,
            "examples": examples,
            "provenance": provenance.provenance(),
        },
    )
    bad = [
        name
        for name, r in results.items()
        if r is not None
        and (
            r["returncode"] != 0
            or r["tests"]["failed"]
            or any(c["failed"] for c in r["cases"].values())
        )
    ]
    if bad:
        details = "; ".join(results[n]["tail"][-400:] for n in bad)
        raise SystemExit(f"reliability: suite(s) {', '.join(bad)} failed: {details}")
    return 0


if __name__ == "__main__":
    _common.command_line(main, "reliability")
