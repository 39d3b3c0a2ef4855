"""The sdf stage end to end: store contents, resume, config checks, bad input, CLI, info/show."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr
from typer.testing import CliRunner

from t2s_data.cli import app
from t2s_data.datasets import DatasetConfig
from t2s_data.errors import ConfigError, DatasetError, StoreError
from t2s_data.runner import ExecConfig
from t2s_data.stages.sdf import SdfConfig, run
from t2s_data.store import FAILED, OK, store_info

LOCAL = ExecConfig(workers=1, progress=False)


def arrays_of(path: Path) -> dict[str, np.ndarray]:
    g = zarr.open_group(str(path), mode="r")
    out = {}
    for name in ["ids", "split", "norm_center", "norm_scale", "sim_center", "sim_scale", "sdf", "source_sha256",
                 "status/sdf", "errors/sdf", "mesh_faces"]:
        out[name] = g[name][:]
    return out


def assert_same_store(a: Path, b: Path) -> None:
    x, y = arrays_of(a), arrays_of(b)
    for k in x:
        assert np.array_equal(x[k], y[k]), k


@pytest.fixture(scope="module")
def demo_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "demo.zarr"
    res = run(SdfConfig(dataset="demo", store=path, data=DatasetConfig(limit=8)), LOCAL)
    assert res.ok == 8 and res.failed == 0
    return path


def test_store_contents(demo_store):
    g = zarr.open_group(str(demo_store), mode="r")
    n = 8
    assert g["sdf"].shape == (n, 64, 64, 64) and g["sdf"].dtype == np.float32
    assert g["sdf"].chunks == (1, 64, 64, 64)
    a = g["sdf"].attrs
    assert a["sign"] == "negative_inside" and a["truncation"] == 0.2
    assert np.allclose(a["grid_origin"], -1) and a["voxel_size"] == pytest.approx(2 / 63)
    assert g.attrs["t2s_schema_version"] == 1 and "sdf" in g.attrs["stages"]
    assert g.attrs["stages"]["sdf"]["config"]["resolution"] == 64
    ids = list(g["ids"][:])
    assert ids[0].startswith("procedural/")
    # canonical = (original - center) * scale: the unit-cube preset puts the longest half-extent at 0.9
    from t2s_data.datasets.demo import procedural_mesh

    v, _ = procedural_mesh(ids[0].split("/", 1)[1])
    c = (v - g["norm_center"][0]) * g["norm_scale"][0]
    assert np.abs(c).max() == pytest.approx(0.9, abs=1e-9)
    # simulator frame: longest side 1/3.1 m, bbox centre at the origin
    s = (v - g["sim_center"][0]) * g["sim_scale"][0]
    assert np.ptp(s, axis=0).max() == pytest.approx(1 / 3.1)
    assert np.allclose((s.max(0) + s.min(0)) / 2, 0, atol=1e-12)
    assert all(len(h) == 64 for h in g["source_sha256"][:])
    # every stored field has values in the truncation range, inside and outside present
    sdf = g["sdf"][:]
    assert np.abs(sdf).max() <= 0.2 + 1e-7
    assert ((sdf < 0).reshape(n, -1).any(1)).all() and ((sdf > 0).reshape(n, -1).any(1)).all()


def test_rerun_skips_and_force_redoes(demo_store, tmp_path):
    res = run(SdfConfig(dataset="demo", store=demo_store, data=DatasetConfig(limit=8)), LOCAL)
    assert res.skipped == 8 and res.ok == 0
    res = run(SdfConfig(dataset="demo", store=demo_store, data=DatasetConfig(limit=8)),
              ExecConfig(workers=1, force=True, progress=False))
    assert res.ok == 8 and res.skipped == 0


def test_changed_config_is_refused(demo_store):
    with pytest.raises(StoreError, match="another config"):
        run(SdfConfig(dataset="demo", store=demo_store, data=DatasetConfig(limit=8), truncation=0.1), LOCAL)
    with pytest.raises(StoreError, match="different"):
        run(SdfConfig(dataset="demo", store=demo_store, data=DatasetConfig(limit=5)), LOCAL)


def test_pending_objects_are_completed_to_identical_bytes(demo_store, tmp_path):
    """A store with some objects reset to pending (as after a crash) resumes to the same bytes."""
    import shutil

    copy = tmp_path / "copy.zarr"
    shutil.copytree(demo_store, copy)
    g = zarr.open_group(str(copy), mode="r+")
    g["status/sdf"][2:6] = 0
    g["sdf"][3] = np.zeros((64, 64, 64), np.float32)  # a half-written object is never trusted
    res = run(SdfConfig(dataset="demo", store=copy, data=DatasetConfig(limit=8)), LOCAL)
    assert res.ok == 4 and res.skipped == 4
    assert_same_store(copy, demo_store)


def _bad_folder(root: Path) -> dict[str, str]:
    """A folder data set with good meshes and every kind of bad one; returns id -> expected reason."""
    root.mkdir(parents=True, exist_ok=True)
    trimesh.creation.icosphere(2, radius=1.0).export(root / "good_sphere.obj")
    trimesh.creation.box(extents=[1, 2, 3]).export(root / "good_box.ply")
    (root / "empty.obj").write_bytes(b"")
    (root / "garbage.stl").write_bytes(os.urandom(300))
    (root / "text.obj").write_text("this is not a mesh\nat all\n")
    (root / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 2 3 4\nf 1 3 4\n")
    (root / "inf.obj").write_text("v 0 0 0\nv 1 0 0\nv inf 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 2 3 4\nf 1 3 4\n")
    (root / "nofaces.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (root / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    (root / "zeroarea.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 1 1\nf 1 2 3\nf 1 1 4\n")
    return {
        "empty": "empty file",
        "garbage": "",  # any one-line reason
        "text": "",
        "nan": "NaN or infinite",
        "inf": "NaN or infinite",
        "nofaces": "",
        "flat": "flat",
        "zeroarea": "degenerate",
    }


def test_bad_inputs_fail_only_their_object(tmp_path):
    root = tmp_path / "meshes"
    expected = _bad_folder(root)
    store = tmp_path / "bad.zarr"
    res = run(SdfConfig(dataset="folder", store=store, data=DatasetConfig(root=root)), LOCAL)
    assert res.exit_code == 1
    info = store_info(store)
    s = info["stages"]["sdf"]
    assert s["ok"] == 2 and s["failed"] == len(expected) and s["pending"] == 0
    reasons = {f["id"]: f["error"] for f in s["failures"]}
    assert set(reasons) == set(expected)
    for oid, frag in expected.items():
        assert reasons[oid] and "\n" not in reasons[oid]
        assert frag in reasons[oid], (oid, reasons[oid])
        assert "internal error" not in reasons[oid], (oid, reasons[oid])
    g = zarr.open_group(str(store), mode="r")
    ids = list(g["ids"][:])
    assert g["status/sdf"][ids.index("good_sphere")] == OK
    assert g["status/sdf"][ids.index("empty")] == FAILED
    sdf = g["sdf"][ids.index("good_box")]
    assert (sdf < 0).any() and (sdf > 0).any()


def test_two_million_faces_succeeds(tmp_path):
    """A 2M-face mesh is computed (not refused), with the same kernels."""
    root = tmp_path / "big"
    root.mkdir()
    t = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=1000, minor_sections=1000)
    assert len(t.faces) == 2_000_000
    t.export(root / "torus2m.ply")
    store = tmp_path / "big.zarr"
    res = run(SdfConfig(dataset="folder", store=store, data=DatasetConfig(root=root)), LOCAL)
    assert res.ok == 1, res.failures
    sdf = zarr.open_group(str(store), mode="r")["sdf"][0]
    # torus normalised: longest half-extent 1.4 -> 0.9; the tube centre line is inside
    tube = 1.0 * 0.9 / 1.4
    i = int(round((tube + 1) / (2 / 63)))
    assert sdf[i, 32, 32] < 0 and sdf[32, 32, 32] > 0


def test_max_faces_is_a_clear_failure(tmp_path):
    root = tmp_path / "m"
    root.mkdir()
    trimesh.creation.icosphere(3).export(root / "s.obj")
    res = run(SdfConfig(dataset="folder", store=tmp_path / "s.zarr", data=DatasetConfig(root=root), max_faces=100),
              LOCAL)
    assert res.failed == 1 and "max_faces" in res.failures[0]["error"]


def test_bad_arguments_stop_at_once(tmp_path):
    with pytest.raises(DatasetError, match="--root"):
        run(SdfConfig(dataset="folder", store=tmp_path / "x.zarr", data=DatasetConfig(root=tmp_path / "nope")), LOCAL)
    with pytest.raises(DatasetError, match="--root"):
        run(SdfConfig(dataset="abc", store=tmp_path / "x.zarr"), LOCAL)
    with pytest.raises(ConfigError, match="unknown data set"):
        run(SdfConfig(dataset="abcd", store=tmp_path / "x.zarr"), LOCAL)
    with pytest.raises(ConfigError, match="resolution"):
        run(SdfConfig(dataset="demo", store=tmp_path / "x.zarr", resolution=4), LOCAL)
    assert not (tmp_path / "x.zarr").exists()  # nothing was written


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_store_nonroot(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
    with pytest.raises(StoreError, match="not writable"):
        run(SdfConfig(dataset="demo", store=ro / "s.zarr", data=DatasetConfig(limit=1)), LOCAL)


def test_unwritable_store(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(StoreError, match="not a Zarr directory|not writable"):
        run(SdfConfig(dataset="demo", store=f, data=DatasetConfig(limit=1)), LOCAL)
    # a store below a regular file, or on a file system that refuses writes, cannot be created
    for bad in (f / "sub.zarr", Path("/proc/self/t2s.zarr")):
        with pytest.raises(StoreError, match="not writable"):
            run(SdfConfig(dataset="demo", store=bad, data=DatasetConfig(limit=1)), LOCAL)


runner = CliRunner()


def test_cli_sdf_info_show(tmp_path):
    root = tmp_path / "meshes"
    _bad_folder(root)
    store = tmp_path / "cli.zarr"
    r = runner.invoke(app, ["sdf", "--dataset", "folder", "--root", str(root), "--store", str(store), "--workers", "1"])
    assert r.exit_code == 1, r.output
    assert "failed objects" in r.output and "empty file" in r.output
    r = runner.invoke(app, ["info", str(store), "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["objects"] == 10
    s = data["stages"]["sdf"]
    assert (s["ok"], s["failed"], s["pending"]) == (2, 8, 0)
    assert {"id", "error"} <= set(s["failures"][0])
    r = runner.invoke(app, ["info", str(store)])
    assert r.exit_code == 0 and "empty file" in r.output
    png = tmp_path / "p" / "sphere.png"
    r = runner.invoke(app, ["show", str(store), "--id", "good_sphere", "--out", str(png)])
    assert r.exit_code == 0, r.output
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[0] > 500 and img.std() > 0.05
    r = runner.invoke(app, ["show", str(store), "--id", "empty", "--out", str(png)])
    assert r.exit_code == 2 and "empty file" in r.output
    r = runner.invoke(app, ["show", str(store), "--id", "nonexistent", "--out", str(png)])
    assert r.exit_code == 2 and "no object" in r.output


def test_cli_errors_are_clear(tmp_path):
    r = runner.invoke(app, ["sdf", "--dataset", "nope", "--store", str(tmp_path / "a.zarr")])
    assert r.exit_code == 2 and "unknown data set" in r.output and "demo" in r.output
    r = runner.invoke(app, ["sdf", "--dataset", "abc", "--root", str(tmp_path / "missing"), "--store", str(tmp_path / "a.zarr")])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = runner.invoke(app, ["info", str(tmp_path)])
    assert r.exit_code == 2 and "not a t2s store" in r.output


def test_sdfusion_normalisation(tmp_path):
    res = run(SdfConfig(dataset="demo", store=tmp_path / "s.zarr", data=DatasetConfig(limit=1), normalisation="sdfusion"),
              LOCAL)
    assert res.ok == 1
    g = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")
    from t2s_data.datasets.demo import procedural_mesh
    from t2s_data.normalize import area_weighted_samples

    v, f = procedural_mesh(str(g["ids"][0]).split("/", 1)[1])
    pts = area_weighted_samples(v, f, 16384, 0)
    c = (pts - g["norm_center"][0]) * g["norm_scale"][0]
    assert np.linalg.norm(c, axis=1).max() == pytest.approx(1 / 1.3)
    assert np.allclose(c.mean(0), 0, atol=1e-12)


def test_float16_option(tmp_path, demo_store):
    res = run(SdfConfig(dataset="demo", store=tmp_path / "h.zarr", data=DatasetConfig(limit=2), dtype="float16"), LOCAL)
    assert res.ok == 2
    h = zarr.open_group(str(tmp_path / "h.zarr"), mode="r")["sdf"][:2].astype(np.float32)
    f = zarr.open_group(str(demo_store), mode="r")["sdf"][:2]
    assert np.abs(h - f).max() < 2e-4  # float16 spacing at 0.2 is 1.2e-4


def test_data_stage_does_not_import_torch(tmp_path):
    """A data-only install stays light: the sdf stage, info and show never import torch."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from t2s_data.cli import app\n"
        "from typer.testing import CliRunner\n"
        "r = CliRunner()\n"
        f"s = {str(tmp_path / 't.zarr')!r}\n"
        "assert r.invoke(app, ['sdf', '--dataset', 'demo', '--limit', '1', '--store', s, '--workers', '1']).exit_code == 0\n"
        "assert r.invoke(app, ['info', s]).exit_code == 0\n"
        f"assert r.invoke(app, ['show', s, '--out', {str(tmp_path / 'p.png')!r}]).exit_code == 0\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]


