"""Issue 20, item 4: stores that other tools read (xarray, consolidated metadata, units) and sharding."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from t2s_data.datasets import DatasetConfig
from t2s_data.runner import ExecConfig
from t2s_data.stages.sdf import SdfConfig
from t2s_data.stages.sdf import run as run_sdf
from t2s_data.stages.touch import TouchConfig
from t2s_data.stages.touch import run as run_touch
from t2s_data.stages.view import ViewConfig
from t2s_data.stages.view import run as run_view

xr = pytest.importorskip("xarray")

LOCAL = ExecConfig(workers=1, progress=False)
N, R = 5, 16
SDF = dict(dataset="demo", data=DatasetConfig(limit=N), resolution=R)
POKE = dict(mode="poke", pokes=3)


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def _arrays(g, prefix: str = ""):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the lock folders are no Zarr nodes
        members = list(g.members())
    for name, node in members:
        if hasattr(node, "members"):
            yield from _arrays(node, f"{prefix}{name}/")
        else:
            yield f"{prefix}{name}", node


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """sdf + render-touch (poke) + render-view of N demo meshes, written by the stages as a user runs them."""
    path = tmp_path_factory.mktemp("interop") / "demo.zarr"
    assert run_sdf(SdfConfig(store=path, **SDF), LOCAL).ok == N
    assert run_touch(TouchConfig(store=path, **POKE), LOCAL).ok == N
    assert run_view(ViewConfig(store=path, size=16), LOCAL).ok == N
    return path


def test_xarray_selects_an_object_by_id(store):
    g = zarr.open_group(str(store), mode="r")
    ids = [str(x) for x in g["ids"][:]]
    ds = xr.open_zarr(store)
    assert list(ds["object"].values) == ids and set(ds.sizes) >= {"object", "x", "y", "z"}
    grid = np.asarray(g["sdf"].attrs["grid_origin"])[0] + np.arange(R) * g["sdf"].attrs["voxel_size"]
    np.testing.assert_allclose(ds["x"].values, np.linspace(-1, 1, R), atol=1e-12)
    for axis in "xyz":
        np.testing.assert_array_equal(ds[axis].values, grid)
    for i in (0, N - 1, 2):
        one = ds.sel(object=ids[i])
        sdf = one["sdf"].values
        assert sdf.shape == (R, R, R) and sdf.min() < 0 < sdf.max()  # a real T-SDF, both signs
        np.testing.assert_array_equal(sdf, g["sdf"][i])
        np.testing.assert_array_equal(one["norm_center"].values, g["norm_center"][i])
        assert float(one["norm_scale"]) == float(g["norm_scale"][i])
        # a voxel picked by coordinate: the same value as by index (sdf[i, j, k] sits at grid[i], grid[j], grid[k])
        v = float(one["sdf"].sel(x=grid[3], y=grid[7], z=grid[12]))
        assert v == float(g["sdf"][i][3, 7, 12])
    # the nested groups open as datasets of their own, with the object coordinate
    touch = xr.open_zarr(store, group="touch/poke").sel(object=ids[1])
    np.testing.assert_array_equal(touch["depth"].values, g["touch/poke/depth"][1])
    np.testing.assert_array_equal(touch["sensor_pos"].values, g["touch/poke/sensor_pos"][1])
    assert int((g["touch/poke/status"][:] == 2).sum()) > 0  # real touches
    view = xr.open_zarr(store, group="view")
    assert "rgb" in view.data_vars  # before: a dimension named rgb made the array a coordinate (empty dataset)
    np.testing.assert_array_equal(view.sel(object=ids[3])["rgb"].values, g["view/rgb"][3])
    st = xr.open_zarr(store, group="status")
    assert list(st["sdf"].values) == [1] * N


def test_every_array_has_units_and_no_dimension_is_named_like_another_array(store):
    g = zarr.open_group(str(store), mode="r")
    arrays = dict(_arrays(g))
    assert len(arrays) > 30
    missing = [p for p, a in arrays.items() if "units" not in a.attrs]
    assert missing == []
    assert arrays["sdf"].attrs["units"] == "canonical" and arrays["touch/poke/travel"].attrs["units"] == "sim metres"
    by_group: dict[str, dict[str, tuple]] = {}
    for path, a in arrays.items():
        group, _, name = path.rpartition("/")
        assert a.metadata.dimension_names is not None and len(a.metadata.dimension_names) == a.ndim, path
        by_group.setdefault(group, {})[name] = (tuple(a.metadata.dimension_names), a.shape)
    for group, members in by_group.items():
        sizes: dict[str, int] = {}
        for name, (dims, shape) in members.items():
            for d, n in zip(dims, shape):
                assert sizes.setdefault(d, n) == n, (group, name, d)  # one size per dimension name
        for name, (dims, _) in members.items():  # a dimension named like an array must be that array's own
            assert all(d not in members or members[d][0] == (d,) for d in dims), (group, name, dims)


def test_metadata_is_consolidated_and_t2s_reads_the_nodes(store, tmp_path):
    root = json.loads((store / "zarr.json").read_text())
    listed = set(root["consolidated_metadata"]["metadata"])
    g = zarr.open_group(str(store), mode="r")
    assert {p for p, _ in _arrays(g)} <= listed and "touch/poke" in listed
    # a stage run leaves it current: the consolidated attributes are the node's
    assert root["consolidated_metadata"]["metadata"]["sdf"]["attributes"] == dict(g["sdf"].attrs)
    # t2s itself ignores a stale consolidated copy (an interrupted stage): it reads each node's zarr.json
    copy = tmp_path / "c.zarr"
    shutil.copytree(store, copy)
    meta = json.loads((copy / "zarr.json").read_text())
    del meta["consolidated_metadata"]["metadata"]["status/touch-poke"]
    (copy / "zarr.json").write_text(json.dumps(meta))
    from t2s_data.store import store_info

    assert store_info(copy)["stages"]["touch-poke"]["ok"] == N
    assert run_touch(TouchConfig(store=copy, **POKE), LOCAL).skipped == N
    assert "status/touch-poke" in json.loads((copy / "zarr.json").read_text())["consolidated_metadata"]["metadata"]
    # a user deletes the touches through a consolidated group: zarr leaves an (empty) consolidated copy in
    # touch/zarr.json, which would hide every array written there later; the stage's rerun drops it
    h = zarr.open_group(str(copy), mode="r+")
    del h["touch"]["poke"]
    del h["status/touch-poke"], h["errors/touch-poke"], h["inputs/touch-poke"]
    h.attrs["stages"] = {k: v for k, v in h.attrs["stages"].items() if k != "touch-poke"}
    assert "consolidated_metadata" in json.loads((copy / "touch" / "zarr.json").read_text())
    assert run_touch(TouchConfig(store=copy, **POKE), LOCAL).ok == N
    assert "consolidated_metadata" not in json.loads((copy / "touch" / "zarr.json").read_text())
    again = zarr.open_group(str(copy), mode="r")
    np.testing.assert_array_equal(again["touch/poke/depth"][:], g["touch/poke/depth"][:])
    assert sorted(again["touch/poke"].keys()) == sorted(g["touch/poke"].keys())
    np.testing.assert_array_equal(xr.open_zarr(copy, group="touch/poke")["object"].values, g["ids"][:])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.zarr"
    assert run_sdf(SdfConfig(store=path, **SDF), LOCAL).ok == N
    return path


def _same_sdf_arrays(a: Path, b: Path) -> None:
    x, y = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    for name in ("sdf", "norm_center", "norm_scale", "sim_center", "sim_scale", "mesh_faces", "source_sha256",
                 "status/sdf", "errors/sdf", "ids", "x", "object"):
        np.testing.assert_array_equal(x[name][:], y[name][:], err_msg=name)


def test_two_dask_workers_write_one_shard_and_resume_to_the_same_arrays(reference, tmp_path):
    """Every object of an array shares one shard: the two workers' writes would race without the shard lock."""
    from dask.distributed import LocalCluster

    out = tmp_path / "dask.zarr"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as cluster:
        ex = ExecConfig(scheduler=cluster.scheduler_address, progress=False)
        res = run_sdf(SdfConfig(store=out, **SDF), ex)
        assert (res.ok, res.failed) == (N, 0)
        _same_sdf_arrays(out, reference)
        g = zarr.open_group(str(out), mode="r")
        assert g["sdf"].shards == (1024, R, R, R) and g["status/sdf"].shards == (1024,)  # 16 KiB per T-SDF at 16³
        # sharded: one file per array, not one per object (sdf/: zarr.json + one shard)
        assert [f for f in _files(out) if f.startswith("sdf/")] == ["sdf/c/0/0/0/0", "sdf/zarr.json"]
        data = [f for f in _files(out) if "/c/" in f or f.startswith("c/")]
        assert len(data) == len({f.split("/c/")[0] for f in data})  # one data file per array
        # resume: three objects back to pending (one half-written), rerun on the two workers
        h = zarr.open_group(str(out), mode="r+")
        h["status/sdf"][1:4] = 0
        h["sdf"][2] = np.zeros((R, R, R), np.float32)
        res = run_sdf(SdfConfig(store=out, **SDF), ex)
        assert (res.ok, res.skipped) == (3, N - 3)
        _same_sdf_arrays(out, reference)


