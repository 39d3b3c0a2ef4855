"""Scale-out and interruption: a real Dask LocalCluster on loopback, a killed worker, a SIGKILLed run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from t2s_data.datasets import DatasetConfig
from t2s_data.runner import ExecConfig
from t2s_data.stages.sdf import SdfConfig, run
from test_sdf_stage import assert_same_store

N = 10


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.zarr"
    res = run(SdfConfig(dataset="demo", store=path, data=DatasetConfig(limit=N)), ExecConfig(workers=1, progress=False))
    assert res.ok == N
    return path


@pytest.fixture(scope="module")
def cluster():
    from dask.distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0")
    yield c
    c.close()


def test_dask_cluster_equals_local(reference, cluster, tmp_path):
    out = tmp_path / "dask.zarr"
    res = run(SdfConfig(dataset="demo", store=out, data=DatasetConfig(limit=N)),
              ExecConfig(scheduler=cluster.scheduler_address, progress=False))
    assert res.ok == N and res.failed == 0
    assert_same_store(out, reference)


def test_worker_killed_mid_run_loses_nothing(reference, cluster, tmp_path):
    from contextlib import contextmanager

    from dask.distributed import Client

    with Client(cluster.scheduler_address) as client:
        pids = client.run(os.getpid)
    killed = []

    @contextmanager
    def progress(total):
        def advance(n=1):
            if not killed:  # after the first finished object, SIGKILL one worker process
                pid = sorted(pids.values())[0]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)

        yield advance

    out = tmp_path / "killed.zarr"
    res = run(SdfConfig(dataset="demo", store=out, data=DatasetConfig(limit=N)),
              ExecConfig(scheduler=cluster.scheduler_address, progress=False), progress=progress)
    assert killed
    assert res.failed == 0
    g = zarr.open_group(str(out), mode="r")
    assert (g["status/sdf"][:] == 1).all()
    assert_same_store(out, reference)


def test_local_workers_equal_local(reference, tmp_path):
    out = tmp_path / "w2.zarr"
    res = run(SdfConfig(dataset="demo", store=out, data=DatasetConfig(limit=N)), ExecConfig(workers=2, progress=False))
    assert res.ok == N
    assert_same_store(out, reference)


def test_sigkill_then_rerun_gives_identical_store(reference, tmp_path):
    out = tmp_path / "sigkill.zarr"
    cmd = [sys.executable, "-m", "t2s_data.cli", "sdf", "--dataset", "demo", "--limit", str(N), "--store", str(out),
           "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    done = 0
    while time.time() < deadline and proc.poll() is None:
        try:
            done = int((zarr.open_group(str(out), mode="r")["status/sdf"][:] == 1).sum())
        except Exception:
            done = 0
        if done >= 3:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    st = zarr.open_group(str(out), mode="r")["status/sdf"][:]
    assert 0 < (st == 1).sum() < N  # really interrupted mid-run
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert_same_store(out, reference)
    # and the attrs describe the same stage
    a = zarr.open_group(str(out), mode="r").attrs.asdict()
    b = zarr.open_group(str(reference), mode="r").attrs.asdict()
    assert a["stages"]["sdf"]["config"] == b["stages"]["sdf"]["config"]
    assert np.array_equal(zarr.open_group(str(out), mode="r")["sdf"][:], zarr.open_group(str(reference), mode="r")["sdf"][:])
