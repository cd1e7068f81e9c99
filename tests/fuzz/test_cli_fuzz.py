"""Fuzz the command line: every outcome is standard JSON or exit 2 with one line.

See fuzz_cases.py for the generators and the oracle. ``main(argv)`` runs
in-process with tiny step budgets, so each example costs milliseconds once the
few rollouts it needs are compiled.
"""

from __future__ import annotations

import os
import tempfile

from fuzz_cases import (
    BASE_ARGV,
    CLI_OPTIONS,
    FUZZ,
    check_cli,
    number_texts,
    record,
)
from hypothesis import given
from hypothesis import strategies as st


def _argv(options: dict, json_flag: bool) -> list[str]:
    argv = ["simulate"]
    for option, value in options.items():
        for v in value if isinstance(value, list) else [value]:
            argv.append(f"{option}={v}")  # "=": a value may start with "-"
    return argv + (["--json"] if json_flag else [])


def _checked(suite: str, case_class: str, argv, names, trajectory=None):
    try:
        outcome = check_cli(argv, names, trajectory)
    except AssertionError:
        record(suite, case_class, False)
        raise
    record(suite, f"{case_class}:{outcome}", True)


@st.composite
def one_bad_option(draw):
    option = draw(st.sampled_from(sorted(CLI_OPTIONS)))
    strategy, names = CLI_OPTIONS[option]
    return option, draw(strategy()), names


@FUZZ
@given(case=one_bad_option(), json_flag=st.booleans())
def test_one_fuzzed_option_succeeds_or_exits_2_naming_it(case, json_flag):
    option, value, names = case
    options = dict(BASE_ARGV, **{option: value})
    _checked("cli", option, _argv(options, json_flag), names)


@st.composite
def random_command_lines(draw):
    """Any subset of the options (required ones may be missing), plus junk."""
    chosen = draw(st.lists(st.sampled_from(sorted(CLI_OPTIONS)), unique=True))
    if draw(st.booleans()):  # the required options, so that some runs succeed
        chosen = sorted(set(chosen) | {"--start", "--target"})
    options = {o: draw(CLI_OPTIONS[o][0]()) for o in chosen}
    options.setdefault("--max-steps", BASE_ARGV["--max-steps"])
    argv = _argv(options, draw(st.booleans()))
    junk = draw(
        st.lists(
            st.one_of(
                st.sampled_from(["--s=1", "--tar=1", "--start", "--json=1", "-x"]),
                st.text(min_size=1, max_size=6).map(lambda t: "--" + t + "=1"),
                number_texts().filter(lambda t: not t.startswith("-")),
            ),
            max_size=2,
        )
    )
    return argv + junk


@FUZZ
@given(argv=random_command_lines())
def test_any_command_line_succeeds_or_exits_2_with_one_line(argv):
    names = tuple(CLI_OPTIONS) + ("--json", "unrecognized arguments", "argument")
    _checked("cli", "random-argv", argv, names)


@FUZZ
@given(
    name=st.one_of(
        st.sampled_from(["t.csv", "", ".", "..", "missing/t.csv", "file/t.csv"]),
        st.text(min_size=1, max_size=12),
        st.just("x" * 300 + ".csv"),
    ),
    json_flag=st.booleans(),
)
def test_any_trajectory_path_is_written_or_refused_in_one_line(name, json_flag):
    with tempfile.TemporaryDirectory() as tmp:
        with open(os.path.join(tmp, "file"), "w") as fh:
            fh.write("a file, not a directory")
        path = os.path.join(tmp, name)
        argv = _argv(dict(BASE_ARGV, **{"--trajectory": path}), json_flag)
        written = not os.path.isdir(path) and "\0" not in path
        _checked(
            "cli", "--trajectory", argv, ("--trajectory",), path if written else None
        )
