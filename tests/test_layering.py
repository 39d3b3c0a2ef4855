"""Layering (issue 17): behaviour kept across the move — a tiny pipeline's outputs match the recorded fingerprint."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"
FINGERPRINT = DATA / "tiny-pipeline-fingerprint.json"
VOLATILE_COLUMNS = {"seconds", "time", "wall", "elapsed"}  # wall-clock columns of metrics.csv


def _array_print(a: np.ndarray) -> dict:
    a = np.asarray(a)
    if a.dtype.kind in "USOT":
        return {"shape": list(a.shape), "dtype": "str",
                "sha256": hashlib.sha256("\x00".join(map(str, a.ravel())).encode()).hexdigest()}
    if a.dtype.kind in "biu":
        return {"shape": list(a.shape), "dtype": str(a.dtype),
                "sha256": hashlib.sha256(np.ascontiguousarray(a.astype(np.int64)).tobytes()).hexdigest()}
    x = a.astype(np.float64)
    return {"shape": list(a.shape), "dtype": str(a.dtype), "sum": float(x.sum()), "abs": float(np.abs(x).sum()),
            "sq": float((x * x).sum()), "first": [float(v) for v in x.ravel()[:: max(1, x.size // 7)][:8]]}


def _store_print(path: Path) -> dict:
    import zarr

    g = zarr.open_group(str(path), mode="r")
    out = {}

    def walk(grp, prefix=""):
        for name, arr in sorted(grp.arrays()):
            out[prefix + name] = _array_print(arr[...])
        for name, sub in sorted(grp.groups()):
            walk(sub, f"{prefix}{name}/")

    walk(g)
    return out


def _csv_print(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in VOLATILE_COLUMNS} for r in csv.DictReader(f)]


def fingerprint(work: Path) -> dict:
    fp = {"stores": {}, "metrics": {}, "summaries": {}}
    for store in sorted(work.rglob("*.zarr")):
        if (store / "zarr.json").is_file():
            fp["stores"][str(store.relative_to(work))] = _store_print(store)
    for m in sorted(work.rglob("metrics.csv")):
        fp["metrics"][str(m.relative_to(work))] = _csv_print(m)
    for s in sorted(work.rglob("*_summary.json")):
        fp["summaries"][str(s.relative_to(work))] = json.loads(s.read_text())["summary"]["all"]
    return fp


def _close(a, b, where: str, problems: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                problems.append(f"{where}/{k}: {'missing now' if k not in b else 'new'}")
            else:
                _close(a[k], b[k], f"{where}/{k}", problems)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            problems.append(f"{where}: length {len(a)} recorded, {len(b)} now")
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{where}[{i}]", problems)
    elif isinstance(a, float) or isinstance(b, float):
        try:
            x, y = float(a), float(b)
        except (TypeError, ValueError):
            problems.append(f"{where}: {a!r} recorded, {b!r} now")
            return
        if not (np.isnan(x) and np.isnan(y)) and not np.isclose(x, y, rtol=1e-4, atol=1e-6):
            problems.append(f"{where}: {x!r} recorded, {y!r} now")
    elif isinstance(a, str) and isinstance(b, str):
        try:  # metrics.csv cells are strings of numbers
            x, y = float(a), float(b)
        except ValueError:
            if a != b:
                problems.append(f"{where}: {a!r} recorded, {b!r} now")
            return
        if not (np.isnan(x) and np.isnan(y)) and not np.isclose(x, y, rtol=1e-4, atol=1e-6):
            problems.append(f"{where}: {a} recorded, {b} now")
    elif a != b:
        problems.append(f"{where}: {a!r} recorded, {b!r} now")


@pytest.mark.slow
def test_tiny_pipeline_outputs_match_the_recorded_fingerprint(tmp_path, one_thread):
    """sdf → render-touch → render-view → TouchCNN → charts → VQ-VAE → encode → diffusion → fusion →
    reconstruct → CD: every store array, metrics.csv (but wall times) and CD summary as recorded before
    the layering move (T2S_RECORD_FINGERPRINT=1 rewrites the record)."""
    from t2s_data.pipeline import load, run

    shutil.copy(DATA / "tiny-pipeline.toml", tmp_path / "p.toml")
    res = run(load(tmp_path / "p.toml"))
    assert res.failed is None, res.failed and res.failed.error
    fp = fingerprint(tmp_path / "w")
    if os.environ.get("T2S_RECORD_FINGERPRINT"):
        FINGERPRINT.write_text(json.dumps(fp, indent=1, sort_keys=True) + "\n")
    recorded = json.loads(FINGERPRINT.read_text())
    problems: list[str] = []
    _close(recorded, fp, "", problems)
    assert not problems, "\n".join(problems[:40])
