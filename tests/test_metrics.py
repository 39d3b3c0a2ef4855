"""Shape metrics (t2s_train/shape_metrics.py, _emd.py) and `t2s-eval --metric cd|emd` end to end."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from t2s_train import shape_metrics as sm


def _scipy_emd(x, y):
    c = cdist(x, y)
    a, b = linear_sum_assignment(c)
    return c[a, b].sum() / len(x)


def _sphere_points(n, rng, r=1.0, c=(0.0, 0.0, 0.0)):
    p = rng.normal(size=(n, 3))
    return r * p / np.linalg.norm(p, axis=1, keepdims=True) + np.asarray(c)


def _clouds():
    rng = np.random.default_rng(7)
    yield "uniform", rng.random((300, 3)), rng.random((300, 3))
    centers = rng.random((5, 3)) * 4
    yield "clustered", (centers[rng.integers(0, 5, 400)] + 0.01 * rng.normal(size=(400, 3))), rng.random((400, 3))
    yield "duplicates", np.repeat(rng.random((40, 3)), 8, axis=0), np.repeat(rng.random((80, 3)), 4, axis=0)
    yield "all-equal", np.zeros((50, 3)), np.ones((50, 3))
    yield "shifted-spheres", _sphere_points(500, rng), _sphere_points(500, rng, 0.7, (0.4, 0, 0))
    yield "small", rng.random((3, 3)), rng.random((3, 3))


@pytest.mark.parametrize("name,x,y", list(_clouds()), ids=[c[0] for c in _clouds()])
def test_exact_emd_equals_scipy(name, x, y):
    r = sm.emd_with_certificate(x, y)
    assert r.exact and r.bound <= 1e-12
    assert abs(r.emd - _scipy_emd(x, y)) <= 1e-9
    assert sorted(r.assignment.tolist()) == list(range(len(x)))  # a permutation
    assert np.isclose(np.linalg.norm(x - y[r.assignment], axis=1).sum() / len(x), r.emd, rtol=0, atol=1e-12)


@pytest.mark.parametrize("opts", [
    {"coarse": 0},  # no coarse assignment: kNN graph + lexicographic matching only
    {"coarse": 128, "warm": False},  # coarse edges without the dual warm start
    {"violations_per_row": 1, "k": 2, "coarse": 0},  # a poor graph: many certificate rounds
    {"parallel": True},  # multithreaded certificate pass and k-d tree queries
], ids=["no-coarse", "cold", "many-rounds", "parallel"])
def test_exact_emd_solver_paths(opts):
    from t2s_train import _emd

    rng = np.random.default_rng(11)
    for x, y in [(rng.random((600, 3)), rng.random((600, 3)) + [0.8, 0, 0]),  # apart: large coarse solve
                 (_sphere_points(600, rng), _sphere_points(600, rng)),  # two samplings of one surface
                 (np.repeat(rng.random((60, 3)), 10, axis=0), np.round(rng.random((600, 3)), 1))]:  # ties
        r = _emd.exact_assignment(x, y, **opts)
        assert abs(r["cost"] - _scipy_emd(x, y) * len(x)) <= 1e-9 * len(x)
        assert r["gap"] <= 1e-9 and sorted(r["col4row"].tolist()) == list(range(len(x)))
        assert r["lower_bound"] <= r["cost"] + 1e-12 and np.isclose(r["cost"], np.linalg.norm(x - y[r["col4row"]], axis=1).sum())
    if opts.get("violations_per_row") == 1:
        assert r["rounds"] > 1


def test_knn_far_separates_good_and_poor_matches():
    from t2s_train import _emd

    rng = np.random.default_rng(5)
    a, b = _sphere_points(1000, rng), _sphere_points(1000, rng)
    assert _emd.knn_edges(a, b, 4)[2] < 1.5 < _emd.FAR < _emd.knn_edges(a, b + [1.0, 0, 0], 4)[2]


def test_exact_emd_2048_surface_samples():
    from t2s_data.datasets.demo import procedural_mesh

    rng = np.random.default_rng(0)
    v, f = procedural_mesh("torus")
    x, y = sm.sample_surface(v, f, 2048, rng), sm.sample_surface(v, f, 2048, rng) * 0.9
    assert abs(sm.emd(x, y) - _scipy_emd(x, y)) <= 1e-9


def test_emd_degenerate_inputs():
    assert sm.emd(np.zeros((1, 3)), np.array([[3.0, 4.0, 0.0]])) == 5.0
    with pytest.raises(ValueError, match="equal point counts"):
        sm.emd(np.zeros((10, 3)), np.zeros((11, 3)))
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        sm.emd(np.zeros((10, 2)), np.zeros((10, 2)))
    with pytest.raises(ValueError, match="no points"):
        sm.emd(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="NaN"):
        sm.emd(np.full((4, 3), np.nan), np.zeros((4, 3)))


def test_approximate_emd_within_its_bound():
    rng = np.random.default_rng(3)
    x, y = rng.random((400, 3)), rng.random((400, 3)) + 0.2
    exact = sm.emd(x, y)
    for eps in (1e-2, 1e-4):
        r = sm.emd_with_certificate(x, y, approx_eps=eps)
        assert not r.exact and r.bound == eps
        assert exact - 1e-12 <= r.emd <= exact + eps


@pytest.mark.parametrize("backend", ["scipy", "pykdtree"])
def test_chamfer_matches_brute_force(backend):
    if backend == "pykdtree":
        pytest.importorskip("pykdtree")
    rng = np.random.default_rng(1)
    p, g = rng.random((500, 3)), rng.random((700, 3)) * 1.2
    d = cdist(p, g)
    brute = (d.min(axis=1) ** 2).mean() + (d.min(axis=0) ** 2).mean()
    assert np.isclose(sm.chamfer_l2(p, g, backend), brute, rtol=1e-12)
    assert np.isclose(sm.chamfer_activevt(p, g, backend), 9000 * brute, rtol=1e-12)


def _icosphere(r):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=5, radius=r)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_chamfer_of_concentric_spheres():
    r1, r2 = 0.10, 0.12  # metres: ActiveVT-sized objects
    rng = np.random.default_rng(0)
    a = sm.sample_surface(*_icosphere(r1), 30_000, rng)
    b = sm.sample_surface(*_icosphere(r2), 30_000, rng)
    expected = 9000 * 2 * (r2 - r1) ** 2  # both directions: every NN is radial, |r1 - r2| away
    assert sm.chamfer_activevt(a, b) == pytest.approx(expected, rel=0.03)


def test_fscore_and_iou_analytic():
    rng = np.random.default_rng(2)
    a, b = _sphere_points(4000, rng, 1.0), _sphere_points(4000, rng, 1.1)
    assert sm.fscore(a, b, 0.15)[0] == 1.0  # every NN is ≤ 0.1 + sampling gap away
    assert sm.fscore(a, b, 0.05) == (0.0, 0.0, 0.0)
    assert sm.fscore(a, a, 1e-9) == (1.0, 1.0, 1.0)
    x = np.linspace(-1, 1, 64)
    r = np.linalg.norm(np.stack(np.meshgrid(x, x, x, indexing="ij"), -1), axis=-1)
    iou = sm.tsdf_iou(r - 0.5, r - 0.6)
    assert iou == pytest.approx((0.5 / 0.6) ** 3, rel=0.05)
    assert sm.tsdf_iou(r - 0.5, r - 0.5) == 1.0


# ----------------------------------------------------------------------------- CLI


R = 24


def _sdf_sphere(r, c=(0.0, 0.0, 0.0)):
    x = np.linspace(-1, 1, R)
    p = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1)
    return np.clip(np.linalg.norm(p - np.asarray(c), axis=-1) - r, -0.2, 0.2).astype(np.float32)


def _write_store(path, ids, sdfs, gt=True, status=None):
    import zarr

    g = zarr.open_group(str(path), mode="w")
    g.attrs.update({"t2s_schema_version": 1, "objects": len(ids)} | ({} if gt else {"kind": "reconstruction"}))
    a = g.create_array("ids", shape=(len(ids),), dtype=str, chunks=(len(ids),), fill_value="")
    a[:] = np.asarray(ids, dtype=object)
    a = g.create_array("sdf", data=np.stack(sdfs), chunks=(1, R, R, R))
    a.attrs.update({"grid_origin": [-1.0, -1.0, -1.0], "voxel_size": 2 / (R - 1), "units": "canonical"})
    n = len(ids)
    if gt:
        g.create_array("norm_center", data=np.zeros((n, 3)))
        g.create_array("norm_scale", data=np.full(n, 2.0))  # canonical = original × 2
        g.create_array("sim_center", data=np.zeros((n, 3)))
        g.create_array("sim_scale", data=np.full(n, 0.25))  # sim = original / 4 → canonical / 8
        g.create_array("status/sdf", data=np.ones(n, np.uint8) if status is None else np.asarray(status, np.uint8))
    elif status is not None:
        g.create_array("status/reconstruct", data=np.asarray(status, np.uint8))


@pytest.fixture()
def stores(tmp_path):
    gt, rec = tmp_path / "demo.zarr", tmp_path / "recon.zarr"
    _write_store(gt, ["procedural/ball", "procedural/off", "pybullet/lonely"],
                 [_sdf_sphere(0.5), _sdf_sphere(0.4, (0.2, 0, 0)), _sdf_sphere(0.3)])
    _write_store(rec, ["procedural/ball", "procedural/off", "extra/ghost"],
                 [_sdf_sphere(0.55), np.full((R, R, R), 0.2, np.float32), _sdf_sphere(0.3)], gt=False)
    return rec, gt


def _invoke(args):
    from typer.testing import CliRunner

    from t2s_train.eval_cli import app

    r = CliRunner().invoke(app, args, env={"COLUMNS": "200"})  # error panels unwrapped
    return r, r.output + (r.stderr if hasattr(r, "stderr") and r.stderr_bytes is not None else "")


def test_cli_emd_on_stores(stores, tmp_path):
    rec, gt = stores
    out = tmp_path / "report"
    r, text = _invoke(["--metric", "emd", "--pred", str(rec), "--gt", str(gt), "--points", "256",
                       "--frame", "canonical", "--out", str(out)])
    assert r.exit_code == 0, text
    rows = {row["id"]: row for row in csv.DictReader(open(out / "emd_per_object.csv"))}
    assert set(rows) == {"procedural/ball", "procedural/off"}
    assert rows["procedural/ball"]["status"] == "ok"
    assert 0.04 < float(rows["procedural/ball"]["value"]) < 0.2  # radii 0.5 vs 0.55, + sampling noise at N = 256
    assert float(rows["procedural/ball"]["iou"]) == pytest.approx((0.5 / 0.55) ** 3, abs=0.08)
    assert rows["procedural/off"]["status"] == "degenerate"  # no zero crossing: penalty
    assert float(rows["procedural/off"]["value"]) == pytest.approx(np.hypot(0.2, 0.4), abs=0.03)  # ≈ mean |g|
    assert "EMD (TouchSDF)" in rows["procedural/ball"]["unit"]
    s = json.loads((out / "emd_summary.json").read_text())["summary"]
    assert s["missing_in_pred"] == ["pybullet/lonely"] and s["missing_in_gt"] == ["extra/ghost"]
    assert s["degenerate"] == ["procedural/off"] and s["all"]["count"] == 2 and s["ok_only"]["count"] == 1
    assert set(s["per_category"]) == {"procedural"} and s["exact"] and "unit" in s
    assert (out / "emd_hist.png").stat().st_size > 1000
    assert "pybullet/lonely" in text and "extra/ghost" in text and "unit" in text


def test_metric_run_in_worker_processes_is_identical(stores):
    from t2s_train.metric_eval import MetricConfig, run

    rec, gt = stores
    res = [run(MetricConfig(metric="emd", pred=rec, gt=gt, points=128, jobs=j)) for j in (1, 2)]
    strip = [[{k: v for k, v in r.items()} for r in x.rows] for x in res]
    assert strip[0] == strip[1] and [r["id"] for r in res[1].rows] == ["procedural/ball", "procedural/off"]


def test_cli_cd_on_stores_activevt(stores, tmp_path):
    rec, gt = stores
    out = tmp_path / "cd"
    r, text = _invoke(["--metric", "cd", "--pred", str(rec), "--gt", str(gt), "--points", "30000",
                       "--units", "activevt", "--out", str(out)])
    assert r.exit_code == 0, text
    rows = {row["id"]: row for row in csv.DictReader(open(out / "cd_per_object.csv"))}
    # sim = canonical / 8: radii 0.0625 and 0.06875 m → 9000 × 2 × 0.00625² ≈ 0.70 (+ marching cubes)
    assert float(rows["procedural/ball"]["value"]) == pytest.approx(9000 * 2 * (0.05 / 8) ** 2, rel=0.2)
    assert "ActiveVT" in rows["procedural/ball"]["unit"]
    r, text = _invoke(["--metric", "cd", "--pred", str(rec), "--gt", str(gt), "--frame", "canonical"])
    assert r.exit_code == 2 and "--frame sim" in text
    r, text = _invoke(["--metric", "emd", "--pred", str(rec), "--gt", str(gt), "--units", "activevt"])
    assert r.exit_code == 2 and "does not apply" in text


def _obj(path, v, f):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in v) + "".join(f"f {a+1} {b+1} {c+1}\n" for a, b, c in f))


def test_cli_cd_on_folders(tmp_path, monkeypatch):
    pred, gt = tmp_path / "meshes", tmp_path / "gt_meshes"
    v, f = _icosphere(1.0)
    _obj(gt / "mugs" / "a.obj", v, f)
    _obj(gt / "mugs" / "b.obj", v * 2, f)
    _obj(gt / "c.obj", v, f)
    _obj(pred / "mugs" / "a.obj", v * 1.1, f)
    np.save(pred / "mugs" / "b.npy", np.random.default_rng(0).normal(size=(5000, 3)) * 0 + 2 * v[:1])  # one point
    (pred / "d.obj").write_text("")  # empty file, and not in gt
    monkeypatch.chdir(tmp_path)
    r, text = _invoke(["--metric", "cd", "--pred", "meshes/", "--gt", "gt_meshes/"])
    assert r.exit_code == 0, text
    assert "c" in text and "d" in text and "ActiveVT" in text
    r, text = _invoke(["--metric", "cd", "--pred", "meshes/", "--gt", "gt_meshes/", "--points", "5000",
                       "--units", "l2", "--frame", "none", "--out", "rep"])
    assert r.exit_code == 0, text
    rows = {row["id"]: row for row in csv.DictReader(open(tmp_path / "rep" / "cd_per_object.csv"))}
    assert set(rows) == {"mugs/a", "mugs/b"} and all(x["status"] == "ok" for x in rows.values())
    assert float(rows["mugs/a"]["value"]) == pytest.approx(2 * 0.1 ** 2, rel=0.1)
    s = json.loads((tmp_path / "rep" / "cd_summary.json").read_text())["summary"]
    assert s["missing_in_pred"] == ["c"] and s["missing_in_gt"] == ["d"] and list(s["per_category"]) == ["mugs"]


def test_cli_subcommands_kept(tmp_path):
    r, text = _invoke(["--help"])
    assert r.exit_code == 0 and "vqvae" in text and "policy" in text and "--metric" in text
    r, text = _invoke(["policy"])  # a real command now: its required options are named
    assert r.exit_code == 2 and "Missing option" in text
    r, text = _invoke(["vqvae", "--help"])
    assert r.exit_code == 0 and "--checkpoint" in text
    r, text = _invoke(["--metric", "emd", "--pred", str(tmp_path / "nope"), "--gt", str(tmp_path)])
    assert r.exit_code == 2 and "does not exist" in text
    r, text = _invoke(["--metric", "iou", "--pred", str(tmp_path), "--gt", str(tmp_path)])
    assert r.exit_code == 2 and "'iou' is not one of 'cd', 'emd'" in text, text  # a choice


# ----------------------------------------------------------------------------- --pred-frame (issue 20)


@pytest.fixture()
def offset_gt(tmp_path):
    """A GT store of one ball whose source mesh sits at (5, 0, 0) with radius 0.125 (norm_scale 4), and whose
    simulator frame is the source frame shifted by (4, 0, 0) and scaled 0.5."""
    import zarr

    path = tmp_path / "gt.zarr"
    _write_store(path, ["procedural/ball"], [_sdf_sphere(0.5)])
    g = zarr.open_group(str(path), mode="r+")
    g["norm_center"][:] = np.array([[5.0, 0.0, 0.0]])
    g["norm_scale"][:] = np.array([4.0])
    g["sim_center"][:] = np.array([[4.0, 0.0, 0.0]])
    g["sim_scale"][:] = np.array([0.5])
    return path


def _cd_l2(tmp_path, pred, gt, *extra):
    out = tmp_path / f"rep{len(list(tmp_path.glob('rep*')))}"
    r, text = _invoke(["--metric", "cd", "--units", "l2", "--frame", "canonical", "--points", "5000", "--draws", "1",
                       "--pred", str(pred), "--gt", str(gt), "--out", str(out), *extra])
    assert r.exit_code == 0, text
    with open(out / "cd_per_object.csv") as fh:
        row = next(csv.DictReader(fh))
    return float(row["value"]), row.get("frame_warning") or "", text, json.loads((out / "cd_summary.json").read_text())


def test_pred_frame_source_and_sim(offset_gt, tmp_path):
    v, f = _icosphere(0.125)
    src = v + np.array([5.0, 0.0, 0.0])  # the ball in its source mesh's units
    _obj(tmp_path / "mine" / "procedural" / "ball.obj", src, f)
    good, warn, text, s = _cd_l2(tmp_path, tmp_path / "mine", offset_gt, "--pred-frame", "source")
    assert good < 1e-3 and not warn and s["summary"]["pred_frame"] == "source"  # sampling + marching cubes at R = 24
    assert "another frame" not in text
    bad, warn, text, s = _cd_l2(tmp_path, tmp_path / "mine", offset_gt)  # read as canonical: far off the grid
    assert bad > 10 and "leaves the grid" in warn and s["summary"]["frame_warnings"] == ["procedural/ball"]
    flat = " ".join(text.split())  # the log handler wraps lines
    assert "does not look like it is in the ground truth's frame" in flat and "another frame" in flat
    _obj(tmp_path / "sim" / "procedural" / "ball.obj", (src - [4.0, 0.0, 0.0]) * 0.5, f)  # sim = (orig − sc) × ss
    sim, warn, _, _ = _cd_l2(tmp_path, tmp_path / "sim", offset_gt, "--pred-frame", "sim")
    assert sim == pytest.approx(good, rel=0.05) and not warn


def test_pred_frame_size_warning_and_refusals(stores, tmp_path):
    rec, gt = stores
    v, f = _icosphere(0.2)  # the GT ball has radius 0.5: 2.5× larger, inside the grid
    _obj(tmp_path / "small" / "procedural" / "ball.obj", v, f)
    value, warn, _, _ = _cd_l2(tmp_path, tmp_path / "small", gt)
    assert "bounding-box diagonal" in warn and "leaves the grid" not in warn
    assert value == pytest.approx(2 * 0.3 ** 2, rel=0.15)
    _obj(tmp_path / "close" / "procedural" / "ball.obj", v * 2.2, f)  # radius 0.44: within 2×, no warning
    _, warn, _, _ = _cd_l2(tmp_path, tmp_path / "close", gt)
    assert warn == ""
    r, text = _invoke(["--metric", "emd", "--pred", str(rec), "--gt", str(gt), "--pred-frame", "source"])
    assert r.exit_code == 2 and "drop --pred-frame" in text
    r, text = _invoke(["--metric", "emd", "--pred", str(tmp_path / "small"), "--gt", str(gt), "--pred-frame", "metres"])
    assert r.exit_code == 2 and "'metres' is not one of 'canonical', 'sim', 'source'" in text, text
    r, text = _invoke(["--metric", "emd", "--pred", str(tmp_path / "small"), "--gt", str(tmp_path / "close"),
                       "--pred-frame", "source"])
    assert r.exit_code == 2 and "is a folder" in text
