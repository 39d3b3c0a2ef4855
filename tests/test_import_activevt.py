"""`t2s-data import-activevt` on a tiny folder in ActiveVT's layout (files as pterotactyl writes them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr
from scipy.spatial.transform import Rotation

from t2s_data.datasets import DatasetConfig
from t2s_data.datasets.demo import procedural_mesh
from t2s_data.errors import StoreError
from t2s_data.runner import ExecConfig
from t2s_data.sensor import SensorConfig, backproject
from t2s_data.stages import activevt as av
from t2s_data.stages.activevt import (ImportConfig, canonical_to_sim, ref_frame_to_sensor, run,
                                      sensor_to_ref_frame)
from t2s_data.stages.sdf import SdfConfig
from t2s_data.stages.sdf import run as run_sdf
from t2s_data.stages.touch import sim_to_canonical

IDS = ("0001", "0002", "0003")  # 0003 gets a corrupt _points.npy
SHAPES = {"0001": "box", "0002": "sphere", "0003": "cone"}
SERIAL = ExecConfig(workers=1, progress=False)


def _write_obj(path: Path, V: np.ndarray, F: np.ndarray) -> None:
    lines = [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in V]  # ActiveVT's save_obj keeps 4 decimals
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")


def _activevt_object(root: Path, oid: str, rng: np.random.Generator) -> dict:
    """Write one object as pterotactyl's data_making.py does; return what was written (sim frame)."""
    V, F = procedural_mesh(SHAPES[oid])
    lo, hi = V.min(0), V.max(0)
    V = (V - (lo + hi) / 2) / (3.1 * (hi - lo).max())  # ActiveVT's scale_points(verts, 3.1)
    _write_obj(root / "object_info" / f"{oid}.obj", V, F)
    status = rng.choice([0, 1, 2], size=(50, 4), p=[0.2, 0.3, 0.5]).astype(np.uint8)
    status[0] = [2, 2, 2, 1]  # action 0: three touches, finger 3 has a ref frame but no touch file
    status[1] = 0  # action 1: missed the hull, only the empty sub-folders
    pos = np.zeros((50, 4, 3), np.float32)
    rot = np.zeros((50, 4, 3, 3), np.float32)
    touch, points = {}, {}
    for a in range(50):
        for f in range(4):
            d = root / "grasp_info" / oid / str(a) / str(f)
            d.mkdir(parents=True, exist_ok=True)  # ActiveVT mkdirs <a>/<f>/ and saves beside it
            if status[a, f] == 0:
                continue
            pos[a, f] = rng.uniform(-0.2, 0.2, 3)
            rot[a, f] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
            np.save(f"{d}_ref_frame.npy", {"pos": pos[a, f], "rot": rot[a, f]})
            if status[a, f] == 2:
                touch[a, f] = rng.integers(0, 256, (121, 121, 3), dtype=np.uint8)
                points[a, f] = rng.uniform(-0.15, 0.15, (int(rng.choice([1, 40, 300, 1000])), 3))
                np.save(f"{d}_touch.npy", touch[a, f])
                np.save(f"{d}_points.npy", points[a, f])
    view = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    gt = rng.uniform(-0.16, 0.16, (30_000, 3)).astype(np.float32)
    np.save(root / "images_colourful" / f"{oid}.npy", view)
    np.save(root / "point_cloud_info" / f"{oid}.npy", gt)
    return {"status": status, "pos": pos, "rot": rot, "touch": touch, "points": points, "view": view, "gt": gt}


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("ActiveDataset")
    for sub in ("object_info", "images_colourful", "point_cloud_info", "grasp_info", "objects"):
        (root / sub).mkdir()
    np.save(root / "objects" / "data_split.npy", {"recon_train": ["0001"], "valid": ["0002"], "test": ["0003"]})
    rng = np.random.default_rng(0)
    written = {oid: _activevt_object(root, oid, rng) for oid in IDS}
    bad = next(k for k, s in np.ndenumerate(written["0003"]["status"]) if s == 2)
    bad_path = root / "grasp_info" / "0003" / str(bad[0]) / f"{bad[1]}_points.npy"
    bad_path.write_bytes(bad_path.read_bytes()[:70])  # truncated: header without data
    store = tmp_path_factory.mktemp("stores") / "abc.zarr"
    sdf = run_sdf(SdfConfig(dataset="abc", store=store, data=DatasetConfig(root=root), resolution=16), SERIAL)
    assert sdf.ok == 3
    result = run(ImportConfig(root=root, store=store), SERIAL)
    return root, store, written, result, bad_path


