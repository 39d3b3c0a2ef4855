"""Hybrid touch conditioning (LDM's concat + cross-attention): the spatial touch grid and the model option."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from test_diffusion import FINGERS, _cfg, store, vq  # noqa: F401  (synthetic latent store, VQ-VAE stand-in)
from t2s_train import charts as C
from t2s_train.models.touch_grid import SPATIAL_CHANNELS, chart_normals, latent_coords, tangent_normals, touch_grid


pytestmark = pytest.mark.usefixtures("one_thread_module")


def _chart_at(centre, rot, status=2.0, scale=3.1):
    """A flat template chart (25, 4) at canonical ``centre`` with sensor axes ``rot`` (columns)."""
    xyz = C.chart_to_world(np.zeros((25, 3)), np.asarray(centre, float), np.asarray(rot, float), scale)
    return np.concatenate([xyz, np.full((25, 1), status)], axis=1).astype(np.float32)


def _cell_centre(j, size=16, R=64):
    """Canonical coordinate of latent cell j's centre: T-SDF node 4j + 1.5."""
    f = R // size
    return -1.0 + (f * j + (f - 1) / 2) * 2.0 / (R - 1)


def test_chart_lands_in_its_latent_cell_with_the_outward_normal():
    # cell (11, 4, 8); the sensor looks along −x (its +z, towards the object, is −x): outward normal +x
    centre = [_cell_centre(11), _cell_centre(4), _cell_centre(8)]
    rot = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], float)  # columns: sensor x = +z, y = +y, z = −x
    assert np.linalg.det(rot) == pytest.approx(1.0)
    ch = torch.from_numpy(_chart_at(centre, rot))
    assert torch.allclose(latent_coords(torch.tensor(centre), 16, 64), torch.tensor([11.0, 4.0, 8.0]), atol=1e-5)
    assert torch.allclose(chart_normals(ch), torch.tensor([1.0, 0, 0]), atol=1e-5)  # away from the origin
    assert torch.allclose(tangent_normals(ch), torch.tensor([1.0, 0, 0]), atol=1e-5)  # template order: outward
    charts = torch.zeros(1, 3, 25, 4)
    charts[0, 1] = ch  # slots 0 and 2 missing
    g = touch_grid(charts, 16, 64)
    assert g.shape == (1, SPATIAL_CHANNELS, 16, 16, 16)
    occ = g[0, 0]
    assert occ.argmax() == np.ravel_multi_index((11, 4, 8), (16, 16, 16))
    assert float(occ.sum()) == pytest.approx(1.0, abs=1e-4)  # mass 1 per chart
    assert float(occ[11, 4, 8]) > 0.5  # a 17 mm chart (0.05 canonical units) spreads little
    # normal × occupancy; where one chart is, the normal channels are n · occ
    assert torch.allclose(g[0, 1:4], torch.tensor([1.0, 0, 0])[:, None, None, None] * occ, atol=1e-5)
    assert float(g[0, 4].abs().sum()) == 0.0  # no free-space mark from a touching chart
    # a no-touch chart marks free space only
    g2 = touch_grid(torch.from_numpy(_chart_at(centre, rot, status=1.0))[None, None], 16, 64)
    assert float(g2[0, :4].abs().sum()) == 0.0 and g2[0, 4].argmax() == occ.argmax()


def test_zero_charts_give_a_zero_grid_and_overlaps_clip():
    assert float(touch_grid(torch.zeros(2, 7, 25, 4)).abs().sum()) == 0.0
    ch = torch.from_numpy(_chart_at([0.3, 0.0, 0.0], np.eye(3)[:, [1, 2, 0]]))
    g = touch_grid(ch.expand(1, 5, 25, 4).contiguous())
    assert float(g[0, 0].max()) <= 1.0 + 1e-6 and float(g[0, 1:4].norm(dim=0).max()) <= 1.0 + 1e-5
    with pytest.raises(ValueError, match="charts must be"):
        touch_grid(torch.zeros(2, 25, 4))


