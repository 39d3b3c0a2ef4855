"""Shared fixtures of the VQ-VAE / encode tests (session-scoped stores and a micro run), and metric tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from t2s_data.datasets import DatasetConfig
from t2s_data.runner import ExecConfig
from t2s_data.stages.sdf import SdfConfig
from t2s_data.stages.sdf import run as run_sdf

LOCAL = ExecConfig(workers=1, progress=False)
MICRO = {"ch": 4, "n_embed": 64, "norm_groups": 4, "resolution": 32, "mid_attention": True}
"""A micro model for the mechanics tests (32³ store, 8³ latent): seconds per run on 2 cores. It keeps
GroupNorm (the tiny preset has none): trained 6 steps without it, its restarted codes are near-duplicates
(flat regions give nearly equal latents) and test_encode's exact code match across Dask workers flips
between them; test_vqvae.py checks the determinism of the unnormalised model separately."""


@pytest.fixture(scope="session")
def store64(tmp_path_factory) -> Path:
    """The demo set at 64³ (the quality test holds out its val objects)."""
    path = tmp_path_factory.mktemp("vq64") / "demo.zarr"
    res = run_sdf(SdfConfig(dataset="demo", store=path, data=DatasetConfig(limit=60)), LOCAL)
    assert res.ok >= 55
    return path


@pytest.fixture(scope="session")
def store32(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("vq32") / "demo32.zarr"
    res = run_sdf(SdfConfig(dataset="demo", store=path, data=DatasetConfig(limit=16), resolution=32), LOCAL)
    assert res.ok == 16
    return path


def micro_config(store: Path, out: Path, steps: int = 6, **kw):
    from t2s_train.recipes.vqvae import TrainConfig

    # a constant learning rate: the cosine schedule's horizon is `steps`, so a run extended from 3 to 6 steps
    # would differ from one planned for 6 (an interrupted run resumed with the same --steps does not)
    kw = {"steps": steps, "batch_size": 2, "ckpt_every": 3, "val_every": 3, "log_every": 1, "dead_window": 2,
          "device": "cpu", "schedule": "constant", "warmup": 0, **kw}
    return TrainConfig.for_preset("tiny", store, out, model=dict(MICRO), **kw)


@pytest.fixture(scope="session")
def micro_run(store32, tmp_path_factory) -> Path:
    """A finished micro training run (its folder holds step-000000003/6.ckpt)."""
    from t2s_train.recipes.vqvae import run

    out = tmp_path_factory.mktemp("micro") / "run"
    run(micro_config(store32, out))
    return out


def test_metrics_on_known_shapes():
    from t2s_train.metrics import canonical_to_sim, chamfer_activevt, occupancy_iou, sample_surface

    a = np.ones((8, 8, 8), np.float32)
    b = a.copy()
    a[:4] = -1
    b[:2] = -1
    assert occupancy_iou(a, b) == pytest.approx(0.5)
    assert occupancy_iou(a, a) == 1.0 and occupancy_iou(np.ones(3), np.ones(3)) == 1.0
    rng = np.random.default_rng(0)
    p = rng.random((500, 3))
    assert chamfer_activevt(p, p) == 0.0
    # a shift by 1 mm both ways: 9000 × (1e-6 + 1e-6) at most (NN can be closer than the shifted twin)
    assert 0 < chamfer_activevt(p, p + [1e-3, 0, 0]) <= 9000 * 2e-6 + 1e-12
    # canonical → sim: the translation and scale of docs/conventions.md
    q = canonical_to_sim(np.zeros((1, 3)), [1.0, 2.0, 3.0], 2.0, [0.0, 0.0, 0.0], 0.5)
    assert np.allclose(q, [[0.5, 1.0, 1.5]])
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    s = sample_surface(v, np.array([[0, 1, 2]]), 1000, rng)
    assert (s >= -1e-12).all() and (s.sum(1) <= 1 + 1e-12).all() and np.allclose(s[:, 2], 0)


def test_eval_json_is_strict_for_shapes_without_surface(tmp_path):
    """A decoded shape without a surface has Chamfer NaN in memory; the files hold null / an empty cell."""
    import json

    from t2s_train.evaluate import EvalResult, write

    rows = [{"id": "a", "index": 0, "iou": 0.0, "chamfer": float("nan"), "l1": 0.1},
            {"id": "b", "index": 1, "iou": 0.9, "chamfer": np.float64(1.5), "l1": np.float32(0.01)}]
    summary = {"objects": 2, "no_surface": 1, "chamfer_mean": 1.5, "chamfer_median": float("nan"), "iou_mean": 0.45}
    csv_path, json_path = write(EvalResult(rows, summary), tmp_path / "ev")
    text = json_path.read_text()
    assert "NaN" not in text
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert data["objects"][0]["chamfer"] is None and data["objects"][1]["chamfer"] == 1.5
    assert data["summary"]["no_surface"] == 1 and data["summary"]["chamfer_median"] is None
    assert csv_path.read_text().splitlines()[1] == "a,0,0.0,,0.1"
