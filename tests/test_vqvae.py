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
is in docs/benchmarks.md (0.929 on the 5 val shapes after the default 250 steps; the issue's bar is 0.8)."""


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


def test_tiny_config_has_no_normalisation_and_starts_as_a_unit_gain_path():
    """tiny: no GroupNorm; convs std 1/√fan_in, residual branches start at zero (docs/models.md)."""
    from t2s_train.models.vqvae import ResnetBlock, VQVAE, get_preset

    torch.manual_seed(0)
    tiny = VQVAE(get_preset("tiny"))
    assert not any(isinstance(m, torch.nn.GroupNorm) for m in tiny.modules())
    blocks = [m for m in tiny.modules() if isinstance(m, ResnetBlock)]
    assert blocks and all(b.conv2.weight.abs().sum() == 0 for b in blocks)
    w = tiny.encoder.down[1][-1].conv.weight  # a stride-2 conv, fan-in 4·2·27
    assert w.std().item() == pytest.approx(1 / np.sqrt(w[0].numel()), rel=0.15)
    x = torch.from_numpy(_analytic_tsdfs(64)[:1])[:, None]
    with torch.no_grad():
        z = tiny.encode(x)
    assert 0.05 < z.std().item() < 20  # the signal neither vanishes nor explodes through the untrained encoder
    assert any(isinstance(m, torch.nn.GroupNorm) for m in VQVAE(get_preset("tiny", norm_groups=4)).modules())


def test_unnormalised_training_is_deterministic(store32, tmp_path):
    """Two seeded runs of the micro model without normalisation (as tiny): the same loss curve and weights."""
    from t2s_train.checkpoint import load_checkpoint
    from t2s_train.recipes.vqvae import TrainConfig, run

    kw = {"steps": 4, "batch_size": 2, "ckpt_every": 4, "val_every": 4, "log_every": 1, "dead_window": 2,
          "device": "cpu", "preview_objects": 1}
    runs = [tmp_path / "a", tmp_path / "b"]
    for out in runs:
        run(TrainConfig.for_preset("tiny", store32, out, model=dict(MICRO, norm_groups=0), **kw))
    assert _losses(runs[0]) == _losses(runs[1]) and len(_losses(runs[0])) == 4
    wa, wb = (load_checkpoint(r)["model"] for r in runs)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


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
    assert cfg.model["ch"] == 4 and cfg.lr == 2e-3 and tuple(cfg.betas) == (0.5, 0.9)
    assert cfg.augment and cfg.surface_weight == 4.0 and cfg.model["input_scale"] == 5.0
    assert cfg.sign_weight == 0.1 and TrainConfig.for_preset("tiny", c, c).model["norm_groups"] == 0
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


OVERFIT_STEPS = 120
"""Steps of the in-test overfit of two analytic 32³ T-SDFs on one torch thread (about 35 s; measured IoU
sphere 0.929, torus 0.927 after 120 steps with the current recipe: no GroupNorm, sign term)."""


def _analytic_tsdfs(R: int = 32) -> np.ndarray:
    """Sphere, box and torus T-SDFs (3, R, R, R) float32 on the [−1, 1]³ grid, truncated at ±0.2."""
    c = np.linspace(-1.0, 1.0, R)
    X, Y, Z = np.meshgrid(c, c, c, indexing="ij")
    sphere = np.sqrt(X ** 2 + Y ** 2 + Z ** 2) - 0.55
    q = np.abs(np.stack([X, Y, Z])) - np.array([0.6, 0.35, 0.45])[:, None, None, None]
    box = np.linalg.norm(np.maximum(q, 0), axis=0) + np.minimum(q.max(0), 0)
    torus = np.sqrt((np.sqrt(X ** 2 + Y ** 2) - 0.5) ** 2 + Z ** 2) - 0.22
    return np.clip(np.stack([sphere, box, torus]), -0.2, 0.2).astype(np.float32)


def test_tiny_recipe_overfits_analytic_shapes():
    """The tiny model (at 32³) and its training loss reconstruct a sphere and a torus (tube radius 3.4
    voxels) to IoU > 0.85 after a short overfit: a reconstruction-quality check without a store."""
    from t2s_train.metrics import occupancy_iou
    from t2s_train.models.vqvae import VQVAE
    from t2s_train.recipes.vqvae import TrainConfig, reconstruction_loss

    cfg = TrainConfig.for_preset("tiny", Path("unused.zarr"), Path("unused"), model={"resolution": 32, "n_embed": 64},
                                 steps=OVERFIT_STEPS, crop=0, augment=False)
    mcfg = cfg.model_config()
    x = torch.from_numpy(_analytic_tsdfs(32)[[0, 2]])[:, None].contiguous(memory_format=torch.channels_last_3d)
    voxel = 2 / 31
    # one torch thread: the reduction order (and so this short, chaotic run) then does not depend on
    # the machine's core count (2 threads gave torus IoU 0.69 at 100 steps where 1 thread gives 0.92)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = VQVAE(mcfg).to(memory_format=torch.channels_last_3d)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas))
    gen = torch.Generator().manual_seed(1)
    usage = torch.zeros(mcfg.n_embed, dtype=torch.int64)
    t0 = time.perf_counter()
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = cfg.lr_at(step)
        o = model(x)
        loss = reconstruction_loss(o["rec"], x, cfg, voxel) + o["codebook_loss"] + mcfg.beta * o["commitment_loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        usage += torch.bincount(o["codes"].flatten(), minlength=mcfg.n_embed)
        if (step + 1) % cfg.dead_window == 0:
            model.quantize.restart(usage == 0, o["z"], gen)
            usage.zero_()
    model.eval()
    with torch.no_grad():
        rec = model(x)["rec"][:, 0].numpy()
    torch.set_num_threads(threads)
    ious = [occupancy_iou(r, g) for r, g in zip(rec, x[:, 0].numpy())]
    print(f"overfit {cfg.steps} steps: IoU sphere/torus {ious} ({time.perf_counter() - t0:.0f} s)")
    assert min(ious) > 0.85, ious


def test_schedule_augmentation_and_crops():
    """Warm-up + cosine learning rate; flips/permutations and crops depend only on (seed, step)."""
    from dataclasses import replace

    from t2s_train.errors import ConfigError
    from t2s_train.recipes.vqvae import TrainConfig, reconstruction_loss, train_batch

    cfg = TrainConfig.for_preset("tiny", Path("s.zarr"), Path("o"), steps=120)
    lr = [cfg.lr_at(s) for s in range(cfg.steps)]
    assert lr[0] == pytest.approx(cfg.lr / cfg.warmup_steps) and lr[cfg.warmup_steps - 1] == pytest.approx(cfg.lr)
    assert all(a >= b for a, b in zip(lr[cfg.warmup_steps:], lr[cfg.warmup_steps + 1:]))  # cosine decays monotonically
    assert cfg.lr * cfg.lr_min_ratio <= lr[-1] < 0.1 * cfg.lr
    x = torch.from_numpy(_analytic_tsdfs(32))[:, None]
    a, b, c = (train_batch(x, cfg, s, 2 / 31, 4) for s in (7, 7, 8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    for u, v in zip(a, x):  # a permutation / mirror of the grid: the same values, rearranged
        assert torch.equal(u.flatten().sort().values, v.flatten().sort().values)
    cropped = train_batch(x, replace(cfg, crop=16), 3, 2 / 31, 4)
    assert cropped.shape == (3, 1, 16, 16, 16)
    assert ((cropped.flatten(1).abs() < 1.5 * 2 / 31).any(1)).all()  # centred near the surface
    # the surface band counts (1 + surface_weight) times: an error there costs more than the same one far away
    e = torch.zeros_like(x)
    near = x.abs() < 2 * 2 / 31
    far = ~near
    assert reconstruction_loss(x + 0.01 * near, x, cfg, 2 / 31) > reconstruction_loss(x + 0.01 * far, x, cfg, 2 / 31) * (
        near.sum() / far.sum()).item()
    assert reconstruction_loss(x + e, x, replace(cfg, sign_weight=0.0), 2 / 31) == 0
    # the sign term: BCE of sigmoid(−x̂ / scale) against the occupancy; log 2 for a zero field, ~0 for a
    # well-signed one, large where the sign is wrong; it adds sign_weight × that to the L1
    from t2s_train.recipes.vqvae import sign_loss

    h = 2 / 31
    assert sign_loss(torch.zeros_like(x), x, h).item() == pytest.approx(np.log(2), rel=1e-5)
    deep = x.abs() > 0.15
    assert sign_loss(x, x, h) < 0.2 * np.log(2)
    wrong = deep & (x < 0)
    flipped = torch.where(wrong, -x, x)  # the deep interior mis-signed: each such voxel costs ≥ its |logit| 0.15 / h
    assert sign_loss(flipped, x, h) - sign_loss(x, x, h) > 0.8 * wrong.float().mean().item() * 0.15 / h
    assert cfg.sign_weight > 0
    no_sign = replace(cfg, sign_weight=0.0)
    assert reconstruction_loss(flipped, x, cfg, h) == pytest.approx(
        (reconstruction_loss(flipped, x, no_sign, h) + cfg.sign_weight * sign_loss(flipped, x, cfg.sign_scale * h)).item())
    with pytest.raises(ConfigError, match="sign_weight"):
        replace(cfg, sign_weight=-1.0).validate()
    with pytest.raises(ConfigError, match="crop"):
        replace(cfg, crop=30).validate()
    with pytest.raises(ConfigError, match="lr-decay"):
        replace(cfg, lr_decay="step").validate()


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
    r = runner.invoke(train_app, ["vqvae", "--help"])
    for flag in ("--threads", "--lr", "--batch-size", "--surface-weight", "--surface-band", "--sign-weight", "--ch"):
        assert flag in r.output, flag


def test_cli_recipe_flags_reach_the_config(store64, tmp_path):
    """`t2s-train vqvae` with --threads and the recipe flags: one real step, the flags in config.json."""
    from t2s_train.cli import app as train_app

    out = tmp_path / "flags"
    threads = torch.get_num_threads()
    try:
        r = runner.invoke(train_app, ["vqvae", "--store", str(store64), "--out", str(out), "--device", "cpu",
                                      "--steps", "1", "--threads", "1", "--lr", "1e-3", "--batch-size", "1",
                                      "--surface-weight", "2", "--surface-band", "3", "--sign-weight", "0.2",
                                      "--sign-scale", "2", "--warmup-steps", "0", "--lr-decay", "constant", "--no-augment",
                                      "--ch", "4", "--n-embed", "64"])
        assert r.exit_code == 0, r.output
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["lr"], cfg["batch_size"], cfg["surface_weight"], cfg["surface_band"], cfg["sign_weight"],
            cfg["sign_scale"], cfg["warmup_steps"], cfg["lr_decay"], cfg["augment"]) == (1e-3, 1, 2.0, 3.0, 0.2, 2.0, 0,
                                                                                  "constant", False)
    assert cfg["model"]["ch"] == 4 and cfg["model"]["n_embed"] == 64 and (out / "step-000000001.ckpt").is_file()
    r = runner.invoke(train_app, ["--help"])
    assert r.exit_code == 0 and "vqvae" in r.output and "diffusion" in r.output
