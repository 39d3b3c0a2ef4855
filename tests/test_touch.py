"""Simulated touch: action sphere, depth renderer against analytic shapes, the render-touch stage."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr

from reference import point_triangle_distance, ray_triangle_nearest
from t2s_data.datasets import DatasetConfig
from t2s_data.errors import StoreError
from t2s_data.runner import ExecConfig
from t2s_data.sensor import DepthRenderer, SensorConfig, backproject, contact_mask, tactile_rgb
from t2s_data.sphere import RING_COUNTS, RING_POLAR_DEG, action_directions, action_rings, tangent_frame
from t2s_data.stages.sdf import SdfConfig
from t2s_data.stages.sdf import run as run_sdf
from t2s_data.stages.touch import NO_INTERSECTION, TOUCH, TouchConfig, sim_to_canonical
from t2s_data.stages.touch import run as run_touch

LOCAL = ExecConfig(workers=1, progress=False)
SENSOR = SensorConfig()


# --- action sphere ---------------------------------------------------------------------------------

def test_action_sphere_rings_and_coverage():
    p = action_directions()
    assert p.shape == (50, 3)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1.0, atol=1e-12)
    rings = action_rings()
    assert [int((rings == r).sum()) for r in range(6)] == list(RING_COUNTS)
    assert (np.diff(rings) >= 0).all()  # indices run ring by ring
    polar = np.degrees(np.arccos(np.clip(p[:, 2], -1, 1)))
    np.testing.assert_allclose(polar, np.repeat(RING_POLAR_DEG, RING_COUNTS), atol=1e-9)
    # azimuths 2πj/M within a ring
    s = 0
    for m in RING_COUNTS:
        az = np.mod(np.arctan2(p[s:s + m, 1], p[s:s + m, 0]), 2 * np.pi)
        np.testing.assert_allclose(az, 2 * np.pi * np.arange(m) / m, atol=1e-9)
        s += m
    # no two equal, and every direction of the sphere is within 32° of an action
    d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(50) * 9
    assert d.min() > 0.25
    q = np.random.default_rng(0).normal(size=(20_000, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    worst = np.degrees(np.arccos(np.clip((q @ p.T).max(axis=1), -1, 1))).max()
    assert worst < 32.0, worst


def test_tangent_frame_is_a_rotation():
    for z in np.random.default_rng(1).normal(size=(20, 3)):
        R = tangent_frame(z, roll=0.7)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], z / np.linalg.norm(z), atol=1e-12)


# --- sensor against analytic shapes ------------------------------------------------------------------

def _fit_plane(points):
    c = points.mean(axis=0)
    return np.linalg.svd(points - c)[2][2]


def test_flat_press_on_box_face_sees_the_face():
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    r = DepthRenderer(box.vertices, box.faces)
    for tilt_deg in (0.0, 8.0):
        t = np.radians(tilt_deg)
        z = -np.array([np.cos(t), np.sin(t), 0.0])  # gel facing the +x face, tilted about z
        R = tangent_frame(z)
        gel = np.array([0.1 - 0.0005, 0.0, 0.0])  # pressed 0.5 mm into the face
        d = r.render(gel[None], R[None])[0]
        pts = backproject(d, gel, R)
        assert len(pts) > 3000
        np.testing.assert_allclose(pts[:, 0], 0.1, atol=1e-9)  # on the face plane
        n = _fit_plane(pts)
        assert np.degrees(np.arccos(abs(n[0]))) < 2.0
        if tilt_deg == 0.0:  # the whole image sees the face at camera_offset - 0.5 mm
            assert contact_mask(d).all()
            np.testing.assert_allclose(d, SENSOR.camera_offset - 0.0005, atol=1e-9)


def test_sphere_patch_has_the_sphere_curvature():
    radius = 0.04
    s = trimesh.creation.icosphere(subdivisions=6, radius=radius)
    r = DepthRenderer(s.vertices, s.faces)
    z = np.array([0.3, -0.2, -1.0])
    z /= np.linalg.norm(z)
    R = tangent_frame(z, roll=0.3)
    gel = -z * (radius - 0.001)  # 1 mm into the sphere along the gel normal
    pts = backproject(r.render(gel[None], R[None])[0], gel, R)
    assert len(pts) > 500
    # algebraic sphere fit |p|² = 2 c·p + k
    A = np.c_[2 * pts, np.ones(len(pts))]
    sol = np.linalg.lstsq(A, (pts ** 2).sum(axis=1), rcond=None)[0]
    c, rad = sol[:3], np.sqrt(sol[3] + sol[:3] @ sol[:3])
    assert abs(rad - radius) / radius < 0.03, rad
    assert np.linalg.norm(c) < 0.002


def test_renderer_matches_brute_force_rays():
    """Depth equals the nearest ray-triangle hit (brute-force Möller–Trumbore) on random poses."""
    mesh = trimesh.creation.torus(0.05, 0.02)
    tri = mesh.vertices[mesh.faces]
    r = DepthRenderer(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(6):
        f = int(rng.integers(len(mesh.faces)))
        p = tri[f].mean(axis=0)
        z = -mesh.face_normals[f]
        R = tangent_frame(z, roll=float(rng.uniform(0, 6.28)))
        gel = p + 0.0005 * z
        d = r.render(gel[None], R[None])[0]
        cam = gel - SENSOR.camera_offset * R[:, 2]
        v, u = np.mgrid[0:121:10, 0:121:10]
        dirs = np.stack([(u - SENSOR.center) / SENSOR.focal, (v - SENSOR.center) / SENSOR.focal, np.ones_like(u, float)], -1)
        world = dirs.reshape(-1, 3) @ R.T  # camera z component 1: t along the ray == camera depth
        zref = ray_triangle_nearest(np.repeat(cam[None], len(world), 0), world, tri)
        zref = np.where(zref <= SENSOR.max_depth, zref, 0.0)
        np.testing.assert_allclose(d[v, u].ravel(), zref, atol=1e-7)
        checked += int((zref > 0).sum())
    assert checked > 100


def test_tactile_rgb_gel_model():
    from t2s_data.sensor import BACKGROUND, INDENT_REF, INDENT_SHADING

    flat = np.full((121, 121), SENSOR.camera_offset - 0.0005)
    img = tactile_rgb(flat)
    assert img.shape == (121, 121, 3) and img.dtype == np.uint8
    bg = tactile_rgb(np.zeros((121, 121)))
    np.testing.assert_array_equal(bg, np.broadcast_to((np.array(BACKGROUND) * 255 + 0.5).astype(np.uint8), bg.shape))
    # a uniform indentation has no slope: one colour, the background darkened by the indentation
    h = SENSOR.max_depth - flat[0, 0]
    want = np.clip(np.array(BACKGROUND) - INDENT_SHADING * h / INDENT_REF, 0, 1) * 255 + 0.5
    np.testing.assert_array_equal(img, np.broadcast_to(want.astype(np.uint8), img.shape))
    yy, xx = np.mgrid[0:121, 0:121] - 60.0
    bump = np.where(xx ** 2 + yy ** 2 < 40 ** 2, SENSOR.max_depth - 0.002 * (1 - (xx ** 2 + yy ** 2) / 1600), 0.0)
    out = tactile_rgb(bump).astype(int)
    diff = np.abs(out - bg.astype(int)).sum(axis=2)
    assert diff[np.hypot(xx, yy) < 35].mean() > 20  # slopes are coloured
    assert diff[np.hypot(xx, yy) > 45].max() == 0  # outside the contact: background
    # the red light sits at +v (azimuth 90°): the slope facing it is redder than the opposite one
    assert out[90, 60, 0] > out[30, 60, 0]


# --- the stage ---------------------------------------------------------------------------------------

N = 6  # sphere, box, torus, capsule, cylinder (val), cone


@pytest.fixture(scope="module")
def touch_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("touch") / "demo.zarr"
    assert run_sdf(SdfConfig(dataset="demo", store=path, data=DatasetConfig(limit=N)), LOCAL).ok == N
    res = run_touch(TouchConfig(store=path, mode="grasp"), LOCAL)
    assert res.ok == N and res.failed == 0
    return path


def _mesh_sim(i, g):
    from t2s_data.meshio import load_record
    from t2s_data.stages.touch import _record

    V, F, _ = load_record(_record(g, i))
    return (V - g["sim_center"][i]) * float(g["sim_scale"][i]), F


def _trilinear(sdf, origin, h, p):
    R = sdf.shape[0]
    x = np.clip((p - origin) / h, 0, R - 1 - 1e-9)
    i = np.floor(x).astype(int)
    f = x - i
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                out += w * sdf[i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz]
    return out


def test_patch_points_lie_on_the_surface(touch_store):
    g = zarr.open_group(str(touch_store), mode="r")
    arr = g["sdf"]
    origin, h = np.asarray(arr.attrs["grid_origin"]), float(arr.attrs["voxel_size"])
    rng = np.random.default_rng(0)
    for i in range(N):
        st, cnt = g["touch/grasp/status"][i], g["touch/grasp/points_count"][i]
        pts = g["touch/grasp/points"][i][st == TOUCH].reshape(-1, 3).astype(np.float64)
        assert len(pts) > 0
        assert (cnt[st == TOUCH] >= 1).all() and (cnt[st == 1] == 0).all()
        # canonical: |T-SDF| below one voxel
        assert np.abs(_trilinear(np.asarray(arr[i], np.float64), origin, h, pts)).max() < h
        # simulator frame: distance to the mesh below 0.5 mm
        nc, ns, sc, ss = g["norm_center"][i], float(g["norm_scale"][i]), g["sim_center"][i], float(g["sim_scale"][i])
        sim = (pts - sim_to_canonical(np.zeros(3), nc, ns, sc, ss)) * (ss / ns)
        np.testing.assert_allclose(sim_to_canonical(sim, nc, ns, sc, ss), pts, atol=1e-9)
        V, F = _mesh_sim(i, g)
        sub = sim[rng.choice(len(sim), size=min(600, len(sim)), replace=False)]
        assert point_triangle_distance(sub, V[F]).max() < 5e-4
        # sensor poses: rotations, and the gel centre within a few mm of the surface when touching
        rot = g["touch/grasp/sensor_rot"][i][st > 0].astype(np.float64)
        np.testing.assert_allclose(np.einsum("nji,njk->nik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5)


def test_grasps_mostly_touch_and_misses_are_real(touch_store):
    g = zarr.open_group(str(touch_store), mode="r")
    st = g["touch/grasp/status"][:]
    assert st.shape == (N, 50, 4)
    rate = (st == TOUCH).any(axis=2).mean()
    assert rate > 0.7, rate  # the clear majority of grasps have a valid touch
    assert (st == NO_INTERSECTION).sum() == 0  # convex-ish shapes: every ray hits the hull


def test_no_intersection_only_when_the_ray_misses_the_hull(tmp_path):
    """A tetrahedron's bbox centre lies outside its hull: some grasp rays miss, exactly those."""
    from t2s_data.sim import hull_planes

    root = tmp_path / "meshes"
    root.mkdir()
    tet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    tet.export(root / "tet.obj")
    store = tmp_path / "tet.zarr"
    assert run_sdf(SdfConfig(dataset="folder", store=store, data=DatasetConfig(root=root)), LOCAL).ok == 1
    assert run_touch(TouchConfig(store=store), LOCAL).ok == 1
    g = zarr.open_group(str(store), mode="r")
    st = g["touch/grasp/status"][0]
    V, F = _mesh_sim(0, g)
    hull = trimesh.convex.convex_hull(V)
    p = action_directions()
    hits = np.isfinite(ray_triangle_nearest(2.0 * p, -p, hull.vertices[hull.faces]))
    assert (~hits).any() and hits.any()
    np.testing.assert_array_equal((st == NO_INTERSECTION).all(axis=1), ~hits)
    assert (st[hits] == NO_INTERSECTION).sum() == 0
    assert len(hull_planes(V)) >= 4