def _transforms(g, i):
    return g["norm_center"][i], float(g["norm_scale"][i]), g["sim_center"][i], float(g["sim_scale"][i])


def test_import_writes_activevt_arrays(imported):
    root, store, written, result, bad_path = imported
    assert (result.ok, result.failed) == (2, 1)
    g = zarr.open_group(str(store), mode="r")
    ids = [str(x) for x in g["ids"][:]]
    assert list(g["status/import-activevt"][:]) == [1, 1, 2]
    err = str(g["errors/import-activevt"][ids.index("0003")])
    assert str(bad_path.relative_to(root)) in err and "not a readable .npy" in err
    base = g["touch/grasp"]
    assert base.attrs["source"] == "activevt" and "depth" not in base  # no depth for imported grasps
    for oid in ("0001", "0002"):
        i, w = ids.index(oid), written[oid]
        T = _transforms(g, i)
        st = base["status"][i]
        np.testing.assert_array_equal(st, w["status"])
        assert list(st[0]) == [2, 2, 2, 1] and not st[1].any()
        # sensor poses converted back give ActiveVT's ref frames
        pos, rot = sensor_to_ref_frame(canonical_to_sim(base["sensor_pos"][i], *T), base["sensor_rot"][i])
        valid = st > 0
        np.testing.assert_allclose(pos[valid], w["pos"][valid], atol=1e-6)
        np.testing.assert_allclose(rot[valid], w["rot"][valid], atol=1e-6)
        assert not base["sensor_pos"][i][~valid].any() and not base["sensor_rot"][i][~valid].any()
        rgb, pts, cnt = base["rgb"][i], base["points"][i], base["points_count"][i]
        assert not rgb[st != 2].any() and not cnt[st != 2].any() and not pts[st != 2].any()
        for (a, f), p in w["points"].items():
            np.testing.assert_array_equal(rgb[a, f], w["touch"][a, f])
            assert cnt[a, f] == len(p)
            back = canonical_to_sim(pts[a, f], *T)  # (K, 3): every point is one of ActiveVT's
            d = np.linalg.norm(back[:, None] - p[None], axis=-1).min(1)
            assert d.max() < 1e-6
            if len(p) >= pts.shape[2]:
                assert len(np.unique(pts[a, f], axis=0)) == pts.shape[2]  # a subset, no repeats
            else:
                assert len(np.unique(pts[a, f], axis=0)) == len(p)  # all of them, then repeats
        np.testing.assert_array_equal(g["view/rgb"][i], w["view"])
        np.testing.assert_allclose(canonical_to_sim(g["gt_points"][i], *T), w["gt"], atol=1e-6)
    assert not g["gt_points"][ids.index("0003")].any()  # failed: fill value


def test_activevt_frame_maps_onto_the_canonical_frame(imported):
    """object_info meshes are in ActiveVT's frame: their box corner lands on the canonical box corner."""
    root, store, written, _, _ = imported
    g = zarr.open_group(str(store), mode="r")
    i = [str(x) for x in g["ids"][:]].index("0001")  # the box: half extents in sim (0.5, 1/3, 2/9) / 3.1
    corner = np.array([0.5, 1 / 3, 2 / 9]) / 3.1
    canon = sim_to_canonical(corner, *_transforms(g, i))
    np.testing.assert_allclose(np.abs(canon), [0.9, 0.6, 0.4], atol=1e-3)  # unit-cube preset: longest half 0.9


def test_sensor_convention_reproduces_activevt_backprojection():
    """ActiveVT's depth_to_points (instance.py) and our backproject agree for the converted pose."""
    rng = np.random.default_rng(1)
    sensor = SensorConfig()
    depth = np.where(rng.random((121, 121)) < 0.3, rng.uniform(0.001, 0.025, (121, 121)), 0.0)
    depth[0, 0], depth[5, 100], depth[110, 3] = 0.02, 0.01, 0.015
    pos = rng.uniform(-0.2, 0.2, 3)
    rot = Rotation.random(random_state=3).as_matrix()
    # their formula: pyrender camera (x right, y up, looking along -z), rotated by rot @ R_y(-90 deg)
    r, c = np.nonzero(depth)
    z = depth[r, c]
    t = np.tan(np.deg2rad(40.0) / 2) / 60.0
    cam = np.stack([z * (c - 60) * t, -z * (r - 60) * t, -z], axis=1)
    theirs = cam @ (rot @ Rotation.from_euler("xyz", [0, -90, 0], degrees=True).as_matrix()).T + pos
    gel, srot = ref_frame_to_sensor(pos, rot, sensor)
    ours = backproject(depth, gel, srot, sensor)
    np.testing.assert_allclose(ours, theirs, atol=1e-12)
    np.testing.assert_allclose(srot.T @ srot, np.eye(3), atol=1e-12)
    assert np.linalg.det(srot) == pytest.approx(1.0)


