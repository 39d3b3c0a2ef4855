"""Issue 19, item 7: `encode` refuses a checkpoint of another kind of model before any work."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
import zarr
from typer.testing import CliRunner

from test_vqvae_common import LOCAL, micro_config, micro_run, store32  # noqa: F401 (fixtures)


def test_encode_refuses_a_touchcnn_checkpoint_before_any_work(store32, micro_run, tmp_path: Path):
    from t2s_data.cli import app

    store = tmp_path / "s.zarr"
    shutil.copytree(store32, store)
    run = tmp_path / "touchcnn"
    run.mkdir()
    torch.save({"model_name": "touchcnn", "model_config": {"image_size": 121, "channels": [8, 16]},
                "model": {"conv.weight": torch.zeros(2, 2)}}, run / "step-000000010.ckpt")
    r = CliRunner().invoke(app, ["encode", "--store", str(store), "--checkpoint", str(run), "--device", "cpu"])
    assert r.exit_code == 2 and "'touchcnn' model, not a VQ-VAE" in r.output, r.output
    assert "Traceback" not in r.output
    g = zarr.open_group(str(store), mode="r")
    assert "encode" not in g.attrs["stages"] and "latent" not in g and "status/encode" not in g
    # the right checkpoint then runs without --force
    r = CliRunner().invoke(app, ["encode", "--store", str(store), "--checkpoint", str(micro_run), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    g = zarr.open_group(str(store), mode="r")
    n = int(g.attrs["objects"])
    assert int((g["status/encode"][:] == 1).sum()) == n


def test_url_store_to_t2s_train_and_zero_points_to_t2s_eval_are_refused_clearly(tmp_path):
    """Issue 19, item 9: a URL --store keeps its `://` in t2s-train's refusal; `t2s-eval --points 0` is refused."""
    from typer.testing import CliRunner

    from t2s_train.cli import app as train_app
    from t2s_train.errors import ConfigError
    from t2s_train.metric_eval import MetricConfig

    r = CliRunner().invoke(train_app, ["vqvae", "--store", "s3://bucket/demo.zarr", "--out", str(tmp_path / "r")])
    assert r.exit_code == 2 and "s3://bucket/demo.zarr" in r.output and "local" in r.output, r.output
    assert not (tmp_path / "r").exists()
    for bad in ({"points": 0}, {"draws": 0}):
        with pytest.raises(ConfigError, match="must be ≥ 1"):
            MetricConfig(metric="cd", pred=tmp_path / "p", gt=tmp_path / "g", **bad).resolved()
