"""The package-data copies of the paper's tables (kdiff/data/) equal shared/paper/."""

import os

import pytest

HERE = os.path.dirname(__file__)
COPIES = os.path.join(HERE, "..", "kdiff", "data")
SHARED = os.path.join(HERE, "..", "..", "shared", "paper")


@pytest.mark.parametrize("name", ["table1_sensor.csv", "table2_optimization.csv"])
def test_copy_matches_shared(name):
    with open(os.path.join(COPIES, name)) as fh:
        copy = fh.read()
    assert copy.count("\n") >= 6
    original = os.path.join(SHARED, name)
    if not os.path.exists(original):
        pytest.skip("shared/paper is not beside this checkout")
    with open(original) as fh:
        assert fh.read() == copy