def test_resume_is_a_noop_and_a_changed_config_is_refused(imported, tmp_path):
    root, store, written, _, bad_path = imported
    g = zarr.open_group(str(store), mode="r")
    before = {k: g[k][:] for k in ("touch/grasp/sensor_pos", "touch/grasp/points", "touch/grasp/rgb", "gt_points")}
    again = run(ImportConfig(root=root, store=store), SERIAL)
    assert (again.ok, again.failed, again.skipped) == (0, 1, 2)  # only the failed object is retried
    for k, v in before.items():
        np.testing.assert_array_equal(g[k][:], v)
    with pytest.raises(StoreError, match="another config"):
        run(ImportConfig(root=root, store=store, patch_points=64), SERIAL)


def test_fixed_file_and_cli(imported):
    from typer.testing import CliRunner

    from t2s_data.cli import app

    root, store, written, _, bad_path = imported
    parts = bad_path.relative_to(root / "grasp_info").parts
    a, f = int(parts[1]), int(parts[2].split("_")[0])
    original = written["0003"]["points"][a, f]
    np.save(bad_path, original)
    res = CliRunner().invoke(app, ["import-activevt", "--root", str(root), "--store", str(store), "-j", "1"])
    assert res.exit_code == 0, res.output
    g = zarr.open_group(str(store), mode="r")
    assert list(g["status/import-activevt"][:]) == [1, 1, 1]
    i = 2
    T = _transforms(g, i)
    back = canonical_to_sim(g["touch/grasp/points"][i][a, f], *T)
    assert np.linalg.norm(back[:, None] - original[None], axis=-1).min(1).max() < 1e-6


def test_bad_inputs(imported, tmp_path):
    root, store, written, _, _ = imported
    with pytest.raises(StoreError, match="t2s-data sdf --dataset abc"):
        run(ImportConfig(root=root, store=tmp_path / "none.zarr"), SERIAL)
    demo = tmp_path / "demo.zarr"
    run_sdf(SdfConfig(dataset="demo", store=demo, data=DatasetConfig(limit=1), resolution=8), SERIAL)
    with pytest.raises(StoreError, match="data set 'demo'"):
        run(ImportConfig(root=root, store=demo), SERIAL)
    from t2s_data.errors import DatasetError

    with pytest.raises(DatasetError, match="grasp_info"):
        run(ImportConfig(root=tmp_path, store=store), SERIAL)


def test_inconsistent_finger_files_fail_the_object(imported, tmp_path):
    root, _, written, _, _ = imported
    import shutil

    copy = tmp_path / "copy"
    for sub in ("grasp_info/0001", "images_colourful", "point_cloud_info"):
        shutil.copytree(root / sub, copy / sub)
    a, f = next(k for k in written["0001"]["points"])
    (copy / "grasp_info" / "0001" / str(a) / f"{f}_touch.npy").unlink()
    with pytest.raises(av.ActiveVTDataError, match=f"{f}_points.npy but not {f}_touch.npy"):
        av.read_object(copy, "0001")
    shutil.rmtree(copy / "grasp_info" / "0001" / "2")  # a dropped action folder: 4 x no intersection
    (copy / "grasp_info" / "0001" / str(a) / f"{f}_points.npy").unlink()
    obj = av.read_object(copy, "0001")
    assert not obj.status[2].any() and obj.status[a, f] == 1
    with pytest.raises(av.ActiveVTDataError, match="no grasp_info/0002/"):
        av.read_object(copy, "0002")