def _write_half(args) -> None:
    path, parity, n = args
    from t2s_data.layout import put
    from t2s_data.store import open_group

    g = open_group(Path(path), "r+")
    for i in range(parity, n, 2):
        put(g, "a", i, np.full((64, 64), i + 1, np.float32))


def test_shard_lock_keeps_every_concurrent_write(tmp_path):
    """Two processes write the even and the odd objects of one shard at once: none is lost (written with
    ``g["a"][i] = …`` instead of ``put``, 40 of these 200 writes were lost in a trial)."""
    import multiprocessing as mp

    from t2s_data.layout import create_object_array, new_layout
    from t2s_data.store import open_group

    path = tmp_path / "s.zarr"
    g = open_group(path, "w")
    g.attrs["layout"] = new_layout(path)
    n = 200
    a = create_object_array(g, "a", (n, 64, 64), "float32", fill_value=0, dimension_names=["object", "u", "v"])
    assert a.shards == (1024, 64, 64)  # 16 KiB per object: the 1,024-object cap
    with mp.get_context("spawn").Pool(2) as pool:
        pool.map(_write_half, [(str(path), 0, n), (str(path), 1, n)])
    got = zarr.open_group(str(path), mode="r")["a"][:]
    assert [int(got[i, 0, 0]) for i in range(n)] == list(range(1, n + 1))
    assert _files(path) == sorted(["zarr.json", "a/zarr.json", "a/c/0/0/0"]
                                  + [f".t2s-shard-locks/{f}" for f in os.listdir(path / ".t2s-shard-locks")])


