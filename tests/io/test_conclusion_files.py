"""Tests of kdiff.io.conclusions: conclusion files written and read back."""

from __future__ import annotations

import io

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
    with pytest.raises(ValueError, match="must have shape|must be finite"):
        conclusions.save_conclusions(path, avoid, goal)
    assert not path.exists()


def _write(path, **arrays):
    np.savez(path, **arrays)
    return str(path)


GOOD = {"avoid": np.zeros((27, 2)), "goal": np.zeros((9, 2))}


def _corrupt_files(tmp_path):
    """name -> (path, what the one-line refusal must say)."""
    good = _write(tmp_path / "good.npz", **GOOD)
    raw = open(good, "rb").read()
    files = {}

    def put(name, data, says):
        (tmp_path / name).write_bytes(data)
        files[name] = (str(tmp_path / name), says)

    put("empty.npz", b"", "is empty")
    put("truncated.npz", raw[: len(raw) // 2], "corrupt or truncated")
    put("garbage.npz", b"hello, this is not an archive", "not an .npz archive")
    flipped = bytearray(raw)
    flipped[len(raw) // 4] ^= 0xFF  # inside the first array's data
    put("flipped.npz", bytes(flipped), "corrupt or truncated")
    np.save(tmp_path / "plain.npy", GOOD["avoid"])
    files["plain.npy"] = (str(tmp_path / "plain.npy"), "plain .npy")
    objects = np.empty((27, 2), object)
    files["object.npz"] = (
        _write(tmp_path / "object.npz", avoid=objects, goal=GOOD["goal"]),
        "object arrays",
    )
    files["missing.npz"] = (
        _write(tmp_path / "missing.npz", avoid=GOOD["avoid"]),
        "no array 'goal'",
    )
    files["shape.npz"] = (
        _write(tmp_path / "shape.npz", avoid=np.zeros((27, 3)), goal=GOOD["goal"]),
        r"must have shape \(27, 2\)",
    )
    for name, value, says in (
        ("overflow", 1e39, "overflows float32"),
        ("nan", np.nan, "must be finite"),
    ):
        avoid = GOOD["avoid"].copy()
        avoid[3, 1] = value
        path = _write(tmp_path / f"{name}.npz", avoid=avoid, goal=GOOD["goal"])
        files[f"{name}.npz"] = (path, f"'avoid'\\[3, 1\\].*{says}")
    for dtype in (complex, bool, np.int32, "U3"):
        path = _write(
            tmp_path / f"{np.dtype(dtype).name}.npz",
            avoid=GOOD["avoid"].astype(dtype),
            goal=GOOD["goal"],
        )
        files[f"{np.dtype(dtype).name}.npz"] = (path, "must hold real floating")
    files["directory"] = (str(tmp_path), "is a directory")
    files["absent.npz"] = (str(tmp_path / "absent.npz"), "no such file")
    return files


def test_every_corrupt_or_wrong_file_is_refused_in_one_line_naming_it(tmp_path):
    for name, (path, says) in _corrupt_files(tmp_path).items():
        with pytest.raises(ValueError, match=says) as info:
            conclusions.load_conclusions(path)
        message = str(info.value)
        assert repr(path) in message and "\n" not in message, (name, message)


def test_a_float32_file_loads_and_a_file_beyond_float32_does_not(tmp_path):
    small = {k: v.astype(np.float32) + 1 for k, v in GOOD.items()}
    a, g = conclusions.load_conclusions(_write(tmp_path / "f32.npz", **small))
    assert a.dtype == np.float64 and np.all(a == 1) and np.all(g == 1)
    edge = {"avoid": np.full((27, 2), 3.4e38), "goal": GOOD["goal"]}
    conclusions.load_conclusions(_write(tmp_path / "edge.npz", **edge))
    with pytest.raises(ValueError, match="overflows float32"):
        conclusions.save_conclusions(
            tmp_path / "x.npz", edge["avoid"] * 10, GOOD["goal"]
        )
    assert not (tmp_path / "x.npz").exists()


def test_a_keyed_file_reads_its_key_and_names_a_missing_one(tmp_path):
    path = _write(tmp_path / "k.npz", **{f"run/{k}": v + 2 for k, v in GOOD.items()})
    a, _ = conclusions.load_conclusions(f"{path}:run")
    assert np.all(a == 2)
    with pytest.raises(ValueError, match="has no array 'other/avoid'"):
        conclusions.load_conclusions(f"{path}:other")
    with pytest.raises(ValueError, match="has no array 'avoid'"):
        conclusions.load_conclusions(path)


def test_an_archive_whose_header_claims_more_data_than_it_holds_is_refused(tmp_path):
    import zipfile

    header = np.lib.format.header_data_from_array_1_0(np.zeros((27, 2)))
    header["shape"] = (2**40, 2)  # a bit flip in the shape: petabytes
    body = io.BytesIO()
    np.lib.format.write_array_header_1_0(body, header)
    path = tmp_path / "huge.npz"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("avoid.npy", body.getvalue() + bytes(64))
        archive.writestr("goal.npy", b"")
    with pytest.raises(ValueError, match="claims more data"):
        conclusions.load_conclusions(str(path))