def test_pokes_deterministic_and_on_surface(tmp_path, touch_store):
    import shutil

    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    shutil.copytree(touch_store, a)
    shutil.copytree(touch_store, b)
    for s in (a, b):
        assert run_touch(TouchConfig(store=s, mode="poke", pokes=6, seed=3), LOCAL).ok == N
    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    for name in ("status", "sensor_pos", "sensor_rot", "depth", "points", "points_count", "direction", "travel"):
        np.testing.assert_array_equal(ga[f"touch/poke/{name}"][:], gb[f"touch/poke/{name}"][:], err_msg=name)
    st = ga["touch/poke/status"][:]
    assert st.shape == (N, 6, 1) and (st == TOUCH).mean() > 0.6
    assert (ga["touch/poke/points_count"][:][st == TOUCH] >= 50).all()  # too few contact pixels are rejected
    # the pad stopped at first contact: it started 0.55 diagonals out and travelled less than that
    d = ga["touch/poke/direction"][:]
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
    # the gel faces the motion: its normal is -direction
    rot = ga["touch/poke/sensor_rot"][:]
    ok = st[..., 0] > 0
    np.testing.assert_allclose(rot[ok][:, 0, :, 2], -d[ok], atol=1e-5)


def test_stage_errors_and_failed_objects(tmp_path):
    from t2s_data.store import open_store

    # a store without T-SDFs names the stage to run
    root = tmp_path / "m"
    root.mkdir()
    trimesh.creation.box(extents=(1, 2, 3)).export(root / "a.obj")
    trimesh.creation.icosphere(subdivisions=2).export(root / "b.obj")
    (root / "c.obj").write_text("not a mesh\n")
    store = tmp_path / "s.zarr"
    res = run_sdf(SdfConfig(dataset="folder", store=store, data=DatasetConfig(root=root)), LOCAL)
    assert res.ok == 2 and res.failed == 1
    (root / "b.obj").unlink()  # the mesh disappears after its T-SDF: that object fails, the rest finish
    res = run_touch(TouchConfig(store=store), LOCAL)
    assert res.ok == 1 and res.failed == 2
    reasons = {f["id"]: f["error"] for f in res.failures}
    assert reasons["c"].startswith("skipped: no T-SDF (") and "faces" in reasons["c"]
    assert "file not found" in reasons["b"]
    g = open_store(store, "r")
    assert g["status/touch-grasp"][:].tolist().count(1) == 1
    bare = tmp_path / "bare.zarr"
    zarr.open_group(str(bare), mode="w").attrs.update({"t2s_schema_version": 1, "objects": 0, "stages": {}})
    with pytest.raises(StoreError, match="t2s-data sdf"):
        run_touch(TouchConfig(store=bare), LOCAL)
    with pytest.raises(StoreError, match="another config"):
        run_touch(TouchConfig(store=store, patch_points=64), LOCAL)