def test_hybrid_trains_round_trips_and_drops(store, vq, tmp_path):  # noqa: F811
    from t2s_train.diffusion import DDIMScheduler
    from t2s_train.data import LatentDataset
    from t2s_train.inference import sample, touch_condition
    from t2s_train.models.latent_diffusion import Condition
    from t2s_train.recipes.diffusion import DiffusionTrainConfig, run
    from t2s_train.runs import load_run

    out = tmp_path / "hy"
    res = run(_cfg(store, out, vq, mode="T", steps=4, ckpt_every=4, conditioning="hybrid"))
    assert res.step == 4
    assert DiffusionTrainConfig.load(out).conditioning == "hybrid"
    d = load_run(out)
    model, sched, payload = d.model, d.scheduler, d.payload
    mc = payload["model_config"]
    assert mc["conditioning"] == "hybrid" and mc["spatial"] == {"channels": SPATIAL_CHANNELS, "resolution": 32}
    assert mc["unet"]["in_channels"] == 3 + SPATIAL_CHANNELS and mc["unet"]["out_channels"] == 3
    ds = LatentDataset(store, "train", ("touch",))
    charts = np.stack([np.asarray(ds[i]["touch"]) for i in range(2)])
    cond = {"touch": np.stack([touch_condition(c, [0, 2], 3) for c in charts])}
    ctx = model.context({"touch": torch.from_numpy(cond["touch"])})
    assert isinstance(ctx, Condition) and ctx.spatial.shape == (2, SPATIAL_CHANNELS, 8, 8, 8)
    assert float(ctx.spatial[:, 0].sum()) > 0
    assert len(ctx.repeat_interleave(3)) == 6 and torch.equal(ctx.repeat_interleave(3)[3:6].spatial[0], ctx.spatial[1])
    z = sample(model, sched, cond, steps=4, guidance=2.0, seed=1)
    # reload: same weights, same samples
    d2 = load_run(out)
    model2, sched2 = d2.model, d2.scheduler
    assert torch.equal(z, sample(model2, sched2, cond, steps=4, guidance=2.0, seed=1))
    # the condition matters: a zero grid (the null) changes ε
    x, t = torch.randn(2, 3, 8, 8, 8), torch.tensor([500, 500])
    with torch.no_grad():
        e_c = model(x, t, ctx)
        e_no_grid = model(x, t, Condition(ctx.tokens, torch.zeros_like(ctx.spatial)))
        # dropped rows get the null condition: null tokens and a zero grid, = context None
        drop = torch.tensor([True, False])
        e_drop = model(x, t, ctx, drop)
        e_null = model(x, t, None)
    assert not torch.allclose(e_c, e_no_grid)
    assert torch.allclose(e_drop[0], e_null[0], atol=1e-6) and torch.allclose(e_drop[1], e_c[1], atol=1e-6)
    with pytest.raises(ValueError, match="spatial grid"):
        model(x, t, ctx.tokens)
    assert sample(model, sched, None, n=1, steps=2).shape == (1, 3, 8, 8, 8)
    assert isinstance(sched, DDIMScheduler)


def test_tv_modality_dropout_zeroes_the_touch_grid(store, vq, tmp_path):  # noqa: F811
    from t2s_train.data import LatentDataset
    from t2s_train.models.latent_diffusion import build_model

    cfg = _cfg(store, tmp_path / "tv", vq, mode="TV", conditioning="hybrid")
    ds = LatentDataset(store, "train", ("touch", "view"))
    model = build_model(cfg, ds.info, ds.latent_shape, 1.0)
    w = model.unet.conv_in.weight.detach()
    assert w.shape[1] == 3 + SPATIAL_CHANNELS and float(w[:, 3:].abs().sum()) == 0.0  # the grid starts ignored
    assert float(w[:, :3].abs().sum()) > 0
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    L_t = 3 * FINGERS
    seen_drop = seen_keep = False
    for k in range(6):
        ctx = model.context({n: batch[n] for n in ("touch", "view")}, train=True,
                            generator=torch.Generator().manual_seed(k), p_modality=0.7)
        touch_zero = ctx.tokens[:, :L_t].abs().flatten(1).amax(1) == 0
        grid_zero = ctx.spatial.abs().flatten(1).amax(1) == 0
        assert torch.equal(touch_zero, grid_zero)
        seen_drop |= bool(touch_zero.any())
        seen_keep |= bool((~touch_zero).any())
    assert seen_drop and seen_keep


def test_old_config_builds_cross_attention_only(store, vq, tmp_path):  # noqa: F811
    from t2s_train.errors import ConfigError
    from t2s_train.models.latent_diffusion import LatentDiffusion
    from t2s_train.recipes.diffusion import DiffusionTrainConfig, run
    from t2s_train.runs import load_run

    cfg = _cfg(store, tmp_path / "old", vq, mode="T", steps=1, ckpt_every=1)
    d = cfg.to_dict()
    d.pop("conditioning")
    assert DiffusionTrainConfig.from_dict(d).conditioning == "crossattn"
    run(cfg)
    d = load_run(tmp_path / "old")
    model, payload = d.model, d.payload
    assert "conditioning" not in payload["model_config"] and model.conditioning == "crossattn"
    assert model.spatial_channels == 0 and model.unet.config.in_channels == 3
    rebuilt = LatentDiffusion.from_config(payload["model_config"])
    assert rebuilt.conditioning == "crossattn"
    x, t = torch.randn(1, 3, 8, 8, 8), torch.tensor([10])
    with torch.no_grad():  # a cross-attention model still takes bare tokens
        assert model(x, t, model.unet.null(1)).shape == x.shape
    with pytest.raises(ConfigError, match="hybrid"):
        _cfg(store, tmp_path / "v", vq, mode="V", conditioning="hybrid").validate()
    with pytest.raises(ConfigError, match="conditioning"):
        _cfg(store, tmp_path / "v", vq, mode="T", conditioning="concat").validate()


def test_cli_options(store, vq, tmp_path):  # noqa: F811
    from typer.testing import CliRunner

    from t2s_train.cli import app
    from t2s_train.recipes.diffusion import DiffusionTrainConfig

    r = CliRunner().invoke(app, ["diffusion", "--store", str(store), "--vqvae", str(vq), "--mode", "T",
                                 "--out", str(tmp_path / "cli"), "--steps", "1", "--batch-size", "1",
                                 "--device", "cpu", "--max-grasps", "2", "--conditioning", "hybrid",
                                 "--threads", "1"])
    assert r.exit_code == 0, r.output
    c = DiffusionTrainConfig.load(tmp_path / "cli")
    assert c.conditioning == "hybrid" and c.max_grasps == 2
