"""Tests of t2s_data.preview: marching cubes on an analytic sphere and the PNG preview sheet."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
from matplotlib.image import imread

from t2s_data.preview import (
    NO_SURFACE_NOTE,
    marching_cubes_mesh,
    render_sdf_preview,
    signed_volume,
)

R = 64
ORIGIN = -1.0
VOXEL = 2.0 / (R - 1)
RADIUS = 0.6
TRUNC = 0.2


def sphere_sdf(radius: float = RADIUS, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    c = ORIGIN + np.arange(R) * VOXEL
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    d = np.sqrt((x - center[0]) ** 2 + (y - center[1]) ** 2 + (z - center[2]) ** 2) - radius
    return np.clip(d, -TRUNC, TRUNC)


def test_marching_cubes_sphere_radius_and_volume():
    v, f = marching_cubes_mesh(sphere_sdf(), ORIGIN, VOXEL)
    assert v.dtype == np.float64 and v.shape[1] == 3
    assert f.dtype == np.int64 and f.shape[1] == 3
    assert f.min() >= 0 and f.max() < len(v)
    err = np.abs(np.linalg.norm(v, axis=1) - RADIUS)
    assert err.mean() < 0.01
    assert err.max() < VOXEL / 2
    vol = signed_volume(v, f)
    assert vol > 0
    np.testing.assert_allclose(vol, 4.0 / 3.0 * np.pi * RADIUS**3, rtol=0.03)


def test_marching_cubes_world_coordinates_follow_origin():
    """Index order [x, y, z]: an off-centre sphere lands at its centre in world coordinates."""
    center = (0.2, -0.1, 0.05)
    v, f = marching_cubes_mesh(sphere_sdf(0.4, center), ORIGIN, VOXEL)
    np.testing.assert_allclose(v.mean(axis=0), center, atol=0.01)
    assert signed_volume(v, f) > 0
    shifted, _ = marching_cubes_mesh(sphere_sdf(0.4, center), np.array([0.0, 1.0, 2.0]) + ORIGIN, VOXEL)
    np.testing.assert_allclose(shifted - v, np.broadcast_to([0.0, 1.0, 2.0], v.shape), atol=1e-9)


def test_marching_cubes_raises_without_crossing():
    with pytest.raises(ValueError, match="does not cross"):
        marching_cubes_mesh(np.full((R, R, R), TRUNC), ORIGIN, VOXEL)
    with pytest.raises(ValueError, match="does not cross"):
        marching_cubes_mesh(np.full((R, R, R), -TRUNC), ORIGIN, VOXEL)


def test_marching_cubes_rejects_bad_grids():
    with pytest.raises(ValueError):
        marching_cubes_mesh(np.zeros((4, 4)), ORIGIN, VOXEL)
    bad = sphere_sdf()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        marching_cubes_mesh(bad, ORIGIN, VOXEL)


def _check_png(path):
    img = imread(path)
    assert img.shape[0] == 900 and img.shape[1] == 1400
    assert img[..., :3].std() > 0.05
    return img


def test_render_sdf_preview_writes_png(tmp_path):
    out = tmp_path / "nested" / "dir" / "sphere.png"
    t0 = time.perf_counter()
    got = render_sdf_preview(sphere_sdf(), ORIGIN, VOXEL, TRUNC, out, title="sphere r=0.6")
    elapsed = time.perf_counter() - t0
    assert got == out and out.is_file()
    _check_png(out)
    assert elapsed < 10.0  # target is < 3 s; generous bound against slow CI machines


def test_render_sdf_preview_with_reference_mesh(tmp_path):
    import trimesh

    ref = trimesh.creation.icosphere(subdivisions=3, radius=RADIUS)
    out = render_sdf_preview(
        sphere_sdf(), ORIGIN, VOXEL, TRUNC, tmp_path / "ref.png", mesh=(ref.vertices, ref.faces)
    )
    _check_png(out)


def test_render_sdf_preview_subsamples_large_meshes(tmp_path):
    import trimesh

    ref = trimesh.creation.icosphere(subdivisions=6, radius=RADIUS)  # 81920 faces
    out = render_sdf_preview(
        sphere_sdf(), ORIGIN, VOXEL, TRUNC, tmp_path / "big.png", mesh=(ref.vertices, ref.faces)
    )
    _check_png(out)


def test_render_sdf_preview_leaves_matplotlib_state_alone(tmp_path):
    import matplotlib
    import matplotlib.pyplot as plt

    backend, n_figs = matplotlib.get_backend(), len(plt.get_fignums())
    render_sdf_preview(sphere_sdf(), ORIGIN, VOXEL, TRUNC, tmp_path / "s.png")
    assert matplotlib.get_backend() == backend
    assert len(plt.get_fignums()) == n_figs


def test_render_sdf_preview_no_surface(tmp_path, caplog):
    out = tmp_path / "empty.png"
    with caplog.at_level(logging.WARNING, logger="t2s_data.preview"):
        got = render_sdf_preview(np.full((R, R, R), TRUNC), ORIGIN, VOXEL, TRUNC, out, title="empty")
    assert got == out
    img = imread(out)
    assert img.shape[:2] == (900, 1400)
    assert any("does not cross" in r.getMessage() for r in caplog.records)
    assert NO_SURFACE_NOTE.startswith("no surface")
