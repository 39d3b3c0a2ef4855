"""Contrastive encoder, view variant (the ablation's "V + CL"): MoCo with the diffusion's ViewTokenizer as
the query encoder, checkpoints / resume, old touch configs, init_view_encoder into the diffusion's view tokens.

The stores are the micro synthetic ones of tests/test_reconstruct.py (6 spheres, 4 train); here their
`view/rgb` is replaced by each sphere's silhouette (the occupancy of its T-SDF projected along z),
so the view says which object it is.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from test_reconstruct import FINGERS, MICRO_LATENT, MICRO_MOCO, MICRO_TOUCH, MICRO_UNET, _make_store

MICRO_VIEW = {"width": 4, "stages": 2, "image_size": 32, "token_grid": 2, "dim": MICRO_UNET["context_dim"]}
LATENT_SHAPE = (3, 8, 8, 8)


pytestmark = pytest.mark.usefixtures("one_thread_module")


def _silhouette_views(store: Path) -> None:
    """view/rgb[i] = the silhouette of object i's T-SDF (occupancy projected along z), 64 × 64, white on black."""
    from t2s_data.store import open_store

    g = open_store(store, "r+")
    occ = (np.asarray(g["sdf"][:]) < 0).any(axis=3)  # (N, 16, 16)
    rgb = np.kron(occ, np.ones((4, 4), bool))[..., None].repeat(3, -1).astype(np.uint8) * 255
    g["view/rgb"][:] = rgb


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    d = tmp_path_factory.mktemp("clview")
    store = _make_store(d / "s.zarr", d / "vq")
    _silhouette_views(store)
    return {"dir": d, "vq": d / "vq", "store": store}


def _cfg(env, out, steps, modality="view", **kw):
    from t2s_train.recipes.contrastive import ContrastiveTrainConfig

    kw = {"batch_size": 4, "ckpt_every": 10, "val_every": 10, "log_every": 1, "device": "cpu", "max_grasps": 3,
          "lr": 3e-3, **kw}
    kw["moco"] = {**MICRO_MOCO, **kw.get("moco", {})}
    enc = {"view": MICRO_VIEW} if modality == "view" else {"touch": MICRO_TOUCH}
    return ContrastiveTrainConfig.for_preset("tiny", env["store"], out, env["vq"], steps=steps, latent=MICRO_LATENT,
                                             modality=modality, **enc, **kw)


@pytest.fixture(scope="module")
def view_run(env):
    """A view run trained 30 steps in two calls (1 step, then resumed to 30)."""
    from t2s_train.recipes.contrastive import run

    out = env["dir"] / "cl-view"
    r1 = run(_cfg(env, out, 1, ckpt_every=1))
    r2 = run(_cfg(env, out, 30))
    assert r1.step == 1 and r2.resumed_from == 1 and r2.step == 30
    assert list(out.glob("preview-step-*.png"))  # every run writes preview PNGs (README)
    return out


@pytest.fixture(scope="module")
def touch_run(env):
    from t2s_train.recipes.contrastive import run

    out = env["dir"] / "cl-touch"
    run(_cfg(env, out, 2, modality="touch"))
    return out


def _in_batch(path, store) -> tuple[float, float]:
    """(cross-entropy, top-1) of the view queries of all train objects against their latent keys (no queue)."""
    from t2s_train.data import ChartLatentDataset
    from t2s_train.runs import load_run

    m = load_run(path).model
    ds = ChartLatentDataset(store, "train", "view")
    items = [ds[i] for i in range(len(ds))]
    with torch.no_grad():
        q = m.query(torch.stack([it["view"] for it in items]))
        k = m.encode_latent(torch.stack([it["latent"] for it in items]), normalize=True)
        s = q @ k.t()
        target = torch.arange(len(items))
        return (float(torch.nn.functional.cross_entropy(s / m.config.temperature, target)),
                float((s.argmax(1) == target).float().mean()))


# ------------------------------------------------------------------------------------------ model
def test_view_moco_model_config_and_old_touch_configs():
    from t2s_train.models.contrastive import MoCoConfig, TouchShapeMoCo
    from t2s_train.models.view_tokens import ViewTokenizer

    latent = {**MICRO_LATENT, "in_channels": 3, "latent_size": 8}
    torch.manual_seed(0)
    m = TouchShapeMoCo(MoCoConfig.from_dict({**MICRO_MOCO, "modality": "view", "view": MICRO_VIEW, "latent": latent}))
    assert isinstance(m.view, ViewTokenizer) and isinstance(m.view_k, ViewTokenizer) and not hasattr(m, "touch")
    assert m.model_config()["modality"] == "view" and "touch" not in m.model_config()
    keys = set(m.state_dict())
    assert "queue_view" in keys and not any(k.startswith("touch") for k in keys)
    again = TouchShapeMoCo.from_config(m.model_config())
    assert again.modality == "view" and again.model_config() == m.model_config()
    again.load_state_dict(m.state_dict())
    rgb = torch.randint(0, 256, (3, 64, 64, 3), dtype=torch.uint8)
    out = m.loss(rgb, torch.randn(3, *LATENT_SHAPE), torch.tensor([0, 1, 2]))
    assert torch.isfinite(out["loss"]) and {"loss_view", "loss_latent", "acc"} <= set(out)
    out["loss"].backward()
    assert m.view.stem[0].weight.grad is not None and m.latent.head[0].weight.grad is not None
    assert all(p.grad is None for mod in m.momentum_modules() for p in mod.parameters())
    with pytest.raises(ValueError, match="view"):
        m.query_touch(torch.zeros(1, 2, 25, 4))
    # a model config without `modality` (every checkpoint before the view variant) is a touch model
    touch = TouchShapeMoCo.from_config({**MICRO_MOCO, "touch": MICRO_TOUCH, "latent": latent})
    assert touch.modality == "touch" and "modality" not in touch.model_config()
    assert {"touch.pe.weight", "touch_proj_k.0.weight", "queue_touch"} <= set(touch.state_dict())


