"""Tests of atomic pytree checkpoints (kdiff.io.checkpoint)."""

from __future__ import annotations

import os
import subprocess
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from kdiff.io import checkpoint


class Carry(NamedTuple):
    position: jax.Array
    key: jax.Array


def make_tree(seed=0):
    key = jax.random.key(seed)
    return {
        "carry": Carry(jnp.arange(6.0).reshape(2, 3) + seed, jax.random.split(key, 3)),
        "rbg_key": jax.random.key(seed, impl="rbg"),
        "legacy_key": jax.random.PRNGKey(seed),
        "step": jnp.asarray(7 + seed, jnp.int32),
        "mask": jnp.array([True, False]),
        "half": jnp.array([1.5, -2.0], jnp.bfloat16),
        "numpy_f64": np.linspace(0.0, 1.0, 4),
        "count": 3 + seed,
        "rate": 0.25,
        "nested": [jnp.zeros(()), (jnp.ones(2, jnp.uint8),)],
    }


def assert_same(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert type(x) is type(y) or (
            isinstance(x, jax.Array) and isinstance(y, jax.Array)
        )
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(
            x.dtype, jax.dtypes.prng_key
        ):
            assert x.dtype == y.dtype
            assert jax.random.key_impl(x) == jax.random.key_impl(y)
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_pytree_round_trips_with_dtypes_shapes_keys_and_metadata(tmp_path):
    tree = make_tree()
    path = tmp_path / "ckpt.npz"
    checkpoint.save(path, tree, {"generation": 7, "note": "hi"})
    restored, metadata = checkpoint.load(path, make_tree(seed=1))
    assert_same(restored, tree)
    assert metadata == {"generation": 7, "note": "hi"}
    assert checkpoint.read_metadata(path) == metadata
    assert isinstance(restored["numpy_f64"], np.ndarray)
    assert isinstance(restored["count"], int) and restored["count"] == 3


def test_restored_key_draws_the_same_random_numbers(tmp_path):
    key = jax.random.fold_in(jax.random.key(42), 3)
    checkpoint.save(tmp_path / "k.npz", {"key": key})
    restored, _ = checkpoint.load(tmp_path / "k.npz", {"key": jax.random.key(0)})
    np.testing.assert_array_equal(
        jax.random.normal(restored["key"], (5,)), jax.random.normal(key, (5,))
    )


def test_load_accepts_shape_dtype_structs_as_the_template(tmp_path):
    tree = {"x": jnp.arange(3.0), "key": jax.random.key(1)}
    checkpoint.save(tmp_path / "c.npz", tree)
    like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
    restored, metadata = checkpoint.load(tmp_path / "c.npz", like)
    assert_same(restored, tree)
    assert metadata == {}


@settings(max_examples=25, deadline=None)
@given(
    array=hnp.arrays(
        dtype=st.sampled_from([np.float32, np.int32, np.uint8, np.bool_]),
        shape=hnp.array_shapes(min_dims=0, max_dims=3, max_side=4),
    )
)
def test_any_numpy_array_round_trips_bit_for_bit(tmp_path_factory, array):
    path = tmp_path_factory.mktemp("prop") / "a.npz"
    checkpoint.save(path, (array,))
    (restored,), _ = checkpoint.load(path, (array,))
    assert restored.dtype == array.dtype and restored.shape == array.shape
    assert restored.tobytes() == array.tobytes()


def test_dtype_mismatch_is_reported_with_the_leaf_path(tmp_path):
    checkpoint.save(tmp_path / "c.npz", {"a": jnp.zeros(2), "b": jnp.zeros(2)})
    like = {"a": jnp.zeros(2), "b": jnp.zeros(2, jnp.int32)}
    with pytest.raises(ValueError, match=r"\['b'\].*dtype float32.*int32"):
        checkpoint.load(tmp_path / "c.npz", like)


def test_shape_mismatch_is_reported_with_the_leaf_path(tmp_path):
    checkpoint.save(tmp_path / "c.npz", Carry(jnp.zeros((2, 3)), jax.random.key(0)))
    like = Carry(jnp.zeros((3, 2)), jax.random.key(0))
    with pytest.raises(ValueError, match=r"position.*shape \(2, 3\).*\(3, 2\)"):
        checkpoint.load(tmp_path / "c.npz", like)


def test_key_and_raw_array_are_not_confused(tmp_path):
    checkpoint.save(tmp_path / "c.npz", [jax.random.key(0)])
    with pytest.raises(ValueError, match="dtype key<fry>"):
        checkpoint.load(tmp_path / "c.npz", [jnp.zeros(2, jnp.uint32)])


def test_structure_mismatch_is_reported_with_both_treedefs(tmp_path):
    checkpoint.save(tmp_path / "c.npz", {"a": jnp.zeros(2), "b": jnp.zeros(2)})
    with pytest.raises(ValueError, match="structure differs"):
        checkpoint.load(tmp_path / "c.npz", {"a": jnp.zeros(2), "c": jnp.zeros(2)})
    with pytest.raises(ValueError, match="structure differs"):
        checkpoint.load(tmp_path / "c.npz", {"a": jnp.zeros(2)})


def test_missing_file_and_foreign_npz_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        checkpoint.load(tmp_path / "absent.npz", {})
    np.savez(tmp_path / "foreign.npz", x=np.zeros(2))
    with pytest.raises(ValueError, match="not a kdiff checkpoint"):
        checkpoint.load(tmp_path / "foreign.npz", {"x": np.zeros(2)})


@pytest.mark.parametrize("damage", ["empty", "garbage", "half", "no_tail", "dir"])
def test_a_corrupt_file_is_refused_by_name_and_never_suggests_pickle(tmp_path, damage):
    path = tmp_path / "ckpt.npz"
    tree = make_tree(seed=0)
    checkpoint.save(path, tree, {"a": 1})
    data = path.read_bytes()
    if damage == "dir":
        path.unlink()
        path.mkdir()
    else:
        damaged = {
            "empty": b"",
            "garbage": b"\x80\x04\x95 not an archive at all" * 8,
            "half": data[: len(data) // 2],
            "no_tail": data[:-22],
        }[damage]
        path.write_bytes(damaged)
    for read in (
        lambda: checkpoint.load(path, tree),
        lambda: checkpoint.read_metadata(path),
    ):
        with pytest.raises(ValueError) as error:
            read()
        assert str(path) in str(error.value)
        assert "pickle" not in str(error.value).lower()


def test_a_temporary_left_by_a_killed_writer_is_removed_by_the_next_save(tmp_path):
    path = tmp_path / "ckpt.npz"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".tmp-ckpt.npz.{dead.pid}.abc123.tmp"
    stale.write_bytes(b"")  # what kill -9 right after mkstemp leaves
    live = tmp_path / f".tmp-ckpt.npz.{os.getpid()}.def456.tmp"
    live.write_bytes(b"")  # a concurrent writer's: left alone
    checkpoint.save(path, {"x": jnp.zeros(3)})
    assert _only_file(tmp_path) == sorted([live.name, "ckpt.npz"])


def _only_file(directory):
    return sorted(os.listdir(directory))


def test_a_crash_while_writing_leaves_the_old_checkpoint_intact(tmp_path, monkeypatch):
    path = tmp_path / "ckpt.npz"
    old = make_tree(seed=0)
    checkpoint.save(path, old, {"version": "old"})

    def crashing_savez(file, **arrays):
        file.write(b"PK\x03\x04 half a zip")  # a torn write
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", crashing_savez)
    with pytest.raises(OSError, match="disk full"):
        checkpoint.save(path, make_tree(seed=1), {"version": "new"})
    monkeypatch.undo()

    restored, metadata = checkpoint.load(path, old)
    assert_same(restored, old)
    assert metadata == {"version": "old"}
    assert _only_file(tmp_path) == ["ckpt.npz"]  # no temporary file left behind


def test_a_crash_before_the_rename_leaves_the_old_checkpoint_intact(
    tmp_path, monkeypatch
):
    path = tmp_path / "ckpt.npz"
    checkpoint.save(path, {"x": jnp.zeros(3)})

    def crashing_fsync(fd):
        raise OSError("power cut")

    monkeypatch.setattr(os, "fsync", crashing_fsync)
    with pytest.raises(OSError, match="power cut"):
        checkpoint.save(path, {"x": jnp.ones(3)})
    monkeypatch.undo()
    restored, _ = checkpoint.load(path, {"x": jnp.zeros(3)})
    np.testing.assert_array_equal(restored["x"], jnp.zeros(3))
    assert _only_file(tmp_path) == ["ckpt.npz"]


def test_save_renames_a_complete_temporary_file_from_the_same_directory(
    tmp_path, monkeypatch
):
    path = tmp_path / "ckpt.npz"
    real_replace = os.replace
    calls = []

    def spying_replace(src, dst):
        calls.append((src, dst))
        # The file about to appear at `path` is already complete and valid.
        checkpoint.load(src, {"x": jnp.zeros(3)})
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", spying_replace)
    checkpoint.save(path, {"x": jnp.ones(3)})
    [(src, dst)] = calls
    assert os.path.dirname(src) == str(tmp_path) and dst == str(path)
    assert oct(os.stat(path).st_mode & 0o777) == oct(0o644)


def test_unserialisable_metadata_or_leaves_write_nothing(tmp_path):
    path = tmp_path / "ckpt.npz"
    with pytest.raises(TypeError):
        checkpoint.save(path, {"x": jnp.zeros(2)}, {"bad": object()})
    with pytest.raises(TypeError, match="cannot checkpoint a leaf"):
        checkpoint.save(path, {"x": "a string"})
    with pytest.raises(TypeError, match="cannot checkpoint a leaf"):
        checkpoint.save(path, [object()])
    assert _only_file(tmp_path) == []
