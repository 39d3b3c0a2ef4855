"""The diffusion does its job (issue 15's two defects), CPU, seconds: on 6 synthetic shapes with a VQ-VAE
of their own, a few hundred steps of `t2s-train diffusion`'s recipe with the CPU (``tiny``) preset's
schedule and conditioning (a test-size UNet) make

(a) the condition matter: the loss with each object's own grasps < 0.8 × the loss with the null
    condition, and another object's grasps a higher loss than its own;
(b) sampling work: DDIM samples from noise have the spread of the training latents (std within
    20 %) and decode to training shapes (median IoU ≥ 0.7 with the nearest; mostly their own).

The same run with the paper's schedule and conditioning (ε-prediction, √ᾱ_999 = 0.068, leading
timesteps, tokens only by cross-attention) fails both: the comparison shows what the CPU preset's
options are for (docs/models.md, "Making the diffusion use its condition").
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from shapes import grid, iou, latent_store, surface_charts, train_vqvae, tsdf


pytestmark = pytest.mark.usefixtures("one_thread_module")

ACTIONS, FINGERS = 8, 2
SHAPES = [  # (kind, centre, radius or half extents): pairwise occupancy IoU ≤ 0.5
    ("sphere", np.array([0.0, 0.0, 0.0]), np.full(3, 0.42)),
    ("sphere", np.array([0.1, -0.1, 0.05]), np.full(3, 0.68)),
    ("box", np.array([0.0, 0.0, 0.0]), np.array([0.65, 0.6, 0.28])),
    ("box", np.array([0.0, 0.0, 0.0]), np.array([0.28, 0.3, 0.68])),
    ("sphere", np.array([-0.35, 0.3, -0.3]), np.full(3, 0.4)),
    ("box", np.array([0.25, -0.2, 0.2]), np.array([0.45, 0.45, 0.45])),
]
N_OBJ = len(SHAPES)
VQ_STEPS = 200  # 150 left the thin box at IoU 0.49 on another CPU (0.5 needed below); 200: 0.82-0.92
UNET = {"model_channels": 16, "ch_mult": [1, 2], "num_res_blocks": 1, "attention_ds": [1, 2], "num_heads": 1,
        "context_dim": 32, "norm_groups": 8}  # the tiny preset's context_norm, pooled_context and query_pos stay
PAPER_WAY = {"schedule": {"prediction": "eps", "zero_terminal_snr": False, "timestep_spacing": "leading"},
             "unet": {**UNET, "context_norm": False, "pooled_context": False, "query_pos": False}}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("learns"))


def make_world(tmp: Path):
    """(store, vq run folder, VQ-VAE, decoded training latents): 6 spheres / boxes at 16³, latents 3 × 8³,
    charts on their surfaces."""
    from t2s_data.store import OK, ensure_stage_arrays

    rng = np.random.default_rng(0)
    shapes = SHAPES
    sdf = np.stack([tsdf(*s, grid()) for s in shapes])
    vq = train_vqvae(sdf, steps=VQ_STEPS, n_embed=512)
    ck = tmp / "vq" / f"step-{VQ_STEPS:09d}.ckpt"
    store = tmp / "s.zarr"
    g, lat = latent_store(store, sdf, vq, ck, ["train"] * N_OBJ)
    charts = np.stack([surface_charts(s, ACTIONS, FINGERS, rng) for s in shapes])
    g.create_array("charts", shape=charts.shape, dtype="float32", chunks=(1,) + charts.shape[1:])[:] = charts
    ensure_stage_arrays(g, "charts", N_OBJ)
    g["status/charts"][:] = OK
    from t2s_train.inference import decode_with

    with torch.no_grad():
        decoded = decode_with(vq, torch.from_numpy(lat)).numpy()  # the shapes the training latents stand for
    rec = [iou(decoded[i], sdf[i]) for i in range(N_OBJ)]
    print("VQ-VAE reconstruction IoU", np.round(rec, 3))
    assert min(rec) > 0.5  # a sanity check: samples are compared with these decodings
    return store, ck.parent, vq, decoded


def _train(world, out: Path, steps: int = 300, **kw):
    from t2s_train.recipes.diffusion import DiffusionTrainConfig, run
    from t2s_train.runs import load_run

    store, vq_dir, _, _ = world
    kw = {"unet": UNET, "batch_size": N_OBJ, "lr": 2e-3, "touch": {"width": 8}, "max_grasps": 5, **kw}
    t0 = time.perf_counter()
    run(DiffusionTrainConfig.for_preset("tiny", store, out, vq_dir, mode="T", steps=steps, ckpt_every=steps,
                                        log_every=steps, preview_objects=0, device="cpu", **kw))
    print(f"{out.name}: {steps} steps in {time.perf_counter() - t0:.1f} s")
    return load_run(out)


def _condition_losses(run, world) -> dict[str, np.ndarray]:
    from t2s_train.diffusion_eval import condition_losses

    store = world[0]
    own = condition_losses(run.model, run.scheduler, store, range(N_OBJ), grasps=5, draws=32)
    other = condition_losses(run.model, run.scheduler, store, range(N_OBJ), grasps=5, draws=32,
                             condition_of=[(i + 1) % N_OBJ for i in range(N_OBJ)])
    null = condition_losses(run.model, run.scheduler, store, range(N_OBJ), grasps=None, draws=32)
    return {"own": own, "other": other, "null": null}


def _samples(run, world):
    """(std of the samples / std of the train latents, IoU of each sample's decoding with its own training
    shape, IoU with the nearest training shape); a training shape = the decoding of its latent."""
    import zarr

    from t2s_train.inference import decode_with, sample, touch_condition

    store, _, vq, shapes = world
    g = zarr.open_group(str(store), mode="r")
    cond = {"touch": np.stack([touch_condition(np.asarray(g["charts"][i]), [0, 1, 2], run.model.token_cfg["max_grasps"])
                               for i in range(N_OBJ)])}
    z = sample(run.model, run.scheduler, cond, steps=25, seed=0)
    lat = torch.from_numpy(np.asarray(g["latent"][:]))
    spread = float(z.flatten(1).std(1).mean() / lat.flatten(1).std(1).mean())
    with torch.no_grad():
        dec = decode_with(vq, z).numpy()
    ious = np.array([[iou(dec[i], shapes[j]) for j in range(N_OBJ)] for i in range(N_OBJ)])
    return spread, np.diag(ious), ious.max(1)


@pytest.fixture(scope="module")
def learnt(world, tmp_path_factory):
    return _train(world, tmp_path_factory.mktemp("runs") / "cpu-preset")


def test_condition_is_used(learnt, world):
    t0 = time.perf_counter()
    L = _condition_losses(learnt, world)
    print({k: np.round(v, 4).tolist() for k, v in L.items()}, f"{time.perf_counter() - t0:.1f} s")
    assert L["own"].mean() < 0.8 * L["null"].mean(), L
    assert L["other"].mean() > L["own"].mean(), L
    assert (L["other"] > L["own"]).sum() >= N_OBJ - 1, L  # per object, not only on average


def test_samples_have_the_data_spread_and_shapes(learnt, world):
    spread, own_iou, best_iou = _samples(learnt, world)
    print(f"spread {spread:.3f}, IoU with own shape {np.round(own_iou, 2)}, with nearest {np.round(best_iou, 2)}")
    assert 0.8 <= spread <= 1.2, spread
    # each sample is one of the training shapes, not a blend: measured (300 steps) the worst of six
    # decodes at IoU 0.64–0.70, the others at 0.71–0.88, so the typical one is held to 0.7
    assert np.median(best_iou) >= 0.7 and best_iou.min() >= 0.5, best_iou
    assert own_iou.mean() >= 0.6, own_iou  # and mostly the shape of its own condition


def test_paper_schedule_and_conditioning_show_both_defects(world, tmp_path):
    """The same budget with the paper's settings: the condition is ignored (a) and samples miss (b)."""
    run = _train(world, tmp_path / "paper-way", **PAPER_WAY)
    L = _condition_losses(run, world)
    spread, own_iou, best_iou = _samples(run, world)
    print({k: np.round(v, 4).tolist() for k, v in L.items()}, spread, own_iou, best_iou)
    assert L["own"].mean() > 0.9 * L["null"].mean(), L
    assert own_iou.mean() < 0.5, own_iou


