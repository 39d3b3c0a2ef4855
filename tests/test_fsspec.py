"""Stores at fsspec URLs: file:// gives the bytes of a plain path, memory:// runs in-process, resume,
and the refusal of worker processes for an in-memory store. Real stores, no mocks."""

from __future__ import annotations

import uuid
from pathlib import Path

import fsspec
import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from t2s_data.cli import app
from t2s_data.datasets import DatasetConfig
from t2s_data.errors import ConfigError, StoreError
from t2s_data.runner import ExecConfig
from t2s_data.stages.sdf import SdfConfig
from t2s_data.stages.sdf import run as run_sdf
from t2s_data.stages.touch import TouchConfig
from t2s_data.stages.touch import run as run_touch
from t2s_data.store import open_group, open_store, store_info
from test_sdf_stage import arrays_of

N = 3
LOCAL = ExecConfig(workers=1, progress=False)
TOUCH = ("status", "sensor_pos", "sensor_rot", "depth", "points", "points_count", "hand_pos", "hand_rot",
         "joint_angles")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """sdf + render-touch (grasp) of N demo objects in a plain-path store: the reference."""
    path = tmp_path_factory.mktemp("plain") / "demo.zarr"
    assert run_sdf(SdfConfig(dataset="demo", store=path, data=DatasetConfig(limit=N)), LOCAL).ok == N
    assert run_touch(TouchConfig(store=path, mode="grasp"), LOCAL).ok == N
    return path


@pytest.fixture
def memory_url():
    url = f"memory://t2s-test-{uuid.uuid4().hex[:8]}/demo.zarr"
    yield url
    fs = fsspec.filesystem("memory")
    root = url.split("://", 1)[1].split("/", 1)[0]
    if fs.exists(f"/{root}"):
        fs.rm(f"/{root}", recursive=True)


def test_file_url_store_is_byte_identical_to_a_plain_path(plain, tmp_path):
    folder = tmp_path / "nested" / "demo.zarr"  # parents do not exist yet: created through fsspec
    url = f"file://{folder}"
    res = run_sdf(SdfConfig(dataset="demo", store=url, data=DatasetConfig(limit=N)), LOCAL)
    assert (res.ok, res.failed, res.store) == (N, 0, url)
    assert run_touch(TouchConfig(store=url, mode="grasp"), LOCAL).ok == N
    # every file of the two stores (chunks and metadata) has the same bytes, and nothing else is there
    a, b = _files(plain), _files(folder)
    assert sorted(a) == sorted(b) and len(a) > 50
    assert [k for k in a if a[k] != b[k]] == []
    x, y = arrays_of(plain), arrays_of(url.replace("file://", ""))
    for k in x:
        assert np.array_equal(x[k], y[k]), k
    g, h = open_group(url, "r"), zarr.open_group(str(plain), mode="r")
    for k in TOUCH:
        assert np.array_equal(g[f"touch/grasp/{k}"][:], h[f"touch/grasp/{k}"][:]), k
    assert int((g["touch/grasp/status"][:] == 2).sum()) > 100  # real touches, not an empty array
    assert store_info(url)["stages"]["touch-grasp"] == {"ok": N, "failed": 0, "pending": 0, "failures": [],
                                                        "stale": 0, "stale_ids": [], "damaged": 0,
                                                        "damaged_objects": []}


def test_file_url_store_on_two_dask_workers(plain, tmp_path):
    url = f"file://{tmp_path}/w2.zarr"  # workers open the URL themselves (a LocalCluster of 2 processes)
    res = run_sdf(SdfConfig(dataset="demo", store=url, data=DatasetConfig(limit=N)), ExecConfig(workers=2, progress=False))
    assert (res.ok, res.failed) == (N, 0)
    x, y = arrays_of(plain), arrays_of(tmp_path / "w2.zarr")
    for k in x:
        assert np.array_equal(x[k], y[k]), k


