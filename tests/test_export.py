"""Reconstruction stores in `t2s-data info` / `show`, and `t2s-data export` (issue 20)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from t2s_data.cli import app

runner = CliRunner()
R = 24
IDS = ["procedural/ball", "procedural/off"]
NORM_CENTER = np.array([[5.0, 0.0, 0.0], [0.0, -2.0, 1.0]])
NORM_SCALE = np.array([4.0, 0.5])
SIM_CENTER = np.array([[4.0, 0.0, 0.0], [0.0, -2.0, 1.0]])
SIM_SCALE = np.array([0.5, 0.1])


def _ball(r, c=(0.0, 0.0, 0.0)):
    x = np.linspace(-1, 1, R)
    p = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1)
    return np.clip(np.linalg.norm(p - np.asarray(c), axis=-1) - r, -0.2, 0.2).astype(np.float32)


def _data_store(path):
    """A data store of two balls (radius 0.5 at the origin, 0.4 at (0.2, 0, 0), canonical) with grasp contact
    points and charts for the first."""
    g = zarr.open_group(str(path), mode="w")
    n = len(IDS)
    g.attrs.update({"t2s_schema_version": 1, "objects": n, "dataset": {"name": "synthetic"}, "stages": {}})
    a = g.create_array("ids", shape=(n,), dtype=str, chunks=(n,), fill_value="")
    a[:] = np.asarray(IDS, dtype=object)
    g.create_array("split", shape=(n,), dtype=str, chunks=(n,), fill_value="")[:] = np.asarray(["test"] * n, dtype=object)
    a = g.create_array("sdf", data=np.stack([_ball(0.5), _ball(0.4, (0.2, 0, 0))]), chunks=(1, R, R, R))
    a.attrs.update({"grid_origin": [-1.0, -1.0, -1.0], "voxel_size": 2 / (R - 1), "truncation": 0.2})
    g.create_array("status/sdf", data=np.ones(n, np.uint8))
    g.create_array("errors/sdf", shape=(n,), dtype=str, chunks=(n,), fill_value="")
    for k, v in (("norm_center", NORM_CENTER), ("norm_scale", NORM_SCALE), ("sim_center", SIM_CENTER),
                 ("sim_scale", SIM_SCALE)):
        g.create_array(k, data=v)
    pts = np.zeros((n, 2, 4, 8, 3), np.float32)  # (object, action, finger, K, 3), canonical
    pts[0, 0, 1] = [0.5, 0.0, 0.0]
    pts[0, 1, 2, :5] = [0.0, -0.5, 0.0]
    st = np.zeros((n, 2, 4), np.uint8)
    st[0, 0, 1] = st[0, 1, 2] = 2
    cnt = np.zeros((n, 2, 4), np.int32)
    cnt[0, 0, 1], cnt[0, 1, 2] = 8, 5
    g.create_array("touch/grasp/points", data=pts)
    g.create_array("touch/grasp/status", data=st)
    g.create_array("touch/grasp/points_count", data=cnt)
    ch = np.zeros((n, 2, 4, 6, 4), np.float32)  # (object, action, finger, chart vertex, xyz + status)
    ch[0, 0, 1, :, :3] = [0.0, 0.0, 0.5]
    ch[0, 0, 1, :, 3] = 2
    g.create_array("charts", data=ch)
    return path


def _recon_store(path, gt):
    g = zarr.open_group(str(path), mode="w")
    g.attrs.update({"t2s_schema_version": 1, "kind": "reconstruction", "gt_store": str(gt), "method": "touch2shape-T",
                    "touch_points": None, "settings": {"actions_used": [0, 1]}})
    a = g.create_array("ids", shape=(2,), dtype=str, chunks=(2,), fill_value="")
    a[:] = np.asarray(IDS, dtype=object)
    a = g.create_array("sdf", data=np.stack([_ball(0.55), np.full((R, R, R), 0.2, np.float32)]), chunks=(1, R, R, R))
    a.attrs.update({"grid_origin": [-1.0, -1.0, -1.0], "voxel_size": 2 / (R - 1), "units": "canonical"})
    g.create_array("status/reconstruct", data=np.array([1, 2], np.uint8))
    e = g.create_array("errors/reconstruct", shape=(2,), dtype=str, chunks=(2,), fill_value="")
    e[:] = np.asarray(["", "empty mesh: the T-SDF has no zero crossing"], dtype=object)
    return path


@pytest.fixture()
def stores(tmp_path):
    gt = _data_store(tmp_path / "demo.zarr")
    return gt, _recon_store(tmp_path / "recon.zarr", gt)


def test_info_and_show_on_a_reconstruction_store(stores, tmp_path):
    gt, rec = stores
    r = runner.invoke(app, ["info", str(rec), "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["kind"] == "reconstruction" and data["objects"] == 2 and data["method"] == "touch2shape-T"
    s = data["stages"]["reconstruct"]
    assert (s["ok"], s["failed"], s["pending"]) == (1, 1, 0) and s["failures"][0]["id"] == "procedural/off"
    assert data["gt_store"] == str(gt) and data["grid"]["resolution"] == R
    r = runner.invoke(app, ["info", str(rec)])
    assert r.exit_code == 0, r.output
    assert "reconstruction store" in r.output and "no zero crossing" in r.output and "objects" in r.output
    png = tmp_path / "rec.png"
    r = runner.invoke(app, ["show", str(rec), "--out", str(png)])
    assert r.exit_code == 0, r.output
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[0] > 500 and img.std() > 0.05
    r = runner.invoke(app, ["show", str(rec), "--id", "procedural/off", "--out", str(tmp_path / "off.png")])
    assert r.exit_code == 0, r.output  # an empty reconstruction is shown, with its note
    for flag in ("--touch", "--charts"):
        r = runner.invoke(app, ["show", str(rec), flag, "--out", str(tmp_path / "t.png")])
        assert r.exit_code == 2 and "reconstruction store" in r.output and "t2s-data sdf" not in r.output


def _bbox(path):
    import trimesh

    m = trimesh.load(path, force="mesh")
    return np.asarray(m.bounds)


@pytest.mark.parametrize("fmt", ["obj", "ply", "glb"])
def test_export_round_trip_in_each_frame(stores, tmp_path, fmt):
    import trimesh

    gt, _ = stores
    h = 0.5  # the ball's radius, canonical (marching cubes at R = 24: within ~1/3 voxel)
    tol = 0.35 * 2 / (R - 1)
    for frame, centre, scale in (("canonical", np.zeros(3), 1.0),
                                 ("source", NORM_CENTER[0], 1 / NORM_SCALE[0]),
                                 ("sim", (NORM_CENTER[0] - SIM_CENTER[0]) * SIM_SCALE[0], SIM_SCALE[0] / NORM_SCALE[0])):
        out = tmp_path / f"{fmt}-{frame}"
        r = runner.invoke(app, ["export", "--store", str(gt), "--out", str(out), "--format", fmt, "--frame", frame,
                                "--ids", "procedural/ball"])
        assert r.exit_code == 0, r.output
        b = _bbox(out / "meshes" / "procedural" / f"ball.{fmt}")
        np.testing.assert_allclose(b, [centre - h * scale, centre + h * scale], atol=tol * scale)
        contacts = np.asarray(trimesh.load(out / "contacts" / "procedural" / "ball.ply").vertices)
        assert len(contacts) == 13  # 8 + 5 valid points of two touches
        np.testing.assert_allclose(contacts[0], centre + np.array([0.5, 0, 0]) * scale, atol=1e-5)
        charts = np.asarray(trimesh.load(out / "charts" / "procedural" / "ball.ply").vertices)
        np.testing.assert_allclose(charts, np.tile(centre + np.array([0, 0, 0.5]) * scale, (6, 1)), atol=1e-5)
        manifest = json.loads((out / "export.json").read_text())
        assert manifest["frame"] == frame and [o["id"] for o in manifest["objects"]] == ["procedural/ball"]


def test_export_reconstruction_store_and_scores_again(stores, tmp_path):
    gt, rec = stores
    out = tmp_path / "rec"
    r = runner.invoke(app, ["export", "--store", str(rec), "--out", str(out), "--frame", "source"])
    assert r.exit_code == 0, r.output
    assert "skipped" in r.output and "no zero crossing" in r.output  # the failed reconstruction
    b = _bbox(out / "meshes" / "procedural" / "ball.obj")
    np.testing.assert_allclose(b, [NORM_CENTER[0] - 0.55 / 4, NORM_CENTER[0] + 0.55 / 4], atol=0.01)
    assert (out / "contacts" / "procedural" / "ball.ply").is_file()  # the GT store's touches of actions 0, 1
    assert not (out / "meshes" / "procedural" / "off.obj").exists()
    from typer.testing import CliRunner as _Runner

    from t2s_train.eval_cli import app as eval_app

    r = _Runner().invoke(eval_app, ["--metric", "cd", "--units", "l2", "--frame", "canonical", "--points", "4000",
                                    "--draws", "1", "--pred", str(out / "meshes"), "--gt", str(gt),
                                    "--pred-frame", "source", "--out", str(tmp_path / "score")])
    assert r.exit_code == 0, r.output
    import csv

    with open(tmp_path / "score" / "cd_per_object.csv") as fh:
        row = next(csv.DictReader(fh))
    assert row["status"] == "ok" and float(row["value"]) == pytest.approx(2 * 0.05 ** 2, rel=0.5)


def test_export_refusals(stores, tmp_path):
    gt, rec = stores
    r = runner.invoke(app, ["export", "--store", str(gt), "--out", str(tmp_path / "x"), "--format", "stl"],
                      env={"COLUMNS": "200"})
    assert r.exit_code == 2 and "'stl' is not one of 'obj', 'ply', 'glb'" in r.output, r.output  # a choice
    r = runner.invoke(app, ["export", "--store", str(gt), "--out", str(tmp_path / "x"), "--ids", "nope"])
    assert r.exit_code == 2 and "no object" in r.output
    g = zarr.open_group(str(rec), mode="r+")
    del g.attrs["gt_store"]
    r = runner.invoke(app, ["export", "--store", str(rec), "--out", str(tmp_path / "x"), "--frame", "sim"])
    assert r.exit_code == 2 and "gt_store" in r.output
