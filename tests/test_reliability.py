"""Issue 19: staleness, checksums and verify, locking, large meshes, odd file names, CLI edge cases."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr

from t2s_data.datasets import DatasetConfig
from t2s_data.runner import ExecConfig
from t2s_data.stages.sdf import SdfConfig
from t2s_data.stages.sdf import run as run_sdf
from t2s_data.stages.touch import TOUCH, TouchConfig
from t2s_data.stages.touch import run as run_touch
from t2s_data.stages.view import ViewConfig
from t2s_data.stages.view import run as run_view
from t2s_data.store import open_store, store_info

LOCAL = ExecConfig(workers=1, progress=False)
FORCE = ExecConfig(workers=1, progress=False, force=True)
POKE = dict(mode="poke", pokes=3)


def _cli(*args, env_extra=None):
    from typer.testing import CliRunner

    from t2s_data.cli import app

    return CliRunner().invoke(app, [str(a) for a in args], env={"COLUMNS": "200"})  # error panels unwrapped


# --- item 2: upstream changes make downstream stale ------------------------------------------------

def test_sdf_force_with_new_normalisation_makes_touch_and_view_stale(tmp_path: Path):
    store = tmp_path / "s.zarr"
    data = DatasetConfig(limit=2)
    assert run_sdf(SdfConfig(dataset="demo", store=store, data=data, resolution=16), LOCAL).ok == 2
    assert run_touch(TouchConfig(store=store, **POKE), LOCAL).ok == 2
    assert run_view(ViewConfig(store=store, size=16), LOCAL).ok == 2
    again = run_touch(TouchConfig(store=store, **POKE), LOCAL)
    assert (again.ok, again.skipped) == (0, 2)  # nothing changed: nothing redone
    old_pts = open_store(store)["touch/poke/points"][:]

    assert run_sdf(SdfConfig(dataset="demo", store=store, data=data, resolution=16, normalisation="sdfusion"),
                   FORCE).ok == 2
    info = store_info(store)["stages"]
    assert info["touch-poke"]["stale"] == 2 and info["touch-poke"]["ok"] == 0
    assert info["view"]["stale"] == 2 and info["view"]["stale_ids"] == [str(i) for i in open_store(store)["ids"][:]]
    out = _cli("info", store)
    assert "stale" in out.output and out.exit_code == 0

    res = run_touch(TouchConfig(store=store, **POKE), LOCAL)
    assert (res.ok, res.skipped, res.failed) == (2, 0, 0)  # recomputed, not skipped
    assert store_info(store)["stages"]["touch-poke"]["stale"] == 0
    assert store_info(store)["stages"]["view"]["stale"] == 2  # not rerun yet
    assert run_view(ViewConfig(store=store, size=16), LOCAL).ok == 2

    # the recomputed touches equal those of a fresh store with the new normalisation
    fresh = tmp_path / "fresh.zarr"
    run_sdf(SdfConfig(dataset="demo", store=fresh, data=data, resolution=16, normalisation="sdfusion"), LOCAL)
    run_touch(TouchConfig(store=fresh, **POKE), LOCAL)
    new_pts, ref_pts = open_store(store)["touch/poke/points"][:], open_store(fresh)["touch/poke/points"][:]
    np.testing.assert_array_equal(new_pts, ref_pts)
    st = open_store(store)["touch/poke/status"][:]
    assert (st == TOUCH).any() and not np.allclose(old_pts[st == TOUCH], new_pts[st == TOUCH])

    # a resolution change alone makes them stale too (another T-SDF), and the pipeline status says pending
    run_sdf(SdfConfig(dataset="demo", store=store, data=data, resolution=20, normalisation="sdfusion"), FORCE)
    from t2s_data.pipeline.vocabulary import data_stage_state

    st = data_stage_state(store, "touch-poke", None)
    assert st.state != "done" and st.pending == 2


# --- item 5: checksums, missing chunks, verify ------------------------------------------------------

def _chunk(store: Path, array: str, i: int) -> Path:
    """The file holding object i of an array: its chunk, or in a sharded store the shard of its chunk."""
    from t2s_data.layout import object_key

    return store / object_key(zarr.open_group(str(store), mode="r")[array], i)


@pytest.fixture(scope="module")
def small_store(tmp_path_factory):
    store = tmp_path_factory.mktemp("rel") / "s.zarr"
    assert run_sdf(SdfConfig(dataset="demo", store=store, data=DatasetConfig(limit=3), resolution=16), LOCAL).ok == 3
    assert run_touch(TouchConfig(store=store, **POKE), LOCAL).ok == 3
    return store


def legacy_layout(monkeypatch) -> None:
    """Stores created from here on are laid out as by t2s before sharding: one file per chunk, no layout attr."""
    monkeypatch.setattr("t2s_data.layout.new_layout", lambda location: None)


@pytest.fixture(scope="module")
def legacy_store(tmp_path_factory):
    """small_store as older t2s wrote it: unsharded, no consolidated metadata."""
    store = tmp_path_factory.mktemp("rel") / "legacy.zarr"
    with pytest.MonkeyPatch.context() as mp:
        legacy_layout(mp)
        assert run_sdf(SdfConfig(dataset="demo", store=store, data=DatasetConfig(limit=3), resolution=16), LOCAL).ok == 3
    assert run_touch(TouchConfig(store=store, **POKE), LOCAL).ok == 3
    g = zarr.open_group(str(store), mode="r+", use_consolidated=False)
    g.attrs["t2s_schema_version"] = 1  # rewrites the root zarr.json without its consolidated metadata
    assert "layout" not in g.attrs and "consolidated_metadata" not in json.loads((store / "zarr.json").read_text())
    assert g["sdf"].shards is None and g["touch/poke/depth"].shards is None  # new arrays of an old store: unsharded
    return store


def test_data_arrays_are_checksummed(small_store: Path):
    g = zarr.open_group(str(small_store), mode="r")
    for name in ("sdf", "norm_scale", "source_sha256", "status/sdf", "errors/sdf", "touch/poke/points",
                 "touch/poke/depth", "inputs/touch-poke", "ids"):
        assert "crc32c" in json.dumps(g[name].metadata.to_dict()["codecs"]), name


def test_deleted_truncated_and_flipped_chunks_are_found_and_recomputed(legacy_store: Path, tmp_path: Path):
    """One file per chunk (a store of older t2s): each damaged file is one object's."""
    small_store = legacy_store
    store = tmp_path / "d.zarr"
    shutil.copytree(small_store, store)
    ref = open_store(small_store)
    _chunk(store, "sdf", 0).unlink()  # deleted
    p = _chunk(store, "sdf", 1)
    p.write_bytes(p.read_bytes()[:20])  # truncated
    q = _chunk(store, "touch/poke/points", 2)
    b = bytearray(q.read_bytes())
    b[len(b) // 2] ^= 0x40
    q.write_bytes(bytes(b))  # one bit flipped

    info = store_info(store)["stages"]
    assert info["sdf"]["damaged"] == 1 and info["sdf"]["ok"] == 2  # the missing chunk, found by listing
    out = _cli("info", store)
    assert out.exit_code == 1 and "damaged" in out.output and "t2s-data verify" in out.output
    out = _cli("show", store, "--id", str(ref["ids"][0]), "--out", tmp_path / "x.png")
    assert out.exit_code == 2 and "chunk is missing" in out.output and "Traceback" not in out.output

    out = _cli("verify", store, "--check-only", "--json")
    rep = json.loads(out.stdout if hasattr(out, "stdout") else out.output)
    assert out.exit_code == 1 and rep["marked"] == 0
    assert sorted(d["index"] for d in rep["damaged"]["sdf"]) == [0, 1]
    assert [d["index"] for d in rep["damaged"]["touch-poke"]] == [2]
    assert "checksum" in rep["damaged"]["touch-poke"][0]["reason"]
    out = _cli("verify", store)
    assert out.exit_code == 1 and "3 objects marked failed" in out.output
    st = store_info(store)["stages"]
    assert st["sdf"]["failed"] == 2 and all(f["error"].startswith("damaged: sdf") for f in st["sdf"]["failures"])

    res = run_sdf(SdfConfig(dataset="demo", store=store, data=DatasetConfig(limit=3), resolution=16), LOCAL)
    assert (res.ok, res.failed, res.skipped) == (2, 0, 1)
    res = run_touch(TouchConfig(store=store, **POKE), LOCAL)
    assert (res.ok, res.failed) == (1, 0)  # object 2's damaged touch; objects 0 and 1 have the same T-SDF again
    assert _cli("verify", store).exit_code == 0
    g = open_store(store)
    for name in ("sdf", "touch/poke/points", "touch/poke/depth"):
        np.testing.assert_array_equal(g[name][:], ref[name][:], err_msg=name)


def test_damaged_shards_are_found_and_recomputed(small_store: Path, tmp_path: Path):
    """A sharded store: a lost or truncated shard damages every object in it, a flipped bit one object."""
    from t2s_data.layout import object_key

    store = tmp_path / "d.zarr"
    shutil.copytree(small_store, store)
    ref = open_store(small_store)
    assert ref["sdf"].shards[0] >= 3 and _chunk(store, "sdf", 0) == _chunk(store, "sdf", 2)  # one shard, 3 objects
    _chunk(store, "sdf", 0).unlink()  # the shard of all three T-SDFs
    p = _chunk(store, "touch/poke/depth", 0)
    p.write_bytes(p.read_bytes()[:-30])  # truncated: its index (at the end) is lost
    q = _chunk(store, "touch/poke/points", 2)
    raw = bytearray(q.read_bytes())
    s = ref["touch/poke/points"].shards[0]
    index = np.frombuffer(bytes(raw[-(16 * s + 4):-4]), "<u8").reshape(s, 2)
    raw[int(index[2, 0] + index[2, 1] // 2)] ^= 0x40  # one bit in the middle of object 2's chunk
    q.write_bytes(bytes(raw))
    assert object_key(ref["touch/poke/points"], 2).endswith("/c/0/0/0/0/0")

    info = store_info(store)["stages"]
    assert info["sdf"]["damaged"] == 3 and info["sdf"]["ok"] == 0  # the missing shard, found by listing
    assert info["touch-poke"]["damaged"] == 3  # the truncated shard: its index does not decode
    assert all("shard index" in d["reason"] for d in info["touch-poke"]["damaged_objects"])
    out = _cli("verify", store, "--check-only", "--json")
    rep = json.loads(out.stdout if hasattr(out, "stdout") else out.output)
    assert out.exit_code == 1 and rep["marked"] == 0
    points = [d for d in rep["damaged"]["touch-poke"] if d["array"] == "touch/poke/points"]
    assert [d["index"] for d in points] == [2] and "checksum" in points[0]["reason"]
    assert sorted({d["index"] for d in rep["damaged"]["sdf"]}) == [0, 1, 2]
    out = _cli("verify", store)
    assert out.exit_code == 1 and "6 objects marked failed" in out.output
    assert (run_sdf(SdfConfig(dataset="demo", store=store, data=DatasetConfig(limit=3), resolution=16), LOCAL).ok,
            run_touch(TouchConfig(store=store, **POKE), LOCAL).ok) == (3, 3)
    assert _cli("verify", store).exit_code == 0
    g = open_store(store)
    for name in ("sdf", "norm_scale", "touch/poke/points", "touch/poke/depth", "touch/poke/sensor_pos"):
        np.testing.assert_array_equal(g[name][:], ref[name][:], err_msg=name)


def test_corrupt_metadata_is_a_clear_error_and_verify_repairs_it(small_store: Path, tmp_path: Path):
    store = tmp_path / "m.zarr"
    shutil.copytree(small_store, store)
    (store / "touch" / "poke" / "depth" / "zarr.json").write_text("{not json")
    for args in (("info", store), ("render-touch", "--store", store, "--mode", "poke", "--pokes", 3)):
        out = _cli(*args)
        assert out.exit_code == 2 and "damaged" in out.output and "verify" in out.output, out.output
    out = _cli("verify", store)
    assert out.exit_code == 1 and "removed" in out.output
    res = run_touch(TouchConfig(store=store, **POKE), LOCAL)
    assert (res.ok, res.failed) == (3, 0)
    np.testing.assert_array_equal(open_store(store)["touch/poke/depth"][:], open_store(small_store)["touch/poke/depth"][:])
    (store / "zarr.json").write_text("garbage")
    out = _cli("info", store)
    assert out.exit_code == 2 and "cannot open store" in out.output


# --- item 6: a second run with another config is refused ---------------------------------------------

def test_concurrent_run_with_another_config_is_refused(small_store: Path, tmp_path: Path):
    import subprocess
    import sys

    from t2s_data.errors import StoreError
    from t2s_data.locking import LOCK_DIR, config_identity, stage_lock

    store = tmp_path / "l.zarr"
    shutil.copytree(small_store, store)
    running = TouchConfig(store=store, **POKE)
    with stage_lock(store, "touch-poke", config_identity(running), False):  # a run in progress
        with pytest.raises(StoreError, match=r"in use by `touch-poke`.*another config .*patch_points"):
            run_touch(TouchConfig(store=store, mode="poke", pokes=3, patch_points=64), LOCAL)
        with pytest.raises(StoreError, match="--force resets"):
            run_touch(TouchConfig(store=store, **POKE), FORCE)
        with pytest.raises(StoreError, match="sdf --force"):
            run_sdf(SdfConfig(dataset="demo", store=store, data=DatasetConfig(limit=3), resolution=16), FORCE)
        res = run_touch(TouchConfig(store=store, **POKE), LOCAL)  # the same config may share the store
        assert (res.ok, res.skipped) == (0, 3)
        assert run_view(ViewConfig(store=store, size=16), LOCAL).ok == 3  # another stage is fine
        out = _cli("render-touch", "--store", store, "--mode", "poke", "--pokes", 4)
        assert out.exit_code == 2 and "in use by" in out.output and "Traceback" not in out.output
    assert not list((store / LOCK_DIR).iterdir())  # every record released
    # a record of a process that is gone is stale: removed, the run goes ahead
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    rec = {"stage": "touch-poke", "config": {"x": 1}, "force": False, "host": __import__("socket").gethostname(),
           "pid": dead.pid, "started": 0}
    (store / LOCK_DIR / f"touch-poke@x-{dead.pid}.json").write_text(json.dumps(rec))
    res = run_touch(TouchConfig(store=store, mode="poke", pokes=4), FORCE)
    assert res.ok == 3 and not list((store / LOCK_DIR).iterdir())
    assert store_info(store)["stages"]["sdf"]["damaged"] == 0  # the lock folder is no part of the data


# --- items 4, 8, 9: odd file names, square brackets, small CLI faults --------------------------------

def test_non_utf8_and_bracketed_file_names(tmp_path: Path):
    root = tmp_path / "m"
    root.mkdir()
    trimesh.creation.box().export(root / "ok.obj")
    trimesh.creation.icosphere(subdivisions=1).export(os.fsdecode(bytes(root) + b"/bad\xff\xfe.obj"))
    trimesh.creation.box(extents=(1, 2, 1)).export(root / "box[v2].obj")
    (root / "x[red]y.obj").write_text("not [bold]a mesh[/bold]\n")
    store = tmp_path / "s.zarr"
    out = _cli("sdf", "--dataset", "folder", "--root", root, "--store", store, "--resolution", 16, "-j", 1)
    assert out.exit_code == 1 and "Traceback" not in out.output
    g = open_store(store)
    ids = [str(x) for x in g["ids"][:]]
    assert ids == ["bad\\xff\\xfe", "box[v2]", "ok", "x[red]y"]
    assert g["status/sdf"][:].tolist() == [1, 1, 1, 2]  # the non-UTF-8 name is read, under a safe id
    assert "│ x[red]y │" in out.output  # the failed id in the summary, not eaten as markup
    res = run_touch(TouchConfig(store=store, **POKE), LOCAL)
    assert (res.ok, res.failed, res.skipped) == (3, 1, 0)  # the object without a T-SDF: failed, not skipped too
    info = _cli("info", store)
    assert "sdf x[red]y: mesh has no faces" in info.output
    res = run_touch(TouchConfig(store=store, **POKE), LOCAL)
    assert (res.ok, res.failed, res.skipped) == (0, 1, 3)
    png = tmp_path / "p.png"
    assert _cli("show", store, "--id", "bad\\xff\\xfe", "--out", png).exit_code == 0 and png.stat().st_size > 1000


def test_error_text_with_brackets_is_not_eaten(tmp_path: Path):
    out = _cli("info", tmp_path / "no[such]store")
    assert out.exit_code == 2 and "no[such]store" in out.output


def test_symlinks_followed_loops_and_broken_links_reported(tmp_path: Path, caplog=None):
    from t2s_data.datasets import get_reader

    root = tmp_path / "m"
    (root / "a").mkdir(parents=True)
    other = tmp_path / "elsewhere"
    other.mkdir()
    trimesh.creation.box().export(root / "a" / "x.obj")
    trimesh.creation.box().export(other / "y.obj")
    (root / "linked").symlink_to(other, target_is_directory=True)  # a linked folder: followed
    (root / "a" / "loop").symlink_to(root, target_is_directory=True)  # a loop: skipped, said
    (root / "dead.obj").symlink_to(tmp_path / "gone.obj")  # broken: skipped, said
    (root / "z.obj").symlink_to(other / "y.obj")  # a linked file: followed
    import logging

    seen = []
    handler = logging.Handler()
    handler.emit = lambda r: seen.append(r.getMessage())
    logging.getLogger("t2s_data.datasets.folder").addHandler(handler)
    try:
        recs = get_reader("folder").list(DatasetConfig(root=root))
    finally:
        logging.getLogger("t2s_data.datasets.folder").removeHandler(handler)
    assert [r.id for r in recs] == ["a/x", "linked/y", "z"]
    assert any("a/loop" in m and "loop" in m for m in seen) and any("dead.obj" in m and "broken" in m for m in seen)


def test_bad_cli_values_are_refused(small_store: Path, tmp_path: Path):
    for w in ("0", "-3"):
        out = _cli("render-view", "--store", small_store, "--workers", w)
        assert out.exit_code == 2 and "--workers must be at least 1" in out.output, out.output
    out = _cli("show", small_store, "--out", tmp_path)
    assert out.exit_code == 2 and "is a folder" in out.output
    out = _cli("show", small_store, "--out", tmp_path / "nope" / "x.png")  # a missing folder is created
    assert out.exit_code == 0 and (tmp_path / "nope" / "x.png").is_file(), out.output
    out = _cli("show", small_store, "--touch", "--mode", "foo", "--out", tmp_path / "x.png")
    assert out.exit_code == 2 and "'foo' is not one of 'grasp', 'poke'" in out.output, out.output
    assert "render-touch" not in out.output
