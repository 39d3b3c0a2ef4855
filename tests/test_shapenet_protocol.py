"""pipelines/shapenet-touchsdf.toml end to end (issue 16, item 5): pokes → TouchCNN (poke) → poke charts →
contrastive poke encoder → T and TV diffusion on poke charts (initialised from it) → fusion decoder on the
predicted poke charts → reconstructions from the first 1 / 2 / 4 pokes → EMD per category → the report's
table in the paper's layout; on a ShapeNetCore.v2-layout fixture of simple meshes."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

PIPELINE = Path(__file__).parent.parent / "pipelines" / "shapenet-touchsdf.toml"
BOTTLE, MUG = "02876657", "03797390"


def _shapenet_fixture(root: Path) -> Path:
    """<root>/<synset>/<model_id>/models/model_normalized.obj: 2 categories × 3 simple closed meshes."""
    import trimesh

    meshes = {
        BOTTLE: {"b0": trimesh.creation.cylinder(0.12, 0.8, sections=24),
                 "b1": trimesh.creation.capsule(0.6, 0.15, count=[12, 12]),
                 "b2": trimesh.creation.cone(0.2, 0.7, sections=24)},
        MUG: {"m0": trimesh.creation.box((0.5, 0.5, 0.4)),
              "m1": trimesh.creation.cylinder(0.3, 0.35, sections=24),
              "m2": trimesh.creation.annulus(0.12, 0.3, 0.3, sections=24)},
    }
    for synset, objs in meshes.items():
        for mid, mesh in objs.items():
            d = root / synset / mid / "models"
            d.mkdir(parents=True)
            mesh.export(d / "model_normalized.obj")
    return root


TINY = {  # every step small: tiny presets, 4 pokes, a few optimiser steps, small views, few DDIM steps
    "model_config": "tiny", "vqvae_config": "tiny", "categories": "bottle,mug", "pokes": 4,
    "touches_low": 1, "touches_mid": 2, "touches_high": 4, "touchcnn_steps": 3, "vqvae_steps": 3,
    "contrastive_steps": 2, "diffusion_steps": 2, "fusion_steps": 2, "preview_objects": 0, "view_size": 32, "sample_steps": 3, "split": "all", "emd_points": 256, "device": "cpu",
}


@pytest.fixture(scope="module")
def protocol(tmp_path_factory, one_thread_module):
    from t2s_data.pipeline import load, run

    tmp = tmp_path_factory.mktemp("shapenet")
    root = _shapenet_fixture(tmp / "ShapeNetCore.v2")
    work = tmp / "w"
    p = load(PIPELINE, {**TINY, "root": str(root), "workdir": str(work)})
    res = run(p)
    assert res.failed is None, res.failed and res.failed.error
    return p, work


def test_the_pipeline_declares_the_poke_protocol():
    """The file's defaults: 20 pokes, TouchCNN and charts in poke mode, a contrastive poke encoder that
    initialises the T and TV diffusion on poke charts (up to 20 pokes), a fusion decoder on the predicted
    poke charts, reconstructions from 1 / 10 / 20 pokes through it, EMD at 2,048 points, report."""
    from t2s_data.pipeline import load

    p = load(PIPELINE, {"root": str(Path(__file__).parent), "workdir": "/nonexistent/w"})
    kinds = [s.kind.name for s in p.steps]
    assert kinds[:8] == ["sdf", "render-touch", "render-view", "train-touch-cnn", "charts", "train-vqvae",
                         "encode", "eval-vqvae"]
    touch, tcnn, charts = (p.steps[i].config for i in (1, 3, 4))
    assert (touch.mode, touch.pokes, tcnn.config.mode, charts.mode) == ("poke", 20, "poke", "poke")
    (cl,) = [s.config.config for s in p.steps if s.kind.name == "train-contrastive"]
    assert (cl.touch_mode, cl.modality, cl.max_grasps, cl.preset, cl.steps) == ("poke", "touch", 20, "paper", 50_000)
    diff = [s.config.config for s in p.steps if s.kind.name == "train-diffusion"]
    assert sorted(d.mode for d in diff) == ["T", "TV"]
    assert {(d.touch_mode, d.max_grasps, d.preset, d.steps) for d in diff} == {("poke", 20, "paper", 1_000_000)}
    assert {Path(d.touch_encoder) for d in diff} == {Path(cl.out)} and not any(d.finetune_encoder for d in diff)
    (fu,) = [s.config.config for s in p.steps if s.kind.name == "train-fusion"]
    assert (fu.touch_mode, fu.touch_points, fu.max_grasps, fu.preset, fu.steps) == ("poke", "charts", 20, "paper",
                                                                                    250_000)
    recon = [s.config for s in p.steps if s.kind.name == "reconstruct"]
    assert sorted((Path(c.diffusion).name, c.touches) for c in recon) == sorted(
        (f"diffusion-{m}", n) for m in ("T", "TV") for n in (1, 10, 20))
    assert all(c.touch_mode == "poke" and c.touch_points == "charts" and c.split == "test" for c in recon)
    assert {Path(c.fusion) for c in recon} == {Path(fu.out)}
    order = [s.kind.name for s in p.steps]  # every model is trained before what reads it
    assert order.index("train-contrastive") < order.index("train-diffusion")
    assert order.index("train-fusion") < order.index("reconstruct")
    emd = [s.config.metric for s in p.steps if s.kind.name == "eval-metric"]
    assert len(emd) == 6 and {(m.metric, m.points, m.frame) for m in emd} == {("emd", 2048, "canonical")}
    report = p.steps[-1].config
    assert kinds[-1] == "report" and len(report.emd) == 6 and report.emd_paper == "shapenet-touchsdf"


@pytest.mark.slow
def test_poke_protocol_runs_end_to_end_and_reports_emd_per_category(protocol):
    _, work = protocol
    import zarr

    g = zarr.open_group(str(work / "shapenet.zarr"), mode="r")
    assert g["charts_poke"].shape == (6, 4, 1, 25, 4) and "charts" not in g
    assert (g["status/charts-poke"][:] == 1).all()
    for mode in ("T", "TV"):
        for n in (1, 2, 4):
            rec = zarr.open_group(str(work / "recon" / f"{mode}-{n}.zarr"), mode="r")
            assert rec.attrs["touch_mode"] == "poke" and rec.attrs["method"] == f"touch2shape-{mode}-poke+fusion"
            assert rec.attrs["touch_points"] == "charts"  # the fusion decoder read points on the predicted charts
            assert rec.attrs["settings"]["actions_used"] == list(range(n))  # the first n pokes
            s = json.loads((work / "eval" / f"emd-{mode}-{n}" / "emd_summary.json").read_text())["summary"]
            assert s["objects"] == 6 and s["points"] == 256
            assert set(s["per_category"]) == {BOTTLE, MUG}
            for c in (BOTTLE, MUG):
                assert s["per_category"][c]["count"] == 3
                assert math.isfinite(s["per_category"][c]["mean"]) and s["per_category"][c]["mean"] > 0
    text = (work / "report" / "index.md").read_text()
    assert "## EMD per category and number of touches" in text
    rows = {m.group(1): m.group(2) for m in re.finditer(r"^\| ([a-z]+ \(\d{8}\)|\*\*Average\*\*) \|(.*)\|$",
                                                         text, re.M)}
    # the paper's six categories and their average; ours where this run has objects
    assert set(rows) == {f"{n} ({c})" for n, c in (("bottle", BOTTLE), ("mug", MUG), ("bowl", "02880940"),
                                                   ("camera", "02942699"), ("guitar", "03467517"),
                                                   ("jar", "03593526"))} | {"**Average**"}
    # columns: touches 1, 2, 4 (ours) and 10, 20 (the paper's), each TouchSDF / T / TV (paper) + t2s T / TV
    header = next(line for line in text.splitlines() if line.startswith("| Category |"))
    assert header.count("|") - 2 == 5 * 5
    for label, cells in rows.items():
        vals = [c.strip() for c in cells.split("|")]
        assert len(vals) == 25
        ours = [x for k in (0, 1, 2) for x in vals[5 * k + 3: 5 * k + 5]]  # touches 1, 2, 4: t2s T, t2s TV
        if label.startswith(("bottle", "mug", "**Average")):
            assert all(math.isfinite(float(v)) and float(v) > 0 for v in ours), (label, ours)
        else:
            assert set(ours) == {"—"}, (label, ours)  # no object of that category here
        assert vals[5 * 3 + 3] == vals[5 * 4 + 3] == "—"  # we ran no 10 / 20 touches here
        assert vals[5 * 1] == "—"  # the paper has no 2-touch column
    # the paper's numbers beside ours: bottle, 1 touch (TouchSDF 0.113, T 0.110, TV 0.036); average at 20 touches
    assert [v.strip() for v in rows[f"bottle ({BOTTLE})"].split("|")][:3] == ["0.113", "0.110", "0.036"]
    assert [v.strip() for v in rows["**Average**"].split("|")][20:23] == ["0.081", "0.053", "0.042"]
    # the average row of ours is the mean of the two category means
    s = json.loads((work / "eval" / "emd-T-1" / "emd_summary.json").read_text())["summary"]
    want = np.mean([s["per_category"][c]["mean"] for c in (BOTTLE, MUG)])
    assert float(rows["**Average**"].split("|")[3]) == pytest.approx(want, rel=5e-3)


@pytest.mark.slow
def test_the_pipeline_trains_the_poke_encoder_and_fusion_that_the_models_use(protocol):
    """The file's contrastive step trains on poke charts and its touch encoder is the T and TV diffusion's
    (loaded, then fixed: bit-identical after their steps); the fusion step trained on points of the predicted
    poke charts, and every reconstruction was decoded by it."""
    _, work = protocol
    import torch
    import zarr

    from t2s_train.runs import load_run

    cl = load_run(work / "contrastive-poke")
    assert cl.payload["touch_mode"] == "poke" and cl.payload["fingers"] == 1
    for mode in ("T", "TV"):
        diff = load_run(work / f"diffusion-{mode}")
        assert Path(diff.payload["touch_encoder"]).resolve() == (work / "contrastive-poke").resolve()
        for k, v in cl.model.touch.state_dict().items():
            assert torch.equal(diff.model.encoders["touch"].state_dict()[k], v), (mode, k)
    fu = load_run(work / "fusion-poke")
    assert (fu.payload["touch_mode"], fu.payload["touch_points"]) == ("poke", "charts")
    for mode in ("T", "TV"):
        rec = zarr.open_group(str(work / "recon" / f"{mode}-4.zarr"), mode="r")
        assert Path(rec.attrs["settings"]["fusion"]).resolve() == (work / "fusion-poke").resolve()


@pytest.mark.slow
def test_poke_conditioning_reaches_the_model(protocol):
    """The held-out loss of the T and TV diffusion differs between the first poke and the first 4, and the
    DDIM sample from the same noise moves: the poke charts reach the model through their tokens."""
    _, work = protocol
    import torch
    import zarr

    from t2s_train.diffusion_eval import condition_losses
    from t2s_train.inference import Touch2ShapePipeline

    g = zarr.open_group(str(work / "shapenet.zarr"), mode="r")
    rows = [0, 3]  # one object of each category
    for mode in ("T", "TV"):
        pipe = Touch2ShapePipeline.from_runs(work / f"diffusion-{mode}", decoder=False)
        assert pipe.touch_mode == "poke" and pipe.charts_array == "charts_poke" and pipe.max_grasps == 4
        assert pipe.fingers == 1
        one = condition_losses(pipe.diffusion, pipe.scheduler, g, rows, grasps=1, draws=2)
        four = condition_losses(pipe.diffusion, pipe.scheduler, g, rows, grasps=4, draws=2)
        assert np.isfinite(one).all() and np.isfinite(four).all()
        assert np.abs(one - four).max() > 1e-6 * np.abs(one).max(), (mode, one, four)
        charts = np.asarray(g["charts_poke"][0:1])
        view = np.asarray(g["view/rgb"][0:1]) if mode == "TV" else None
        z1 = pipe(charts=charts, view=view, actions=[0], steps=2, seed=5, decode=False).latents
        z4 = pipe(charts=charts, view=view, actions=[0, 1, 2, 3], steps=2, seed=5, decode=False).latents
        assert float((z1 - z4).abs().max()) > 1e-6 * float(z1.abs().max())
        with pytest.raises(Exception, match="at most 4"):
            pipe(charts=charts, view=view, actions=[0, 1, 2, 3, 0], steps=1, decode=False)
        assert torch.isfinite(z1).all()
    # t2s-reconstruct reads the diffusion's touch mode and refuses another one, and fusion with pokes
    from t2s_train.errors import ConfigError
    from t2s_train.reconstruct import ReconstructConfig, run

    store, diff = work / "shapenet.zarr", work / "diffusion-T"
    with pytest.raises(ConfigError, match="trained on poke touches"):
        run(ReconstructConfig(store, diff, work / "refused.zarr", touch_mode="grasp", touches=1))
    assert not (work / "refused.zarr").exists()


MICRO_UNET = {"model_channels": 8, "ch_mult": [1, 2], "num_res_blocks": 1, "attention_ds": [2], "num_heads": 2,
              "context_dim": 16, "norm_groups": 4}


def test_poke_contrastive_encoder_initialises_a_poke_diffusion(protocol, tmp_path):
    """`t2s-train contrastive --touch-mode poke`: queries from `charts_poke` (one chart per poke); the run
    records its touch mode, its touch encoder initialises a poke diffusion (and stays fixed there), a grasp
    run on a store without grasp charts names the missing array."""
    _, work = protocol
    import torch

    from t2s_train.checkpoint import load_checkpoint
    from t2s_train.errors import StoreError
    from t2s_train.recipes.contrastive import ContrastiveTrainConfig, run as run_cl
    from t2s_train.recipes.diffusion import DiffusionTrainConfig, run as run_diff
    from t2s_train.runs import load_run

    store, vq = work / "shapenet.zarr", work / "vqvae"

    def cl_cfg(out, **kw):
        return ContrastiveTrainConfig.for_preset(
            "tiny", store, out, vq, steps=3, batch_size=2, ckpt_every=3, val_every=3, log_every=1, device="cpu",
            max_grasps=4, touch={"width": 4, "dim": 16}, latent={"width": 4, "levels": 1, "dim": 16},
            moco={"proj_dim": 8, "queue_size": 4}, **kw)

    res = run_cl(cl_cfg(tmp_path / "cl", touch_mode="poke"))
    ck = load_checkpoint(res.checkpoint)
    assert res.step == 3 and ck["touch_mode"] == "poke" and ck["fingers"] == 1 and ck["actions"] == 4
    assert np.isfinite(res.metrics["loss"])
    with pytest.raises(StoreError, match="charts"):
        run_cl(cl_cfg(tmp_path / "cl-grasp"))  # the store has `charts_poke` only
    d = DiffusionTrainConfig.for_preset("tiny", store, tmp_path / "d", vq, mode="T", touch_mode="poke", max_grasps=4,
                                        steps=2, batch_size=2, ckpt_every=2, device="cpu", unet=MICRO_UNET,
                                        touch={"width": 4}, touch_encoder=tmp_path / "cl", lr=1e-2)
    assert run_diff(d).step == 2
    cl, diff = load_run(tmp_path / "cl").model, load_run(tmp_path / "d").model
    assert diff.touch_mode == "poke"
    for k, v in cl.touch.state_dict().items():  # loaded, and fixed while the diffusion trained
        assert torch.equal(diff.encoders["touch"].state_dict()[k], v), k


def test_poke_fusion_decoder_trains_and_reconstructs_poke_diffusions(protocol, tmp_path):
    """`t2s-train fusion --touch-mode poke` voxelises points on the predicted poke charts; `t2s-reconstruct
    --fusion` takes it for a poke diffusion and refuses a decoder of another touch mode (before writing)."""
    _, work = protocol
    import zarr

    from t2s_train.checkpoint import load_checkpoint, save_checkpoint
    from t2s_train.data import FusionDataset
    from t2s_train.errors import ConfigError, StoreError
    from t2s_train.recipes.fusion import FusionTrainConfig, run as run_fusion
    from t2s_train.reconstruct import ReconstructConfig, run

    store, vq = work / "shapenet.zarr", work / "vqvae"
    ds = FusionDataset(store, "all", touch_mode="poke")
    assert ds.actions == 4 and ds[0]["touch"].shape == (4, 1, 25, 4) and len(ds) == 6
    with pytest.raises(StoreError, match="charts"):
        FusionDataset(store, "all")  # grasp charts: the store has pokes only

    def cfg(out, **kw):
        return FusionTrainConfig.for_preset("tiny", store, out, vq, steps=2, batch_size=2, max_grasps=4,
                                            ckpt_every=2, val_every=2, device="cpu", **kw)

    res = run_fusion(cfg(tmp_path / "fu", touch_mode="poke"))
    assert res.step == 2 and load_checkpoint(res.checkpoint)["touch_mode"] == "poke"
    assert np.isfinite(res.metrics.get("val_l1", np.nan)) or not len(FusionDataset(store, "val", touch_mode="poke"))
    rec = run(ReconstructConfig(store, work / "diffusion-T", tmp_path / "r.zarr", fusion=tmp_path / "fu", touches=2,
                                steps=2, limit=2, previews=0, device="cpu", split="all"))
    g = zarr.open_group(str(rec.out), mode="r")
    assert rec.objects == 2 and g.attrs["method"] == "touch2shape-T-poke+fusion" and g.attrs["touch_mode"] == "poke"
    assert np.isfinite(np.asarray(g["sdf"][:])).all()  # (models of 2-3 steps may decode no surface: "empty mesh")
    assert all(e == "" or e.startswith("empty mesh") for e in g["errors/reconstruct"][:])
    # a decoder trained on grasps (its checkpoint says so) is refused for a poke reconstruction
    ck = load_checkpoint(res.checkpoint)
    (tmp_path / "fu-grasp").mkdir()
    save_checkpoint(tmp_path / "fu-grasp" / res.checkpoint.name, {**ck, "touch_mode": "grasp"})
    for f in ("config.json", "run.json"):
        if (tmp_path / "fu" / f).exists():
            (tmp_path / "fu-grasp" / f).write_text((tmp_path / "fu" / f).read_text())
    with pytest.raises(ConfigError, match="trained on grasp touches.*--touch-mode poke"):
        run(ReconstructConfig(store, work / "diffusion-T", tmp_path / "no.zarr", fusion=tmp_path / "fu-grasp",
                              touches=1, device="cpu", split="all"))
    assert not (tmp_path / "no.zarr").exists()
