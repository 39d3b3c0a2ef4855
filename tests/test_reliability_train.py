"""Issue 19, item 7: `encode` refuses a checkpoint of another kind of model before any work."""

from __future__ import annotations

import shutil
from pathlib import Path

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
