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

    return CliRunner().invoke(app, [str(a) for a in args])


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
