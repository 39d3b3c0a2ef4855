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
LINEAGE = "inputs/"  # what each object was computed from (t2s_data.lineage: digests of installed mesh files)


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
            if (prefix + name).startswith(LINEAGE):
                continue
            if arr.attrs.get("t2s_role") == "coordinate":  # object, x, y, z for xarray: tested in test_interop.py
                continue
            out[prefix + name] = _array_print(arr[...])
        for name, sub in sorted(grp.groups()):
            walk(sub, f"{prefix}{name}/")

    walk(g)
    return out


def _csv_print(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in VOLATILE_COLUMNS} for r in csv.DictReader(f)]


def _weights_print(ckpt: Path) -> dict:
    """Sums over a checkpoint's model weights (and step): equal weights give equal prints."""
    import torch

    payload = torch.load(ckpt, map_location="cpu", weights_only=True)
    model = payload["model"]
    tensors = [v.double() for v in model.values() if torch.is_tensor(v) and v.is_floating_point()]
    return {"step": int(payload.get("step", -1)), "tensors": len(tensors),
            "sum": float(sum(t.sum() for t in tensors)), "abs": float(sum(t.abs().sum() for t in tensors)),
            "sq": float(sum((t * t).sum() for t in tensors))}


def fingerprint(work: Path) -> dict:
    from t2s_data.runfolder import latest_checkpoint

    fp = {"stores": {}, "metrics": {}, "summaries": {}, "weights": {}}
    for run in sorted(p.parent for p in work.rglob("config.json")):
        ck = latest_checkpoint(run)
        if ck is not None:
            fp["weights"][str(run.relative_to(work))] = _weights_print(ck)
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
        # trained weights' checksums drift across CPUs (other SIMD kernels, other rounding, compounded
        # over the steps): the contrastive run's sum measured 1.7e-4 apart on two machines
        rtol = 1e-3 if "/weights/" in where else 1e-4
        if not (np.isnan(x) and np.isnan(y)) and not np.isclose(x, y, rtol=rtol, atol=1e-6):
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
    reconstruct → CD → contrastive → policy: every store array, metrics.csv (but wall times), CD summary
    and the final weights of every run as recorded before the layering and Trainer moves
    (T2S_RECORD_FINGERPRINT=1 rewrites the record)."""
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


# ---------------------------------------------------------------------------------------------------
# Two floors: t2s_data stands alone


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import of a module, at any depth (functions included)."""
    import ast

    pkg = ".".join(path.relative_to(path.parents[len(path.relative_to(ROOT).parts) - 1]).with_suffix("").parts)
    parts = pkg.split(".")
    if path.name == "__init__.py":
        parts = parts[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = parts[:len(parts) - node.level] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            out += [(node.lineno, f"{mod}.{a.name}" if not node.module else mod) for a in node.names]
    return out


ROOT = Path(__file__).parent.parent


def test_t2s_data_imports_neither_t2s_train_nor_torch():
    """Every module of t2s_data (AST, imports inside functions included): no t2s_train, no torch."""
    bad = []
    for f in sorted((ROOT / "t2s_data").rglob("*.py")):
        for line, mod in _imports(f):
            if mod.split(".")[0] in ("t2s_train", "torch", "torchvision"):
                bad.append(f"{f.relative_to(ROOT)}:{line} imports {mod}")
    assert not bad, "\n".join(bad)
    assert len(list((ROOT / "t2s_data").rglob("*.py"))) > 20  # the walk saw the package


def test_model_side_registers_through_its_entry_points():
    """charts / encode commands and the model-side pipeline kinds come from t2s_train's entry points."""
    from importlib import metadata

    from t2s_data.pipeline import available, get_kind

    steps = {ep.name: ep.value for ep in metadata.entry_points(group="t2s.steps")}
    stages = {ep.name: ep.value for ep in metadata.entry_points(group="t2s.stages")}
    assert {"charts", "encode"} <= set(stages) and all(v.startswith("t2s_train.") for v in stages.values())
    for name in ("charts", "encode", "train-vqvae", "train-diffusion", "reconstruct", "eval-metric", "report"):
        assert steps[name].startswith("t2s_train.steps:") and name in available()
        assert get_kind(name).name == name


PLUGIN_PYPROJECT = """\
[build-system]
requires = ["setuptools>=61"]
build-backend = "setuptools.build_meta"

[project]
name = "t2s-plugin-probe"
version = "0.0.1"

[project.entry-points."t2s.datasets"]
probe = "t2s_plugin_probe:ProbeReader"

[project.entry-points."t2s.stages"]
probe-count = "t2s_plugin_probe:count"

[project.entry-points."t2s.steps"]
probe-volume = "t2s_plugin_probe:VOLUME"
"""

PLUGIN_MODULE = '''\
"""A user's plugin: a reader of scans/*.obj, a `t2s-data probe-count` command, a `probe-volume` step."""
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import typer
from t2s_data.cli_common import interruptible
from t2s_data.datasets.base import MeshRecord, apply_limit, deterministic_split, require_root
from t2s_data.pipeline import Resource, StepKind, StepState, build_from_dataclass, options_from_dataclass
from t2s_data.ui import console


class ProbeReader:
    name = "probe"

    def list(self, config):
        root = require_root(config, "scans/*.obj")
        recs = [MeshRecord(id=p.stem, path=p, split=deterministic_split(p.stem))
                for p in sorted((root / "scans").glob("*.obj"))]
        return apply_limit(recs, config.limit)


@interruptible
def count(store: str = typer.Option(..., "--store")) -> None:
    """Count the store's objects with an ok T-SDF."""
    from t2s_data.store import OK, open_store

    g = open_store(store, "r")
    console.print(f"probe-count: {int((g['status/sdf'][:] == OK).sum())} objects ok")


@dataclass(frozen=True)
class VolumeConfig:
    store: Path
    out: Path


def _volume(cfg, execution, progress):
    from t2s_data.store import open_store

    g = open_store(cfg.store, "r")
    inside = {str(g["ids"][i]): int((np.asarray(g["sdf"][i]) < 0).sum()) for i in range(int(g.attrs["objects"]))}
    cfg.out.write_text(json.dumps(inside))


VOLUME = StepKind(
    "probe-volume", "voxels inside each object", lambda: options_from_dataclass(VolumeConfig),
    build_from_dataclass(VolumeConfig), _volume, lambda cfg: [Resource("stage", cfg.store, "sdf")],
    lambda cfg: [Resource("file", cfg.out)],
    lambda cfg: StepState("done" if cfg.out.is_file() else "pending"), data=False)
'''


@pytest.mark.slow
def test_a_plugin_package_extends_the_stock_cli_and_pipelines(tmp_path):
    """A package made here (its own pyproject with entry points), pip-installed into a target folder on
    the path: its reader works with `t2s-data sdf --dataset probe`, its command is a `t2s-data`
    command, and a pipeline file uses its reader and its step kind."""
    import subprocess
    import sys

    import trimesh

    pkg = tmp_path / "plugin"
    pkg.mkdir()
    (pkg / "pyproject.toml").write_text(PLUGIN_PYPROJECT)
    (pkg / "t2s_plugin_probe.py").write_text(PLUGIN_MODULE)
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--target", str(site), str(pkg)], check=True, capture_output=True)
    data = tmp_path / "data" / "scans"
    data.mkdir(parents=True)
    trimesh.creation.box((1.0, 2.0, 3.0)).export(data / "brick.obj")
    trimesh.creation.icosphere(2).export(data / "ball.obj")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    cli = [sys.executable, "-c", "from t2s_data.cli import main; main()"]

    def t2s_data(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*cli, *args], env=env, capture_output=True, text=True, timeout=300)

    res = t2s_data("sdf", "--dataset", "probe", "--root", str(tmp_path / "data"), "--store", str(tmp_path / "p.zarr"),
                   "--workers", "1")
    assert res.returncode == 0, res.stdout + res.stderr
    res = t2s_data("probe-count", "--store", str(tmp_path / "p.zarr"))
    assert res.returncode == 0 and "probe-count: 2 objects ok" in res.stdout + res.stderr, res.stdout + res.stderr
    assert "probe-count" in t2s_data("--help").stdout
    (tmp_path / "p.toml").write_text(
        '[vars]\nroot = "data"\n\n[[step]]\nstage = "sdf"\ndataset = "probe"\nroot = "${root}"\nstore = "q.zarr"\n'
        'workers = 1\n\n[[step]]\nstage = "probe-volume"\nstore = "q.zarr"\nout = "volume.json"\n')
    res = t2s_data("pipeline", "run", str(tmp_path / "p.toml"))
    assert res.returncode == 0, res.stdout + res.stderr
    inside = json.loads((tmp_path / "volume.json").read_text())
    assert set(inside) == {"brick", "ball"}
    # unit-cube frame: the brick's longest side spans [-0.9, 0.9], so it is 1/3 × 2/3 × 1 of that cube
    voxel = 2 / 63
    assert inside["brick"] == pytest.approx((1.8 / voxel) ** 3 * 2 / 9, rel=0.15)
    # without the plugin on the path the same reader name is unknown, with the fix named
    res = subprocess.run([*cli, "sdf", "--dataset", "probe", "--root", str(tmp_path / "data"), "--store",
                          str(tmp_path / "r.zarr")], capture_output=True, text=True, timeout=300)
    assert res.returncode != 0 and "unknown data set 'probe'" in res.stdout + res.stderr