def test_batched_writes_equal_one_by_one_and_leave_the_others_missing(tmp_path):
    """put_objects (one read-modify-write per shard) writes the same values as put, object by object,
    for runs and scattered indices, numbers and strings, across two shards; objects it was not given
    stay missing (``present``), and a shard with a damaged index is rewritten."""
    from t2s_data.layout import create_object_array, new_layout, present, put, put_objects, shard_key
    from t2s_data.store import open_group

    def make(path):
        g = open_group(path, "w")
        g.attrs["layout"] = new_layout(path)
        create_object_array(g, "a", (N, 64, 64, 64), "float32", fill_value=0, dimension_names=["object", "x", "y", "z"])
        create_object_array(g, "s", (N,), str, fill_value="", dimension_names=["object"])
        create_object_array(g, "status/x", (N,), "uint8", fill_value=0, dimension_names=["object"])
        return g

    N = 140
    rng = np.random.default_rng(0)
    idx = [0, 1, 2, 5, 9, 126, 127, 129, 139]  # a run, scattered ones, and two shards (128 objects each)
    rows = {i: {"a": rng.random((64, 64, 64)).astype(np.float32), "s": f"object {i}", "status/x": 1} for i in idx}
    rows[7] = {"s": "failed: no faces", "status/x": 2}  # a row naming fewer arrays, status still last
    one, many = make(tmp_path / "one.zarr"), make(tmp_path / "many.zarr")
    assert one["a"].shards[0] == 128
    for i, r in rows.items():
        for k, v in r.items():
            put(one, k, i, v)
    put_objects(many, rows)
    for k in ("a", "s", "status/x"):
        assert np.array_equal(np.asarray(one[k][:]), np.asarray(many[k][:])), k
    assert many["s"][129] == "object 129" and many["status/x"][7] == 2
    got = present(many["a"], range(N))
    assert [i for i, why in got.items() if why is None] == idx
    assert got[7] == "chunk missing"
    # a damaged shard index: the batch replaces the shard instead of reading it
    key = shard_key(many["a"], 129)
    f = tmp_path / "many.zarr" / key
    raw = bytearray(f.read_bytes())
    raw[-3] ^= 0xFF
    f.write_bytes(bytes(raw))
    assert present(many["a"], [129])[129].startswith("unreadable")
    put_objects(many, {134: {"a": np.ones((64, 64, 64), np.float32)}, 136: {"a": np.zeros((64, 64, 64), np.float32)}})
    got = present(many["a"], range(128, N))
    assert [i for i, why in got.items() if why is None] == [134, 136]
    assert float(many["a"][134].mean()) == 1.0 and present(many["a"], [5])[5] is None


def test_store_of_older_t2s_opens_resumes_and_gets_coordinates(tmp_path, monkeypatch):
    """A store written before sharding (one file per chunk, nothing consolidated) resumes as it is."""
    path = tmp_path / "old.zarr"
    with monkeypatch.context() as m:
        m.setattr("t2s_data.layout.new_layout", lambda location: None)  # as older t2s created stores
        assert run_sdf(SdfConfig(store=path, **SDF), LOCAL).ok == N
    g = zarr.open_group(str(path), mode="r+", use_consolidated=False)
    for name in ("object", "x", "y", "z"):  # what older t2s did not write
        del g[name]
    g.attrs["t2s_schema_version"] = 1  # the root zarr.json without consolidated metadata
    assert "consolidated_metadata" not in json.loads((path / "zarr.json").read_text())
    assert len([f for f in _files(path) if f.startswith("sdf/c/")]) == N  # one file per object
    g["status/sdf"][0] = 0
    assert run_sdf(SdfConfig(store=path, **SDF), LOCAL).ok == 1
    assert run_touch(TouchConfig(store=path, **POKE), LOCAL).ok == N
    g = zarr.open_group(str(path), mode="r")
    assert g["sdf"].shards is None and g["touch/poke/depth"].shards is None  # its new arrays stay unsharded
    assert len([f for f in _files(path) if f.startswith("touch/poke/depth/c/")]) == N
    ids = [str(x) for x in g["ids"][:]]
    ds = xr.open_zarr(path)  # consolidated again, with the coordinates added
    np.testing.assert_array_equal(ds.sel(object=ids[0])["sdf"].values, g["sdf"][0])
    np.testing.assert_array_equal(xr.open_zarr(path, group="touch/poke").sel(object=ids[4])["points"].values,
                                  g["touch/poke/points"][4])
