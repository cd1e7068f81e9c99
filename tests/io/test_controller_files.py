"""Controller files: round trip, old conclusions-only files, refusals."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

import kdiff
from kdiff import config as config_mod
from kdiff.io import controller as files
from kdiff.io import save_conclusions
from kdiff.model.learnable import Learnable


def _moved_config():
    cfg = kdiff.preset("paper")
    p = config_mod.learnable_of(cfg)
    raw = jax.tree_util.tree_map(lambda a: a + 25.0, p.memberships)
    c = jax.tree_util.tree_map(lambda a: a + 3.0, p.conclusions)
    return config_mod.with_parameters(cfg, Learnable(c, raw))


def _same_controller(a, b):
    for x, y in zip(
        jax.tree_util.tree_leaves((a.avoid, a.goal)),
        jax.tree_util.tree_leaves((b.avoid, b.goal)),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_saved_controller_loads_back_exactly(tmp_path):
    learned = _moved_config()
    path = tmp_path / "c.npz"
    files.save_controller(path, learned, metadata={"seed": 3})
    got = files.load_controller(str(path), kdiff.preset("paper"))
    _same_controller(got.controller, learned.controller)
    assert files.read_controller(str(path)).metadata == {"seed": 3}
    with np.load(path) as data:
        assert str(data["format"]) == files.FORMAT and int(data["version"]) == 1
        assert data["goal/heading_centers_rad"].shape == (3,)


def test_a_five_set_controller_replaces_a_three_set_one(tmp_path):
    fine = kdiff.preset("paper", sets_per_input=5)
    path = tmp_path / "five.npz"
    files.save_controller(path, fine.controller)
    got = files.load_controller(str(path), kdiff.preset("paper"))
    assert got.controller.avoid.conclusions.shape == (125, 2)
    _same_controller(got.controller, fine.controller)


def test_an_old_conclusions_file_keeps_the_configs_memberships(tmp_path):
    cfg = kdiff.preset("paper")
    avoid = np.asarray(cfg.controller.avoid.conclusions) + 1.0
    goal = np.asarray(cfg.controller.goal.conclusions) - 1.0
    path = tmp_path / "old.npz"
    save_conclusions(path, avoid, goal)
    f = files.read_controller(str(path))
    assert f.avoid_sets is None and f.goal_sets is None
    got = files.load_controller(str(path), cfg).controller
    np.testing.assert_array_equal(got.avoid.conclusions, avoid.astype(np.float32))
    np.testing.assert_array_equal(got.avoid.centers, cfg.controller.avoid.centers)
    np.testing.assert_array_equal(got.goal.widths, cfg.controller.goal.widths)


def test_a_prefixed_controller_reads_with_file_colon_key(tmp_path):
    learned = _moved_config()
    inner = tmp_path / "inner.npz"
    files.save_controller(inner, learned)
    with np.load(inner) as data:
        np.savez(tmp_path / "many.npz", **{f"row1/{k}": data[k] for k in data.files})
    got = files.load_controller(f"{tmp_path / 'many.npz'}:row1", kdiff.preset("paper"))
    _same_controller(got.controller, learned.controller)


def test_a_wrong_version_or_shape_is_refused_by_name(tmp_path):
    cfg = kdiff.preset("paper")
    path = tmp_path / "c.npz"
    files.save_controller(path, cfg)
    with np.load(path) as data:
        arrays = dict(data)
    np.savez(tmp_path / "v2.npz", **{**arrays, "version": np.array(2)})
    with pytest.raises(ValueError, match="version 2"):
        files.read_controller(str(tmp_path / "v2.npz"))
    bad = {**arrays, "avoid/conclusions_mm_s": np.zeros((9, 2))}
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ValueError, match="avoid"):
        files.read_controller(str(tmp_path / "bad.npz"))
    with pytest.raises(ValueError, match="no such file"):
        files.read_controller(str(tmp_path / "missing.npz"))


def test_saving_refuses_a_non_positive_width(tmp_path):
    cfg = kdiff.preset("paper")
    avoid = dataclasses.replace(
        cfg.controller.avoid, widths=-np.asarray(cfg.controller.avoid.widths)
    )
    ctrl = dataclasses.replace(cfg.controller, avoid=avoid)
    with pytest.raises(ValueError, match="widths"):
        files.save_controller(tmp_path / "x.npz", ctrl)
    assert not (tmp_path / "x.npz").exists()
