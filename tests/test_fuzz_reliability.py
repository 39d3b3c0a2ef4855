"""Issue 19 fuzz test: damaged meshes and damaged stores never give a traceback; every object is ok,
failed with a reason, or reported damaged, and nothing ok is wrong. Bounded: ~25 s on 2 cores.

Each hypothesis example builds a small folder data set of generated meshes (good boxes, truncated
files, NaN / huge / tiny coordinates, random bytes, wrong extensions), runs `t2s-data sdf` through the
CLI, then damages the store (deleted / truncated / bit-flipped chunks, corrupt zarr.json) and runs
`info`, `verify`, and `sdf` again. The counts are printed (``-s``) for docs/benchmarks.md.
"""

from __future__ import annotations

import shutil
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr

hyp = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from typer.testing import CliRunner  # noqa: E402

KINDS = ("good", "truncated", "nan", "huge", "tiny", "random", "wrong_ext", "empty", "flat")
DAMAGE = ("none", "delete_chunk", "truncate_chunk", "flip_chunk", "corrupt_array_meta", "delete_status")
OUTCOMES: Counter = Counter()
GOOD_OBJ = trimesh.creation.box(extents=(1.0, 0.7, 0.4))


def _write(path: Path, kind: str, rnd: np.random.Generator) -> Path:
    if kind == "good":
        GOOD_OBJ.export(path)
    elif kind == "truncated":
        GOOD_OBJ.export(path)
        b = path.read_bytes()
        path.write_bytes(b[: int(rnd.integers(1, len(b) // 2))])
    elif kind in ("nan", "huge", "tiny"):
        v = np.array(GOOD_OBJ.vertices, float)
        if kind == "nan":
            v[int(rnd.integers(len(v)))] = np.nan
        else:
            v *= 1e200 if kind == "huge" else 1e-200
        trimesh.Trimesh(v, GOOD_OBJ.faces, process=False).export(path)
    elif kind == "random":
        path.write_bytes(rnd.bytes(int(rnd.integers(1, 400))))
    elif kind == "wrong_ext":
        path = path.with_suffix(".stl")
        GOOD_OBJ.export(path.with_suffix(".obj"))
        path.with_suffix(".obj").rename(path)  # OBJ text behind an .stl name
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "flat":
        trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False).export(path)
    return path


def _cli(*args):
    from t2s_data.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def _damage(store: Path, how: str, rnd: np.random.Generator) -> None:
    g = zarr.open_group(str(store), mode="r")
    ok = np.flatnonzero(g["status/sdf"][:] == 1)
    if how == "none" or not len(ok):
        return
    i = int(rnd.choice(ok))
    from t2s_data.layout import object_key

    chunk = store / object_key(g["sdf"], i)  # its chunk, or the shard holding it (every object of the shard)
    if how == "delete_chunk":
        chunk.unlink()
    elif how == "truncate_chunk":
        chunk.write_bytes(chunk.read_bytes()[:7])
    elif how == "flip_chunk":
        b = bytearray(chunk.read_bytes())
        b[int(rnd.integers(len(b)))] ^= 1 << int(rnd.integers(8))
        chunk.write_bytes(bytes(b))
    elif how == "corrupt_array_meta":
        (store / "sdf" / "zarr.json").write_text('{"zarr_format": 3, "node')
    elif how == "delete_status":
        (store / object_key(g["status/sdf"], i)).unlink()


def _check_ok_is_right(store: Path, sources: dict[str, str]) -> None:
    """Every ok object is a readable good mesh with a T-SDF that has both signs and is finite."""
    g = zarr.open_group(str(store), mode="r")
    for i, oid in enumerate(str(x) for x in g["ids"][:]):
        status = int(g["status/sdf"][i])
        kind = sources[oid]
        if status == 1:
            sdf = np.asarray(g["sdf"][i])
            assert np.isfinite(sdf).all() and sdf.min() < 0 < sdf.max(), (oid, kind)
            assert kind in ("good", "wrong_ext"), (oid, kind)
        else:
            assert status == 2 and str(g["errors/sdf"][i]).strip(), (oid, kind, status)


@settings(max_examples=8, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(kinds=st.lists(st.sampled_from(KINDS), min_size=1, max_size=4), damage=st.sampled_from(DAMAGE),
       seed=st.integers(0, 2 ** 16))
def test_fuzz_damaged_meshes_and_stores(kinds, damage, seed):
    rnd = np.random.default_rng(seed)
    tmp = Path(tempfile.mkdtemp(prefix="t2s-fuzz-"))
    try:
        root = tmp / "m"
        root.mkdir()
        sources = {}
        for j, kind in enumerate(kinds):
            p = _write(root / f"o{j}.obj", kind, rnd)
            sources[p.stem] = kind
        store = tmp / "s.zarr"
        out = _cli("sdf", "--dataset", "folder", "--root", root, "--store", store, "--resolution", 8, "-j", 1)
        assert "Traceback" not in out.output and out.exit_code in (0, 1), out.output
        _check_ok_is_right(store, sources)
        g = zarr.open_group(str(store), mode="r")
        status = g["status/sdf"][:]
        OUTCOMES.update("ok" if s == 1 else "failed with a reason" for s in status)
        _damage(store, damage, rnd)
        info = _cli("info", store)
        assert "Traceback" not in info.output and info.exit_code in (0, 1, 2), info.output
        ver = _cli("verify", store)
        assert "Traceback" not in ver.output and ver.exit_code in (0, 1), ver.output
        OUTCOMES["verify: damage found" if ver.exit_code == 1 else "verify: clean"] += 1
        if damage not in ("none", "delete_status") and (status == 1).any():
            assert ver.exit_code == 1, ver.output  # the damage of an ok object is found
            # (a deleted status chunk reads as pending: that object is simply recomputed by the rerun)
        again = _cli("sdf", "--dataset", "folder", "--root", root, "--store", store, "--resolution", 8, "-j", 1)
        assert "Traceback" not in again.output and again.exit_code in (0, 1), again.output
        _check_ok_is_right(store, sources)
        assert _cli("verify", store, "--check-only").exit_code == 0  # repaired by the rerun
        OUTCOMES["cases"] += 1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def test_fuzz_summary():
    print("\nfuzz outcomes:", dict(OUTCOMES))
    assert OUTCOMES["cases"] >= 1