def test_cli_on_abc_and_shapenet_layouts(tmp_path):
    """The stage on the ActiveVT ABC and ShapeNet v2 layouts, as a user runs it."""
    from test_datasets import MUG, _shapenet

    abc = tmp_path / "abc"
    (abc / "object_info").mkdir(parents=True)
    for oid, size in (("0001", 1.0), ("0002", 2.0), ("0003", 0.5)):
        trimesh.creation.box(extents=[size, 1.0, 0.7]).export(abc / "object_info" / f"{oid}.obj")
    (abc / "objects").mkdir()
    np.save(abc / "objects" / "data_split.npy",
            {"recon_train": ["0001"], "auto_train": [], "RL_train": [], "valid": ["0002"], "test": ["0003"]})
    store = tmp_path / "abc.zarr"
    r = runner.invoke(app, ["sdf", "--dataset", "abc", "--root", str(abc), "--store", str(store), "--workers", "1"])
    assert r.exit_code == 0, r.output
    g = zarr.open_group(str(store), mode="r")
    assert list(g["ids"][:]) == ["0001", "0002", "0003"]
    assert list(g["split"][:]) == ["recon_train", "valid", "test"]
    # box 2 x 1 x 0.7: the longest half-extent (x) maps to 0.9, so the box face sits at x = 0.9
    sdf = g["sdf"][1]
    h = 2 / 63
    x = -1 + np.arange(64) * h
    line = sdf[:, 32, 32]
    inside = x[line < 0]
    assert inside.min() == pytest.approx(-0.9, abs=h) and inside.max() == pytest.approx(0.9, abs=h)
    assert np.allclose(np.abs(line), np.minimum(np.abs(np.abs(x) - 0.9), 0.2), atol=1e-6)

    sn = _shapenet(tmp_path / "sn", 2, {"02876657": ["b1", "b2"], MUG: ["m1"], "03001627": ["c1"]})
    store = tmp_path / "sn.zarr"
    r = runner.invoke(app, ["sdf", "--dataset", "shapenet", "--root", str(sn), "--categories", "bottle,mug",
                            "--store", str(store), "--workers", "1"])
    assert r.exit_code == 0, r.output
    g = zarr.open_group(str(store), mode="r")
    assert list(g["ids"][:]) == ["02876657/b1", "02876657/b2", f"{MUG}/m1"]
    assert list(g["category"][:]) == ["bottle", "bottle", "mug"]


def test_unreachable_scheduler_is_a_clear_error(tmp_path):
    import socket

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = runner.invoke(app, ["sdf", "--dataset", "demo", "--limit", "1", "--store", str(tmp_path / "a.zarr"),
                            "--scheduler", f"tcp://127.0.0.1:{port}"])
    assert r.exit_code == 2 and "cannot reach the Dask scheduler" in r.output
