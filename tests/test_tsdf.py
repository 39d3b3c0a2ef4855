"""T-SDF correctness against references: brute-force distance, exact winding number, analytic SDFs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet_data
import pytest
import trimesh

from reference import grid_coords, point_triangle_distance
from t2s_data.meshio import load_mesh
from t2s_data.normalize import normalise
from t2s_data.tsdf import boundary_cycle, compute_tsdf, winding_number

R = 64
H = 2.0 / (R - 1)
TRUNC = 0.2
PB = Path(pybullet_data.getDataPath())

# real meshes of pybullet_data: closed, open (boundary edges) and unions of overlapping parts
REAL = ["duck.obj", "lego/lego.obj", "objects/mug.obj", "teddy2_VHACD_CHs.obj", "random_urdfs/000/000.obj",
        "random_urdfs/017/017.obj", "torus/torus_textured.obj", "bunny.obj"]


def canonical(rel: str):
    v, f = load_mesh(PB / rel)
    return normalise(v, f, "unit-cube").to_canonical(v), f


@pytest.fixture(scope="module", params=REAL)
def real_case(request):
    v, f = canonical(request.param)
    return request.param, v, f, compute_tsdf(v, f, R, TRUNC)


def test_distance_is_exact_against_brute_force(real_case):
    name, v, f, t = real_case
    P = grid_coords(R).reshape(-1, 3)
    sdf = t.sdf.reshape(-1).astype(np.float64)
    rng = np.random.default_rng(1)
    band = np.flatnonzero(np.abs(sdf) < TRUNC)
    idx = np.concatenate([rng.choice(band, 1500, replace=False), rng.choice(len(P), 300, replace=False)])
    ref = point_triangle_distance(P[idx], v[f])
    got = np.abs(sdf[idx])
    want = np.minimum(ref, TRUNC)
    err = np.abs(got - want) / H
    assert err.max() < 1e-3, f"{name}: max distance error {err.max():.2e} voxel"


def test_sign_matches_generalized_winding_number(real_case):
    igl = pytest.importorskip("igl")
    name, v, f, t = real_case
    P = grid_coords(R).reshape(-1, 3)
    sdf = t.sdf.reshape(-1)
    # every voxel farther than one voxel from the surface (distance from the unclamped field)
    far = np.flatnonzero(np.abs(sdf) > H)
    rng = np.random.default_rng(2)
    idx = rng.choice(far, min(len(far), 40_000), replace=False)
    w = igl.winding_number(v, f, P[idx])
    wrong = (w >= 0.5) != (sdf[idx] < 0)
    assert wrong.sum() == 0, f"{name}: {wrong.sum()} of {len(idx)} voxels disagree with the winding number"


def sign_checked_everywhere(v, f, r):
    """T-SDF on an r^3 grid whose sign is checked against the exact winding number at every far voxel."""
    igl = pytest.importorskip("igl")
    t = compute_tsdf(v, f, r, TRUNC)
    P = grid_coords(r).reshape(-1, 3)
    sdf = t.sdf.reshape(-1)
    far = np.abs(sdf) > 2.0 / (r - 1)
    w = igl.winding_number(v, f, P[far])
    assert ((w >= 0.5) != (sdf[far] < 0)).sum() == 0
    return t


def test_open_mesh_sign_everywhere():
    """A bowl (hemisphere shell with a wide opening): every far voxel, not a sample."""
    s = trimesh.creation.icosphere(4, radius=0.8)
    keep = s.triangles_center[:, 2] < 0.35
    v, f = s.vertices, s.faces[keep]
    assert len(boundary_cycle(f)) > 0
    t = sign_checked_everywhere(v, f, 32)
    sdf = t.sdf.reshape(-1)
    # the opening is not a wall: inside the cut sphere region but above the rim is partly inside
    assert (sdf < 0).mean() > 0.05


def test_overlapping_parts_count_twice_but_stay_inside():
    a = trimesh.creation.icosphere(3, radius=0.5)
    b = a.copy()
    b.apply_translation([0.3, 0, 0])
    v = np.concatenate([a.vertices, b.vertices])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    t = compute_tsdf(v, f, 32, TRUNC)
    P = grid_coords(32).reshape(-1, 3)
    w = winding_number(v, f, P)
    assert w.max() > 1.9  # the overlap has winding number 2
    inside = (np.linalg.norm(P, axis=1) < 0.45) | (np.linalg.norm(P - [0.3, 0, 0], axis=1) < 0.45)
    assert (t.sdf.reshape(-1)[inside] < 0).all()


def _analytic_cases():
    sph = trimesh.creation.icosphere(6, radius=0.6)
    box = trimesh.creation.box(extents=[1.2, 0.8, 0.5])
    tor = trimesh.creation.torus(major_radius=0.55, minor_radius=0.2, major_sections=512, minor_sections=256)
    cap = trimesh.creation.capsule(height=0.8, radius=0.3, count=[256, 256])

    def f_sphere(p):
        return np.linalg.norm(p, axis=-1) - 0.6

    def f_box(p):
        q = np.abs(p) - np.array([0.6, 0.4, 0.25])
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)

    def f_torus(p):
        q = np.stack([np.linalg.norm(p[..., :2], axis=-1) - 0.55, p[..., 2]], -1)
        return np.linalg.norm(q, axis=-1) - 0.2

    def f_capsule(p):
        z = np.clip(p[..., 2], -0.4, 0.4)
        return np.linalg.norm(p - np.stack([0 * z, 0 * z, z], -1), axis=-1) - 0.3

    return {"sphere": (sph, f_sphere), "box": (box, f_box), "torus": (tor, f_torus), "capsule": (cap, f_capsule)}


@pytest.mark.parametrize("name", ["sphere", "box", "torus", "capsule"])
def test_analytic_shapes(name):
    mesh, fn = _analytic_cases()[name]
    t = compute_tsdf(mesh.vertices, mesh.faces, R, TRUNC)
    ref = fn(grid_coords(R))
    band = np.abs(ref) < TRUNC - H  # inside the truncation band
    err = np.abs(t.sdf[band] - ref[band]) / H
    assert err.max() < 0.05, f"{name}: max error {err.max():.3f} voxel"
    # outside the band both are clamped with the same sign
    out = np.abs(ref) > TRUNC + H
    assert np.array_equal(np.sign(t.sdf[out]), np.sign(ref[out]))
    assert np.allclose(np.abs(t.sdf[out]), TRUNC)


def test_grid_and_metadata():
    s = trimesh.creation.icosphere(3, radius=0.5)
    t = compute_tsdf(s.vertices, s.faces, 17, 0.3)
    assert t.sdf.shape == (17, 17, 17) and t.sdf.dtype == np.float32
    assert np.allclose(t.grid_origin, -1) and t.voxel_size == pytest.approx(2 / 16)
    assert t.boundary_edges == 0
    # index order [x, y, z]: a point shifted along x only changes the first index
    s.apply_translation([0.3, 0, 0])
    t2 = compute_tsdf(s.vertices, s.faces, 17, 0.3)
    i = int(np.argmin(t2.sdf.min(axis=(1, 2))))
    assert t2.sdf[:, 8, 8].argmin() == i and i > 8


def test_marching_cubes_reproduces_mesh():
    """Marching cubes of the stored T-SDF vs the normalised mesh: symmetric Chamfer < half a voxel.

    Meshes made of overlapping parts (VHACD hulls, random_urdfs) have faces buried inside other
    parts that no iso-surface can reproduce: the GT side keeps the samples on the solid's outer
    surface (winding number < 1/2 a quarter voxel outside along the normal).
    """
    from scipy.spatial import cKDTree

    from t2s_data.preview import marching_cubes_mesh

    for rel in ["duck.obj", "teddy2_VHACD_CHs.obj", "random_urdfs/000/000.obj", "random_urdfs/017/017.obj",
                "torus/torus_textured.obj", "bunny.obj"]:
        v, f = canonical(rel)
        t = compute_tsdf(v, f, R, TRUNC)
        mv, mf = marching_cubes_mesh(t.sdf, t.grid_origin, t.voxel_size)
        gt = trimesh.Trimesh(v, f, process=False)
        rec = trimesh.Trimesh(mv, mf, process=False)
        a, fi = trimesh.sample.sample_surface(gt, 20000, seed=0)
        outer = winding_number(v, f, a + 0.25 * H * gt.face_normals[fi]) < 0.5
        a = a[outer]
        b = trimesh.sample.sample_surface(rec, 20000, seed=0)[0]
        d_ab = cKDTree(b).query(a)[0].mean()
        d_ba = cKDTree(a).query(b)[0].mean()
        chamfer = 0.5 * (d_ab + d_ba)
        assert chamfer < 0.5 * H, f"{rel}: Chamfer {chamfer / H:.3f} voxel"


def test_inward_facing_mesh_is_flipped_by_cleaning():
    from t2s_data.meshio import clean_mesh

    s = trimesh.creation.icosphere(3, radius=0.5)
    v1, f1 = clean_mesh(s.vertices, s.faces)
    v2, f2 = clean_mesh(s.vertices, s.faces[:, ::-1])
    a = compute_tsdf(v1, f1, 32, TRUNC).sdf
    b = compute_tsdf(v2, f2, 32, TRUNC).sdf
    assert np.array_equal(a, b) and (a < 0).any()


def test_many_holes_sign_everywhere():
    """A sphere with 150 faces punched out (150 boundary components, as in scanned or CAD meshes)."""
    s = trimesh.creation.icosphere(4, radius=0.7)
    rng = np.random.default_rng(3)
    drop = rng.choice(len(s.faces), 150, replace=False)
    f = np.delete(s.faces, drop, axis=0)
    v = s.vertices
    t = sign_checked_everywhere(v, f, 32)
    assert t.boundary_edges >= 150 * 3 - 50