def test_memory_store_runs_sdf_and_info_in_process(plain, memory_url):
    # the default ExecConfig (workers=None: all cores) runs a memory:// store in-process
    res = run_sdf(SdfConfig(dataset="demo", store=memory_url, data=DatasetConfig(limit=N)), ExecConfig(progress=False))
    assert (res.ok, res.failed) == (N, 0)
    g, ref = open_store(memory_url), zarr.open_group(str(plain), mode="r")
    for k in ("sdf", "norm_center", "norm_scale", "sim_center", "sim_scale", "status/sdf", "source_sha256"):
        assert np.array_equal(g[k][:], ref[k][:]), k
    r = CliRunner().invoke(app, ["info", memory_url, "--json"])  # same process: the store is visible
    assert r.exit_code == 0, r.output
    assert '"ok": 3' in r.output and '"pending": 0' in r.output
    assert not fsspec.filesystem("file").exists(memory_url.split("://")[1])  # nothing written to disk


def test_resume_on_a_url_store(plain, tmp_path):
    url = f"file://{tmp_path}/resume.zarr"
    cfg = SdfConfig(dataset="demo", store=url, data=DatasetConfig(limit=N))
    from contextlib import contextmanager

    @contextmanager
    def interrupt_after_one(total):
        def advance(n=1):
            raise KeyboardInterrupt  # after the first object is written, as Ctrl-C would

        yield advance

    with pytest.raises(KeyboardInterrupt):
        run_sdf(cfg, LOCAL, progress=interrupt_after_one)
    assert list(open_group(url, "r")["status/sdf"][:]) == [1, 0, 0]
    res = run_sdf(cfg, LOCAL)
    assert (res.skipped, res.ok, res.failed) == (1, N - 1, 0)
    x, y = arrays_of(plain), arrays_of(tmp_path / "resume.zarr")
    for k in x:
        assert np.array_equal(x[k], y[k]), k
    with pytest.raises(StoreError, match="another config"):  # a changed config still refuses to resume
        run_sdf(SdfConfig(dataset="demo", store=url, data=DatasetConfig(limit=N), truncation=0.1), LOCAL)


def test_memory_store_refuses_worker_processes(memory_url, tmp_path):
    cfg = SdfConfig(dataset="demo", store=memory_url, data=DatasetConfig(limit=N))
    for execution, asked in ((ExecConfig(workers=2, progress=False), "--workers 2"),
                             (ExecConfig(scheduler="tcp://127.0.0.1:1", progress=False), "--scheduler tcp://127.0.0.1:1")):
        with pytest.raises(ConfigError) as e:
            run_sdf(cfg, execution)
        msg = str(e.value)
        assert memory_url in msg and asked in msg and "Dask worker processes cannot see" in msg
        assert "--workers 1" in msg
    assert not fsspec.filesystem("memory").exists(memory_url.split("://")[1])  # refused before any write
    r = CliRunner().invoke(app, ["sdf", "--dataset", "demo", "--limit", "3", "--store", memory_url, "-j", "2"])
    assert r.exit_code == 2 and "cannot see" in r.output and "--workers 1" in r.output
    # a store created by another process is not there: the message says why
    r = CliRunner().invoke(app, ["info", "memory://t2s-test-absent/demo.zarr"])
    assert r.exit_code == 2 and "lives only in the process that created it" in r.output


def test_cli_urls_and_their_errors(plain, tmp_path):
    url = f"file://{tmp_path}/cli.zarr"
    run = CliRunner().invoke
    r = run(app, ["sdf", "--dataset", "demo", "--limit", "3", "--store", url, "-j", "1"])
    assert r.exit_code == 0, r.output
    assert np.array_equal(open_group(url, "r")["sdf"][:], zarr.open_group(str(plain), mode="r")["sdf"][:])
    out = tmp_path / "duck.png"
    r = run(app, ["show", url, "--id", "procedural/box", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = run(app, ["show", url, "--out", "memory://x/preview.png"])
    assert r.exit_code == 2 and "written to a local file" in r.output
    r = run(app, ["info", "nosuchproto://bucket/x.zarr"])
    assert r.exit_code == 2 and "Protocol not known: nosuchproto" in r.output