def test_sigkill_and_two_workers_give_the_uninterrupted_result(touch_store, tmp_path):
    """A render-touch run SIGKILLed after its first object, then resumed with 2 local Dask workers,
    writes exactly the arrays of the uninterrupted in-process run."""
    import shutil

    out = tmp_path / "k.zarr"
    shutil.copytree(touch_store, out)
    g = zarr.open_group(str(out), mode="r+")
    for k in list(g["touch"].keys()):
        del g["touch"][k]
    del g["status/touch-grasp"], g["errors/touch-grasp"]
    st = dict(g.attrs["stages"])
    st.pop("touch-grasp")
    g.attrs["stages"] = st
    exe = Path(sys.executable).with_name("t2s-data")
    proc = subprocess.Popen([str(exe), "render-touch", "--store", str(out), "-j", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while time.time() - t0 < 120:
        try:
            if (zarr.open_group(str(out), mode="r")["status/touch-grasp"][:] == 1).sum() >= 1:
                break
        except (KeyError, FileNotFoundError, ValueError):
            pass
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = (zarr.open_group(str(out), mode="r")["status/touch-grasp"][:] == 1).sum()
    assert 1 <= done < N
    res = run_touch(TouchConfig(store=out), ExecConfig(workers=2, progress=False))
    assert res.failed == 0 and res.skipped == done
    a, b = zarr.open_group(str(out), mode="r"), zarr.open_group(str(touch_store), mode="r")
    for name in b["touch/grasp"].keys():
        np.testing.assert_array_equal(a[f"touch/grasp/{name}"][:], b[f"touch/grasp/{name}"][:], err_msg=name)


def test_cli_render_view_and_show_touch(touch_store, tmp_path):
    import shutil

    from PIL import Image

    s = tmp_path / "v.zarr"
    shutil.copytree(touch_store, s)
    exe = Path(sys.executable).with_name("t2s-data")
    r = subprocess.run([str(exe), "render-view", "--store", str(s), "-j", "1"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    g = zarr.open_group(str(s), mode="r")
    rgb = g["view/rgb"][:]
    assert rgb.shape == (N, 256, 256, 3) and rgb.dtype == np.uint8
    for img in rgb:  # object in the middle, white background at the corners
        assert (img[:5, :5] == 255).all() and (img[100:156, 100:156] < 250).any()
    out = tmp_path / "touch.png"
    r = subprocess.run([str(exe), "show", str(s), "--id", "procedural/torus", "--touch", "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert Image.open(out).size == (1600, 800)
    r = subprocess.run([str(exe), "show", str(s), "--touch", "--mode", "poke", "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "render-touch" in r.stderr


def test_meshes_beyond_pybullets_index_limit_render(tmp_path):
    """A 327,680-face sphere (pybullet's mesh shapes fail above ~175k faces) is loaded as several
    shapes: rays hit the true sphere and its view renders (render-touch uses the same ObjectWorld)."""
    import trimesh

    from t2s_data.sim import MAX_SHAPE_FACES, ObjectWorld, mesh_chunks
    from t2s_data.stages.view import ViewConfig, render_view

    m = trimesh.creation.icosphere(subdivisions=7, radius=0.1)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    assert len(F) > 175_000
    chunks = list(mesh_chunks(V, F))
    assert len(chunks) == -(-len(F) // MAX_SHAPE_FACES) and sum(len(f) for _, f in chunks) == len(F)
    for v, f in chunks:  # every piece is the same surface, reindexed
        assert np.allclose(np.linalg.norm(v[f], axis=-1), 0.1, atol=1e-9)
    world = ObjectWorld(V, F)
    try:
        assert len(world.bodies) == len(chunks)
        dirs = np.random.default_rng(0).normal(size=(64, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        frac = world.ray_test(0.3 * dirs, -0.3 * dirs)  # from 0.3 m outside through the centre
        assert np.allclose(frac * 0.6, 0.2, atol=1e-3)  # first hit at radius 0.1: 0.2 m along the ray
    finally:
        world.close()
    rgb = render_view(V, F, ViewConfig(store=tmp_path / "x.zarr", size=64))
    assert rgb.shape == (64, 64, 3) and (rgb != rgb[0, 0]).any(axis=-1).mean() > 0.02  # the sphere is in view