def test_eval_condition_cli_measures_the_same_losses(learnt, world, tmp_path):
    """`t2s-eval condition` (the protocol's eval-condition step) reports the losses of diffusion_eval on
    the same draws, the ratio to the null condition and the other-object check, and writes its files."""
    import csv
    import json

    from typer.testing import CliRunner

    from t2s_train.eval_cli import app

    out = tmp_path / "cond"
    r = CliRunner().invoke(app, ["condition", "--store", str(world[0]), "--diffusion", str(learnt.path.parent),
                                 "--split", "train", "--grasps", "0,5", "--actions", "first", "--draws", "32",
                                 "--device", "cpu", "--out", str(out)])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "condition_summary.json").read_text())
    L = _condition_losses(learnt, world)
    np.testing.assert_allclose(s["mean"]["grasps_5"], L["own"].mean(), rtol=1e-5)
    np.testing.assert_allclose(s["mean"]["null"], L["null"].mean(), rtol=1e-5)
    np.testing.assert_allclose(s["mean"]["other"], L["other"].mean(), rtol=1e-5)
    assert s["objects"] == N_OBJ and s["ratio_to_null"]["grasps_5"] < 0.8, s
    assert s["objects_other_above_own"] >= N_OBJ - 1, s
    rows = list(csv.DictReader(open(out / "condition.csv")))
    assert len(rows) == N_OBJ and {"grasps_0", "grasps_5", "null", "other"} <= set(rows[0])
    assert (out / "condition.png").stat().st_size > 10_000
    bad = CliRunner().invoke(app, ["condition", "--store", str(world[0]), "--diffusion", str(learnt.path.parent),
                                   "--split", "train", "--grasps", "9"])
    assert bad.exit_code != 0 and "at most 5" in bad.output, bad.output

    # the pipeline step of the protocol and the report's section: the same numbers; a rerun skips
    from t2s_data.pipeline import load, run

    import shutil

    import zarr

    store = tmp_path / "s.zarr"  # a copy that names its stages, as a store written by t2s-data does
    shutil.copytree(world[0], store)
    g = zarr.open_group(str(store), mode="r+")
    g.attrs["stages"] = {"sdf": {}, "encode": {}, "charts": {}}
    f = tmp_path / "c.toml"
    f.write_text(CONDITION_PIPELINE.format(store=store, run=learnt.path.parent, w=tmp_path / "w"))
    assert [o.action for o in run(load(f)).outcomes] == ["ran", "ran"]
    s2 = json.loads((tmp_path / "w/cond/condition_summary.json").read_text())
    np.testing.assert_allclose(s2["mean"]["grasps_5"], L["own"].mean(), rtol=1e-5)
    text = (tmp_path / "w/report/index.md").read_text()
    row = next(ln for ln in text.splitlines() if ln.startswith("| `cond` |"))
    assert f"5: {s2['mean']['grasps_5']:.4g} ({s2['ratio_to_null']['grasps_5']:.3f})" in row, row
    assert "](condition-0-cond.png)" in text and (tmp_path / "w/report/condition-0-cond.png").exists()
    assert [o.action for o in run(load(f)).outcomes] == ["skipped", "skipped"]


CONDITION_PIPELINE = """\
[vars]
workdir = "{w}"

[[step]]
stage = "eval-condition"
store = "{store}"
diffusion = "{run}"
split = "train"
grasps = [0, 5]
actions = "first"
draws = 32
device = "cpu"
out = "cond"

[[step]]
stage = "report"
store = "{store}"
out = "report"
previews = 0
gallery = 0
condition = ["cond"]
"""
