"""The virtual-environment animation: frame choice, ray geometry, the GIF."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

import kdiff
from experiments import animation as animation_experiment
from kdiff.viz import animation


def test_frame_indices_span_the_run_and_keep_first_and_last():
    valid = np.arange(401) <= 137
    rows = animation.frame_indices(valid, 10)
    assert rows[0] == 0 and rows[-1] == 137 and len(rows) == 10
    assert np.all(np.diff(rows) > 0)
    # A short run gives fewer frames, never repeated ones.
    np.testing.assert_array_equal(
        animation.frame_indices(np.arange(10) <= 2, 50), [0, 1, 2]
    )


@pytest.mark.parametrize(
    "valid, frames, pattern",
    [
        (np.ones(5, bool), 0, "num_frames"),
        (np.zeros(5, bool), 3, "at least one True"),
    ],
)
def test_frame_indices_reject_bad_arguments(valid, frames, pattern):
    with pytest.raises(ValueError, match=pattern):
        animation.frame_indices(valid, frames)


def test_ray_segments_end_at_the_hit_point_or_at_full_range():
    # Paper preset: three 50 mm rays from the centre at +30, 0, -30 deg. A
    # 20 mm square centred 40 mm ahead: the front ray hits its face at 30 mm;
    # the side rays pass above and below it (|y| = x tan 30 > 10 for x >= 30).
    cfg = kdiff.preset("paper")
    sc = kdiff.make_scenario((0, 0), (300, 0), [(40.0, 0.0, 20.0)])
    origins, ends, hit = animation.ray_segments(cfg, sc, np.array([[0.0, 0.0, 0.0]]))
    assert origins.shape == ends.shape == (1, 3, 2) and hit.shape == (1, 3)
    np.testing.assert_allclose(origins[0], 0.0, atol=1e-6)
    np.testing.assert_array_equal(hit[0], [False, True, False])
    np.testing.assert_allclose(ends[0, 1], [30.0, 0.0], atol=1e-4)
    c, s = 50 * math.cos(math.pi / 6), 50 * math.sin(math.pi / 6)
    np.testing.assert_allclose(ends[0, 0], [c, s], atol=1e-4)
    np.testing.assert_allclose(ends[0, 2], [c, -s], atol=1e-4)


def test_khepera_rays_start_on_the_rim():
    cfg = kdiff.preset("khepera", "long")
    sc = kdiff.make_scenario((0, 0), (300, 0), [(200.0, 200.0)], robot_radius_mm=35)
    origins, ends, hit = animation.ray_segments(cfg, sc, np.array([[10.0, 20.0, 0.3]]))
    np.testing.assert_allclose(
        np.hypot(origins[0, :, 0] - 10.0, origins[0, :, 1] - 20.0), 35.0, atol=1e-4
    )
    assert origins.shape[1] == np.asarray(cfg.sensors.ranges_mm).shape[0]


def test_animate_needs_an_unbatched_trajectory():
    cfg = kdiff.preset("paper", max_steps=5)
    sc = kdiff.make_scenario((0, 0), (300, 0), [(150.0, 60.0)])
    batched = kdiff.Trajectory(
        poses=np.zeros((2, 6, 3)),
        wheel_speeds=np.zeros((2, 6, 2)),
        readings=np.full((2, 6, 3), 50.0),
        avoid_weight=np.zeros((2, 6)),
        clearance_mm=np.full((2, 6), 100.0),
        valid=np.ones((2, 6), bool),
    )
    with pytest.raises(ValueError, match="unbatched"):
        animation.animate(batched, sc, cfg)


def test_quick_experiment_writes_a_small_gif_and_its_markdown(tmp_path):
    result = animation_experiment.main(["--quick", "--out", str(tmp_path)])
    gif = tmp_path / "animation.gif"
    data = gif.read_bytes()
    assert data[:4] == b"GIF8" and 0 < len(data) < 1_000_000
    assert result["gif_bytes"] == len(data)
    with Image.open(gif) as im:
        assert im.n_frames == result["frames"] >= 2
    md = (tmp_path / "animation.md").read_text()
    assert "![the virtual environment](animation.gif)" in md and "QUICK" in md
    assert (tmp_path / "animation_provenance.json").stat().st_size > 0