def test_old_config_json_loads_as_touch(tmp_path):
    from t2s_train.recipes.contrastive import ContrastiveTrainConfig

    new = ContrastiveTrainConfig.for_preset("tiny", tmp_path / "s", tmp_path / "o", tmp_path / "v")
    assert new.modality == "touch" and new.view == {} and new.touch
    old = {k: v for k, v in new.to_dict().items() if k not in ("modality", "view")}  # a config.json of before
    (tmp_path / "config.json").write_text(json.dumps(old))
    loaded = ContrastiveTrainConfig.load(tmp_path)
    assert loaded.modality == "touch" and loaded.identity() == new.identity()  # so old runs resume
    view = ContrastiveTrainConfig.for_preset("tiny", tmp_path / "s", tmp_path / "o", tmp_path / "v", modality="view")
    # the view encoder is the tiny diffusion's view tokens (TOKEN_PRESETS), dim = the tiny UNet's context
    assert view.touch == {} and view.view == {"width": 8, "stages": 3, "image_size": 128, "token_grid": 4, "dim": 64}
    from t2s_train.errors import ConfigError

    with pytest.raises(ConfigError, match="modality"):
        ContrastiveTrainConfig.for_preset("tiny", tmp_path / "s", tmp_path / "o", tmp_path / "v", modality="sound")


