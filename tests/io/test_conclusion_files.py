"""Tests of kdiff.io.conclusions: conclusion files written and read back."""

from __future__ import annotations

import numpy as np
import pytest

from kdiff.io import conclusions


def test_saved_conclusions_load_back_with_their_arrays_and_metadata(tmp_path):
    path = tmp_path / "c.npz"
    avoid, goal = np.arange(54.0).reshape(27, 2), -np.arange(18.0).reshape(9, 2)
    conclusions.save_conclusions(
        path, avoid, goal, arrays={"seed0/avoid": avoid}, metadata={"method": "ga"}
    )
    a, g = conclusions.load_conclusions(str(path))
    np.testing.assert_array_equal(a, avoid)
    np.testing.assert_array_equal(g, goal)
    assert conclusions.conclusion_metadata(path) == {"method": "ga"}
    with np.load(path) as data:
        np.testing.assert_array_equal(data["seed0/avoid"], avoid)
    assert [p.name for p in tmp_path.iterdir()] == ["c.npz"]


@pytest.mark.parametrize(
    "avoid, goal",
    [
        (np.zeros((27, 3)), np.zeros((9, 2))),
        (np.zeros((27, 2)), np.full((9, 2), np.nan)),
    ],
)
def test_a_wrong_shape_or_nan_is_refused_before_writing(tmp_path, avoid, goal):
    path = tmp_path / "c.npz"
    with pytest.raises(ValueError, match="must be finite with shape"):
        conclusions.save_conclusions(path, avoid, goal)
    assert not path.exists()
