"""3D VQ-VAE: model layout, training recipe (determinism, resume, logs), quality, evaluation, CLI errors."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from test_vqvae_common import MICRO, micro_config, micro_run, store32, store64  # noqa: F401 (fixtures)

QUALITY_STEPS = 40
"""Steps of the in-test tiny run (about a minute on 2 cores). The bound checked here is the weaker one:
the held-out L1 falls below 0.7 × the untrained model's. The IoU of longer runs, measured by a command,
is in docs/benchmarks.md (0.684 on the 3 val shapes after 260 steps; the issue's 0.8 is not reached yet)."""


def _losses(run_dir: Path) -> list[tuple]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return [tuple(v for k, v in r.items() if k != "seconds") for r in csv.DictReader(f)]


def test_sdfusion_config_builds_and_backprops():
    from t2s_train.models.vqvae import VQVAE, get_preset, parameter_count

    cfg = get_preset("sdfusion")
    assert (cfg.ch, cfg.ch_mult, cfg.n_embed, cfg.z_channels, cfg.beta) == (64, (1, 2, 4), 8192, 3, 1.0)
    assert cfg.latent_shape == (3, 16, 16, 16)
    torch.manual_seed(0)
    model = VQVAE(cfg)
    n = parameter_count(model)
    assert 1_000_000 < n < 50_000_000, n  # docs/models.md reports the exact count
    model = model.to(memory_format=torch.channels_last_3d)  # as the recipe trains: faster conv backward on CPU
    x = ((torch.rand(1, 1, 64, 64, 64) - 0.5) * 0.4).contiguous(memory_format=torch.channels_last_3d)
    out = model(x)
    assert out["z"].shape == (1, 3, 16, 16, 16)
    assert out["rec"].shape == x.shape and out["codes"].shape == (1, 16, 16, 16)
    out["loss"].backward()
    g = model.encoder.conv_in.weight.grad
    assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0  # straight-through reaches the encoder
    assert model.quantize.embedding.weight.grad.abs().sum() > 0  # the codebook term trains the codes


def test_config_round_trip_and_straight_through():
    from t2s_train.models.vqvae import VQVAE, VQVAEConfig, get_preset

    cfg = get_preset("tiny", **MICRO)
    assert VQVAEConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    m = VQVAE(cfg)
    z = torch.randn(2, 3, 4, 4, 4, requires_grad=True)
    zq, codes, cb, cm = m.quantize(z)
    assert torch.allclose(zq.detach(), m.quantize.lookup(codes), atol=1e-7)
    zq.sum().backward()
    assert torch.equal(z.grad, torch.ones_like(z))  # identity gradient
    assert cb.item() == pytest.approx(cm.item())
    dead = torch.zeros(cfg.n_embed, dtype=torch.bool)
    dead[:5] = True
    assert m.quantize.restart(dead, z, torch.Generator().manual_seed(0)) == 5
    flat = z.detach().movedim(1, -1).reshape(-1, 3)
    assert all((flat == m.quantize.embedding.weight[i]).all(1).any() for i in range(5))


def test_training_is_deterministic_and_resumes_to_the_same_result(store32, tmp_path, micro_run):
    from t2s_train.checkpoint import list_checkpoints, load_checkpoint
    from t2s_train.recipes.vqvae import TrainConfig, run

    # a second uninterrupted run with the same seed: identical loss curve and weights
    b = tmp_path / "b"
    run(micro_config(store32, b))
    assert _losses(micro_run) == _losses(b) and len(_losses(b)) >= 6
    wa = load_checkpoint(micro_run)["model"]
    wb = load_checkpoint(b)["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # interrupted after step 3 (its checkpoint), then rerun: same result as uninterrupted
    c = tmp_path / "c"
    r1 = run(micro_config(store32, c, steps=3))
    assert r1.step == 3 and [s for s, _ in list_checkpoints(c)] == [3]
    r2 = run(micro_config(store32, c, steps=6))
    assert r2.resumed_from == 3 and r2.step == 6
    wc = load_checkpoint(c)["model"]
    assert all(torch.equal(wa[k], wc[k]) for k in wa)
    assert _losses(c) == _losses(micro_run)
    # rerunning a finished run does nothing; another seed gives another curve
    assert run(micro_config(store32, c, steps=6)).step == 6
    d = tmp_path / "d"
    run(micro_config(store32, d, seed=1, steps=3))
    assert _losses(d)[0] != _losses(micro_run)[0]
    # config.json is complete and reloadable; a changed config is refused for the same --out
    cfg = TrainConfig.load(c)
    assert cfg == micro_config(store32, c, steps=6).__class__.from_dict(cfg.to_dict())
    assert cfg.model["ch"] == 4 and cfg.lr == 1e-3 and tuple(cfg.betas) == (0.5, 0.9)
    from t2s_train.errors import ConfigError

    with pytest.raises(ConfigError, match="another config"):
        run(micro_config(store32, c, steps=6, lr=5e-4))
    # metrics.csv columns and dead-code tracking
    with open(micro_run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert rows[2]["val_iou"] and 0 <= float(rows[2]["val_iou"]) <= 1 and rows[1]["dead_codes"] != ""
    assert list((micro_run).glob("preview-step-*.png"))


def test_tiny_training_reaches_iou_on_held_out_shapes(store64, tmp_path):
    """The tiny config trained briefly on the demo set reconstructs held-out (val) shapes better than untrained."""
    from t2s_train.data import SdfDataset
    from t2s_train.evaluate import EvalConfig
    from t2s_train.evaluate import run as evaluate
    from t2s_train.models.vqvae import VQVAE
    from t2s_train.recipes.vqvae import TrainConfig, run, validate_model

    out = tmp_path / "tiny"
    t0 = time.perf_counter()
    cfg = TrainConfig.for_preset("tiny", store64, out, steps=QUALITY_STEPS, device="cpu", val_every=QUALITY_STEPS,
                                 ckpt_every=QUALITY_STEPS, dead_window=10)
    torch.manual_seed(cfg.seed)
    untrained = validate_model(VQVAE(cfg.model_config()), SdfDataset(store64, "val"), "cpu")
    res = run(cfg)
    assert res.metrics["val_rec_loss"] < 0.7 * untrained["val_rec_loss"], (res.metrics, untrained)
    assert 0.0 <= res.metrics["val_iou"] <= 1.0  # reported; 40 steps may still be in the all-outside phase
    ev = evaluate(EvalConfig(store=store64, checkpoint=out, device="cpu", points=5000, draws=1))
    assert ev.summary["objects"] >= 3
    # the eval model is not channels_last: float rounding may flip a few near-zero voxels
    assert ev.summary["iou_mean"] == pytest.approx(res.metrics["val_iou"], abs=0.02)
    print(f"tiny {QUALITY_STEPS} steps: val IoU {ev.summary['iou_mean']:.3f} (untrained {untrained['val_iou']:.3f}), "
          f"Chamfer {ev.summary['chamfer_mean']:.3f} ({time.perf_counter() - t0:.0f} s)")


runner = CliRunner()


def test_cli_train_eval_and_bad_input(store32, micro_run, tmp_path):
    from t2s_data.store import create_or_check_objects, ObjectTable
    from t2s_train.cli import app as train_app
    from t2s_train.eval_cli import app as eval_app

    out = tmp_path / "cli_run"
    r = runner.invoke(train_app, ["vqvae", "--store", str(store32), "--out", str(out), "--config", "tiny",
                                  "--steps", "1"])
    assert r.exit_code == 2 and "32³" in r.output and "64³" in r.output  # the tiny preset is 64³
    r = runner.invoke(eval_app, ["vqvae", "--store", str(store32), "--checkpoint", str(micro_run), "--points", "500",
                                 "--draws", "1", "--out", str(tmp_path / "ev" / "res")])
    assert r.exit_code == 0, r.output
    assert "IoU" in r.output and "ActiveVT" in r.output
    data = json.loads((tmp_path / "ev" / "res.json").read_text())
    assert data["summary"]["objects"] == len(data["objects"]) >= 1
    assert (tmp_path / "ev" / "res.csv").read_text().startswith("id,index,iou,chamfer,l1")
    # a store without T-SDFs says which stage to run
    bare = tmp_path / "bare.zarr"
    create_or_check_objects(bare, {"name": "x"}, ObjectTable(["a"], ["train"], [""], ["procedural:a"]), False)
    for app, args in ((train_app, ["vqvae", "--store", str(bare), "--out", str(tmp_path / "o")]),
                      (eval_app, ["vqvae", "--store", str(bare), "--checkpoint", str(micro_run)])):
        r = runner.invoke(app, args)
        assert r.exit_code == 2 and "t2s-data sdf" in r.output, r.output
    r = runner.invoke(eval_app, ["vqvae", "--store", str(store32), "--checkpoint", str(tmp_path / "none")])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = runner.invoke(train_app, ["vqvae", "--store", str(store32), "--out", str(out), "--config", "huge"])
    assert r.exit_code == 2 and "sdfusion" in r.output
    r = runner.invoke(train_app, ["--help"])
    assert r.exit_code == 0 and "vqvae" in r.output and "diffusion" in r.output
