"""The encode stage: latents and codes in the store, resume, checkpoint checks, decode, bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from typer.testing import CliRunner

from t2s_data.runner import ExecConfig
from test_vqvae_common import LOCAL, micro_config, micro_run, store32, store64  # noqa: F401 (fixtures)


@pytest.fixture()
def store(store32, tmp_path) -> Path:
    p = tmp_path / "s.zarr"
    shutil.copytree(store32, p)
    return p


def test_encode_writes_latents_and_codes(store, micro_run):
    from t2s_train.stages.encode import EncodeConfig, run
    from t2s_train.checkpoint import latest_checkpoint, sha256_file
    from t2s_train.runs import load_run
    from t2s_train.decode import decode_codes, decode_latent, latent_to_mesh

    res = run(EncodeConfig(store=store, checkpoint=micro_run, batch_size=5, device="cpu"), LOCAL)
    assert res.ok == 16 and res.failed == 0 and res.exit_code == 0
    g = zarr.open_group(str(store), mode="r")
    lat, codes = g["latent"], g["latent_codes"]
    assert lat.shape == (16, 3, 8, 8, 8) and lat.dtype == np.float32 and lat.chunks == (1, 3, 8, 8, 8)
    assert codes.shape == (16, 8, 8, 8) and codes.dtype == np.int32 and codes.chunks == (1, 8, 8, 8)
    ck = latest_checkpoint(micro_run)
    sha = sha256_file(ck)
    assert lat.attrs["checkpoint_sha256"] == sha == codes.attrs["checkpoint_sha256"]
    assert lat.attrs["model_config"]["ch"] == 4 and codes.attrs["n_embed"] == 64
    assert g.attrs["stages"]["encode"]["config"]["checkpoint_sha256"] == sha
    # the stored latent is the model's un-quantised encoder output, the codes its nearest codebook entries
    model = load_run(micro_run, "cpu", kind="vqvae").model
    x = torch.from_numpy(g["sdf"][3])[None, None]
    with torch.no_grad():
        z = model.encode(x)
    assert np.allclose(lat[3], z[0].numpy(), atol=1e-5)
    assert np.array_equal(codes[3], model.quantize.codes(z)[0].numpy())
    assert (codes[:] >= 0).all() and (codes[:] < 64).all()
    # decode: latent -> T-SDF (R,R,R) float32 equals the model's reconstruction; the codes decode alike
    with torch.no_grad():
        rec = model(x)["rec"][0, 0].numpy()
    d = decode_latent(model, lat[3])
    assert d.shape == (32, 32, 32) and d.dtype == np.float32 and np.allclose(d, rec, atol=1e-5)
    assert np.allclose(decode_codes(model, codes[3]), rec, atol=1e-5)
    if d.min() < 0 < d.max():
        sdf, v, f = latent_to_mesh(model, lat[3])
        assert v.shape[1] == 3 and f.shape[1] == 3 and len(f)
    # a rerun skips everything; objects reset to pending are redone to the same bytes
    assert run(EncodeConfig(store=store, checkpoint=micro_run, device="cpu"), LOCAL).skipped == 16
    before = (lat[:].copy(), codes[:].copy())
    h = zarr.open_group(str(store), mode="r+")
    h["status/encode"][4:9] = 0
    h["latent"][5] = np.zeros((3, 8, 8, 8), np.float32)
    r = run(EncodeConfig(store=store, checkpoint=micro_run, batch_size=1, device="cpu"), LOCAL)
    assert r.ok == 5 and r.skipped == 11
    assert np.allclose(h["latent"][:], before[0], atol=1e-5)  # one-by-one = batched (up to float rounding)
    assert np.array_equal(h["latent_codes"][:], before[1])


def test_other_checkpoint_needs_force_and_failures_are_recorded(store, micro_run, tmp_path):
    from t2s_data.errors import StoreError
    from t2s_train.stages.encode import EncodeConfig, run
    from t2s_data.store import FAILED

    run(EncodeConfig(store=store, checkpoint=micro_run / "step-000000003.ckpt", device="cpu"), LOCAL)
    with pytest.raises(StoreError, match="--force"):
        run(EncodeConfig(store=store, checkpoint=micro_run, device="cpu"), LOCAL)
    res = run(EncodeConfig(store=store, checkpoint=micro_run, device="cpu"), ExecConfig(workers=1, force=True, progress=False))
    assert res.ok == 16
    # an object whose T-SDF failed fails here too, with the reason
    g = zarr.open_group(str(store), mode="r+")
    g["status/sdf"][2] = FAILED
    g["status/encode"][2] = 0
    res = run(EncodeConfig(store=store, checkpoint=micro_run, device="cpu"), LOCAL)
    assert res.failed == 1 and "t2s-data sdf" in res.failures[0]["error"] and res.exit_code == 1


def test_encode_on_dask_workers(store, micro_run):
    """Two local Dask worker processes, one batch per task: the same latents as in-process."""
    from t2s_train.stages.encode import EncodeConfig, run

    ref = store.with_name("ref.zarr")
    shutil.copytree(store, ref)
    run(EncodeConfig(store=ref, checkpoint=micro_run, batch_size=8, device="cpu"), LOCAL)
    res = run(EncodeConfig(store=store, checkpoint=micro_run, batch_size=8, device="cpu"),
              ExecConfig(workers=2, progress=False))
    assert res.ok == 16
    a, b = zarr.open_group(str(ref), mode="r"), zarr.open_group(str(store), mode="r")
    assert np.allclose(a["latent"][:], b["latent"][:], atol=1e-5)
    assert np.array_equal(a["latent_codes"][:], b["latent_codes"][:])


runner = CliRunner()


def test_encode_cli_and_bad_input(store, store64, micro_run, tmp_path):
    from t2s_data.cli import app
    from t2s_data.store import ObjectTable, create_or_check_objects

    r = runner.invoke(app, ["encode", "--store", str(store), "--checkpoint", str(micro_run), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert "stage encode" in r.output
    # a checkpoint of another resolution is refused, and nothing is written
    r = runner.invoke(app, ["encode", "--store", str(store64), "--checkpoint", str(micro_run)])
    assert r.exit_code == 2 and "32³" in r.output and "64³" in r.output, r.output
    assert "latent" not in zarr.open_group(str(store64), mode="r")
    bare = tmp_path / "bare.zarr"
    create_or_check_objects(bare, {"name": "x"}, ObjectTable(["a"], ["train"], [""], ["procedural:a"]), False)
    r = runner.invoke(app, ["encode", "--store", str(bare), "--checkpoint", str(micro_run)])
    assert r.exit_code == 2 and "t2s-data sdf" in r.output
    r = runner.invoke(app, ["encode", "--store", str(store), "--checkpoint", str(tmp_path)])
    assert r.exit_code == 2 and "no step-*.ckpt" in r.output
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    r = runner.invoke(app, ["encode", "--store", str(store), "--checkpoint", str(tmp_path / "junk.ckpt")])
    assert r.exit_code == 2 and "cannot read checkpoint" in r.output