def test_chamfer_against_activevt_gt_points(imported, tmp_path):
    """An imported store scores CDs against ActiveVT's own GT points (issue 16: Table 1's protocol);
    --gt-points mesh samples the T-SDF's mesh instead; a store without them refuses `stored`."""
    import json

    from scipy.spatial import cKDTree

    from t2s_train.errors import ConfigError
    from t2s_train.metric_eval import MetricConfig, StoreSource, _seed
    from t2s_train.metric_eval import run as run_metric
    from t2s_train.metric_eval import write

    _, store, _, _, _ = imported
    g = zarr.open_group(str(store), mode="r")
    n_gt = g["gt_points"].shape[1]
    cfg = MetricConfig("cd", store, store, points=n_gt, frame="canonical", units="l2", draws=2, jobs=1)
    res = run_metric(cfg)
    assert res.summary["gt_points"] == "stored" and "gt_points" in res.summary["gt_samples"]
    from dataclasses import replace

    two = run_metric(replace(cfg, jobs=2))  # worker processes get the resolved choice too
    assert [r["value"] for r in two.rows] == [r["value"] for r in res.rows]
    src = StoreSource(store)
    ok_rows = [r for r in res.rows if r["status"] == "ok"]
    assert ok_rows
    for row in ok_rows:  # brute force: the prediction's samples against exactly the stored points
        i = src.index[row["id"]]
        gt = np.asarray(g["gt_points"][i], np.float64)
        vals = []
        for d in range(2):
            p = src.load(row["id"]).sample(n_gt, _seed(0, row["id"], d, 0))
            d1, _ = cKDTree(gt).query(p)
            d2, _ = cKDTree(p).query(gt)
            vals.append((d1 ** 2).mean() + (d2 ** 2).mean())
        assert row["value"] == pytest.approx(np.mean(vals), rel=1e-9)
    mesh = run_metric(MetricConfig("cd", store, store, points=2000, frame="canonical", units="l2", draws=1,
                                   jobs=1, gt_points="mesh"))
    assert mesh.summary["gt_points"] == "mesh" and "marching-cubes" in mesh.summary["gt_samples"]
    # the same T-SDF on both sides, sampled twice: a smaller CD than against ActiveVT's points
    # (the 16³ T-SDF's mesh is not exactly their surface)
    assert mesh.summary["all"]["mean"] < res.summary["all"]["mean"]
    write(res, tmp_path / "cd")
    doc = json.loads((tmp_path / "cd" / "cd_summary.json").read_text())
    assert doc["summary"]["gt_points"] == "stored" and doc["config"]["gt_points"] == "auto"  # as asked
    plain = tmp_path / "plain.zarr"  # a store without gt_points: auto = mesh, stored is refused
    run_sdf(SdfConfig(dataset="demo", store=plain, data=DatasetConfig(limit=1), resolution=16), SERIAL)
    assert run_metric(MetricConfig("cd", plain, plain, points=500, jobs=1)).summary["gt_points"] == "mesh"
    with pytest.raises(ConfigError, match="gt_points"):
        run_metric(MetricConfig("cd", plain, plain, points=500, jobs=1, gt_points="stored"))


def test_html_view_of_an_imported_object(imported):
    """`t2s-data show --html` on imported grasps (status in `status/import-activevt`, no hand poses): the
    stored sensor frames and contact patches, no hand."""
    from t2s_data.html_view import object_figure

    _, store, written, _, _ = imported
    g = zarr.open_group(str(store), mode="r")
    i = [str(x) for x in g["ids"][:]].index("0001")
    fig, s = object_figure(store, "0001", grasps="0,1")
    assert s["mode"] == "grasp" and s["grasps"] == [0, 1] and s["hands"] == 0
    assert s["sensor_frames"] == 4 and "action 1: no intersection" in fig.layout.title.text
    z = [t for t in fig.data if t.name == "action 0: sensor z"][0]
    seg = np.stack([np.asarray(z.x, float), np.asarray(z.y, float), np.asarray(z.z, float)], 1).reshape(-1, 3, 3)
    np.testing.assert_allclose(seg[:, 0], g["touch/grasp/sensor_pos"][i, 0], atol=1e-6)
    patch = [t for t in fig.data if t.name == "action 0: contact patches"][0]
    K = g["touch/grasp/points"].shape[3]
    want = np.concatenate([g["touch/grasp/points"][i, 0, f][:min(int(g["touch/grasp/points_count"][i, 0, f]), K)]
                           for f in range(3)])  # fingers 0-2 touched (written["0001"]["status"][0])
    assert list(written["0001"]["status"][0]) == [2, 2, 2, 1]
    np.testing.assert_allclose(np.stack([patch.x, patch.y, patch.z], 1), want, atol=1e-6)