# ------------------------------------------------------------------------------------------ recipe
def test_view_training_learns_and_logs(env, view_run):
    from t2s_train.data import ChartLatentDataset
    from t2s_train.recipes.contrastive import retrieval_top1
    from t2s_train.runs import load_run

    first_loss, first_top1 = _in_batch(view_run / "step-000000001.ckpt", env["store"])
    last_loss, last_top1 = _in_batch(view_run, env["store"])
    assert np.isfinite(first_loss) and last_loss < 0.8 * first_loss, (first_loss, last_loss)
    assert last_top1 > 0.25, (first_top1, last_top1)  # 4 train objects: chance 0.25
    run_ = load_run(view_run)
    m, payload = run_.model, run_.payload
    top1, chance = retrieval_top1(m, ChartLatentDataset(env["store"], "train", "view"), 3)
    assert chance == 0.25 and top1 > chance
    assert payload["modality"] == "view" and payload["latent_shape"] == list(LATENT_SHAPE)
    import csv

    with open(view_run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 30 and all(r["loss_view"] and not r["loss_touch"] for r in rows)
    assert all(np.isfinite(float(r["loss"])) for r in rows)
    assert rows[9]["val_top1"] == "nan" and rows[8]["val_top1"] == ""  # validated at step 10; one val object: nan


def test_view_checkpoint_round_trip_and_resume_equals_uninterrupted(env, tmp_path):
    from t2s_train.checkpoint import load_checkpoint
    from t2s_train.recipes.contrastive import run
    from t2s_train.runs import load_run

    a = run(_cfg(env, tmp_path / "a", 6, ckpt_every=6))
    run(_cfg(env, tmp_path / "b", 3, ckpt_every=3))
    b = run(_cfg(env, tmp_path / "b", 6, ckpt_every=3))
    assert b.resumed_from == 3 and b.step == 6
    ca, cb = load_checkpoint(a.checkpoint), load_checkpoint(b.checkpoint)
    assert ca["model"].keys() == cb["model"].keys()
    for k in ca["model"]:
        assert torch.equal(ca["model"][k], cb["model"][k]), k
    assert a.metrics["loss"] == b.metrics["loss"]
    run_ = load_run(tmp_path / "a")
    m, payload = run_.model, run_.payload
    assert m.modality == "view" and m.model_config() == ca["model_config"]
    for k, v in m.state_dict().items():
        assert torch.equal(v, ca["model"][k]), k
    again = run(_cfg(env, tmp_path / "a", 6, ckpt_every=6))  # nothing left to do: the stored metrics come back
    assert again.step == again.resumed_from == 6
    from t2s_train.errors import ConfigError

    with pytest.raises(ConfigError, match="another config"):  # a touch run into a view run's folder
        run(_cfg(env, tmp_path / "a", 6, modality="touch"))


def test_view_modality_needs_view_rgb(env, tmp_path):
    from typer.testing import CliRunner

    from t2s_train.cli import app
    from t2s_train.errors import StoreError
    from t2s_train.recipes.contrastive import run

    store = _make_store(tmp_path / "noview.zarr", env["vq"])
    shutil.rmtree(store / "view" / "rgb")
    with pytest.raises(StoreError, match=f"t2s-data render-view --store {store}"):
        run(_cfg({**env, "store": store}, tmp_path / "o", 1))
    r = CliRunner().invoke(app, ["contrastive", "--store", str(store), "--vqvae", str(env["vq"]), "--modality", "view",
                                 "--out", str(tmp_path / "cli"), "--device", "cpu", "--threads", "1"])
    assert r.exit_code == 2 and "t2s-data render-view" in r.output, r.output
    r = CliRunner().invoke(app, ["contrastive", "--store", str(store), "--vqvae", str(env["vq"]), "--modality", "x",
                                 "--out", str(tmp_path / "cli")])
    assert r.exit_code == 2 and "--modality" in r.output, r.output


# ------------------------------------------------------------------------------------------ init
def test_view_encoder_initialises_diffusion_and_mismatches_are_refused(env, view_run, touch_run, tmp_path):
    from t2s_train.errors import CheckpointError, ConfigError
    from t2s_train.encoders import init_touch_encoder, init_view_encoder
    from t2s_train.runs import load_run
    from t2s_train.recipes.diffusion import DiffusionTrainConfig, build_model

    def model(mode="V", **kw):
        cfg = DiffusionTrainConfig.for_preset("tiny", env["store"], tmp_path / "d", env["vq"], mode=mode,
                                              unet=MICRO_UNET, max_grasps=3, touch={"width": 4},
                                              view={**MICRO_VIEW, **kw})
        return build_model(cfg, {"fingers": FINGERS, "actions": 6}, LATENT_SHAPE, 1.0)

    sha = load_run(view_run).payload["latent_sha256"]
    for mode in ("V", "TV"):
        d = model(mode)
        before = {k: v.clone() for k, v in d.encoders["view"].state_dict().items()}
        assert Path(init_view_encoder(d, view_run, LATENT_SHAPE, sha)).parent == view_run
        cl = load_run(view_run).model
        for k, v in cl.view.state_dict().items():
            assert torch.equal(d.encoders["view"].state_dict()[k], v), k
        assert any(not torch.equal(before[k], v) for k, v in d.encoders["view"].state_dict().items())
    d = model()
    with pytest.raises(CheckpointError, match="contrastive touch encoder.*--modality view"):
        init_view_encoder(d, touch_run, LATENT_SHAPE)
    with pytest.raises(CheckpointError, match="contrastive view encoder.*--modality touch"):
        init_touch_encoder(model("TV"), view_run, LATENT_SHAPE, FINGERS)
    with pytest.raises(ConfigError, match="view condition"):
        init_view_encoder(model("T"), view_run, LATENT_SHAPE)
    with pytest.raises(ConfigError, match="differs"):
        init_view_encoder(model(width=8), view_run, LATENT_SHAPE)
    with pytest.raises(CheckpointError, match="latents"):
        init_view_encoder(d, view_run, (3, 4, 4, 4))
    with pytest.raises(CheckpointError, match="another VQ-VAE"):
        init_view_encoder(d, view_run, LATENT_SHAPE, "0" * 64)
    with pytest.raises(CheckpointError, match="t2s-train contrastive"):
        init_view_encoder(d, tmp_path / "missing", LATENT_SHAPE)


# ------------------------------------------------------------------------------------------ ablation
def test_ablation_v_cl_row(env, tmp_path):
    """V + CL = a contrastive view run (out/cl-view) + diffusion --mode V whose view tokens start from it."""
    from t2s_train.ablation import AblationConfig, run
    from test_reconstruct import MICRO_VIEW as DIFF_VIEW

    cfg = AblationConfig(env["store"], env["vq"], tmp_path / "abl", touches=1, split="test", diffusion_steps=1,
                         cl_steps=2, sample_steps=2, device="cpu", rows=("V + CL",),
                         diffusion={"unet": MICRO_UNET, "view": DIFF_VIEW, "batch_size": 2, "max_grasps": 3},
                         contrastive={"touch": MICRO_TOUCH, "latent": MICRO_LATENT, "moco": MICRO_MOCO,
                                      "batch_size": 4, "max_grasps": 3},
                         metric={"frame": "canonical", "units": "l2", "points": 200, "draws": 1})
    (row,) = run(cfg, log=lambda s: None)
    assert row["row"] == "V + CL" and row["mode"] == "V" and row["cl"] is True
    from t2s_train.runs import load_run
    from t2s_train.recipes.diffusion import DiffusionTrainConfig

    assert row["status"] == "ok" and row["objects"] == 1, row
    assert load_run(tmp_path / "abl" / "cl-view").model.modality == "view"
    assert Path(DiffusionTrainConfig.load(tmp_path / "abl" / "diff-v-cl").view_encoder) == tmp_path / "abl" / "cl-view"
