"""Issue 6 reconstruction: MoCo contrastive encoder (Eq. 3), touch-shape fusion (Eq. 4), t2s-reconstruct."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

N_OBJ, R, ACTIONS, FINGERS, K_PTS = 6, 16, 6, 2, 16
MICRO_UNET = {"model_channels": 8, "ch_mult": [1, 2], "num_res_blocks": 1, "attention_ds": [2], "num_heads": 2,
              "context_dim": 16, "norm_groups": 4}
MICRO_TOUCH = {"width": 4, "dim": 16}
MICRO_LATENT = {"width": 4, "levels": 1, "dim": 16}
MICRO_MOCO = {"proj_dim": 8, "queue_size": 8}
MICRO_VIEW = {"width": 4, "stages": 2, "image_size": 32, "token_grid": 2}


pytestmark = pytest.mark.usefixtures("one_thread_module")


# ------------------------------------------------------------------------------------------ fixtures
def _sphere_points(rng, c, r, n):
    d = rng.normal(size=(n, 3))
    return c + r * d / np.linalg.norm(d, axis=1, keepdims=True)


def _make_store(path: Path, vq_dir: Path, charts: bool = True, fingers: int = FINGERS, points: bool = True) -> Path:
    """A t2s store of N_OBJ spheres: 16³ T-SDFs, latents of a micro VQ-VAE (saved in vq_dir), charts, and
    (``points``) the ground-truth touch points and status of `touch/grasp`."""
    from t2s_data.store import OK, ObjectTable, create_or_check_objects, ensure_stage_arrays
    from t2s_train.checkpoint import save_checkpoint, sha256_file
    from t2s_train.models.vqvae import VQVAE, get_preset

    ids = [f"obj{i}" for i in range(N_OBJ)]
    split = ["train"] * (N_OBJ - 2) + ["val", "test"]
    g = create_or_check_objects(path, {"name": "synthetic"}, ObjectTable(ids, split, ["x"] * N_OBJ, ["s"] * N_OBJ),
                                force=False)
    rng = np.random.default_rng(0)
    h = 2.0 / (R - 1)
    ax = -1 + h * np.arange(R)
    X = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1)
    centres = rng.uniform(-0.2, 0.2, (N_OBJ, 3))
    radii = np.linspace(0.35, 0.7, N_OBJ)
    sdf = np.clip(np.linalg.norm(X[None] - centres[:, None, None, None], axis=-1) - radii[:, None, None, None],
                  -0.2, 0.2).astype(np.float32)
    a = g.create_array("sdf", shape=sdf.shape, dtype="float32", chunks=(1, R, R, R))
    a[:] = sdf
    a.attrs.update({"grid_origin": [-1.0, -1.0, -1.0], "voxel_size": h})
    ensure_stage_arrays(g, "sdf", N_OBJ)
    g["status/sdf"][:] = OK

    vq_dir.mkdir(parents=True, exist_ok=True)
    ck = vq_dir / "step-000000001.ckpt"
    if not ck.is_file():
        torch.manual_seed(0)
        cfg = get_preset("tiny", resolution=R, ch_mult=(1, 2), n_embed=64)
        save_checkpoint(ck, {"model_name": "vqvae", "model_config": cfg.to_dict(), "model": VQVAE(cfg).state_dict()})
    from t2s_train.runs import load_run

    vq = load_run(ck, kind="vqvae").model
    with torch.no_grad():
        lat = vq.encode(torch.from_numpy(sdf)[:, None]).numpy()
    la = g.create_array("latent", shape=lat.shape, dtype="float32", chunks=(1,) + lat.shape[1:])
    la[:] = lat
    la.attrs.update({"checkpoint_sha256": sha256_file(ck), "checkpoint": str(ck)})
    ensure_stage_arrays(g, "encode", N_OBJ)
    g["status/encode"][:] = OK

    pts = np.zeros((N_OBJ, ACTIONS, fingers, K_PTS, 3), np.float32)
    st = np.full((N_OBJ, ACTIONS, fingers), 2, np.uint8)
    st[:, 1, 0] = 1  # no touch
    ch = np.zeros((N_OBJ, ACTIONS, fingers, 25, 4), np.float32)
    for i in range(N_OBJ):
        for a_ in range(ACTIONS):
            for f in range(fingers):
                c = _sphere_points(rng, centres[i], radii[i], 1)[0]
                pts[i, a_, f] = c + 0.02 * rng.normal(size=(K_PTS, 3))
                ch[i, a_, f, :, :3] = c + 0.02 * rng.normal(size=(25, 3))
                ch[i, a_, f, :, 3] = 2.0
    pts[st != 2] = 0
    ch[:, 1, 0] = 0
    if points:
        g.create_array("touch/grasp/points", shape=pts.shape, dtype="float32", chunks=(1,) + pts.shape[1:])[:] = pts
        g.create_array("touch/grasp/status", shape=st.shape, dtype="uint8", chunks=(1,) + st.shape[1:])[:] = st
        ensure_stage_arrays(g, "touch-grasp", N_OBJ)
        g["status/touch-grasp"][:] = OK
    g.create_array("view/rgb", shape=(N_OBJ, 64, 64, 3), dtype="uint8", chunks=(1, 64, 64, 3))[:] = \
        rng.integers(0, 256, (N_OBJ, 64, 64, 3), dtype=np.uint8)
    ensure_stage_arrays(g, "view", N_OBJ)
    g["status/view"][:] = OK
    if charts:
        g.create_array("charts", shape=ch.shape, dtype="float32", chunks=(1,) + ch.shape[1:])[:] = ch
        ensure_stage_arrays(g, "charts", N_OBJ)
        g["status/charts"][:] = OK
    return path


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    d = tmp_path_factory.mktemp("recon")
    return {"dir": d, "vq": d / "vq", "store": _make_store(d / "s.zarr", d / "vq")}


def _cl_cfg(env, out, steps, **kw):
    from t2s_train.recipes.contrastive import ContrastiveTrainConfig

    kw = {"batch_size": 4, "ckpt_every": 10, "val_every": 10, "log_every": 1, "device": "cpu", "max_grasps": 3,
          "lr": 3e-3, **kw}
    kw["moco"] = {**MICRO_MOCO, **kw.get("moco", {})}
    return ContrastiveTrainConfig.for_preset("tiny", env["store"], out, env["vq"], steps=steps, touch=MICRO_TOUCH,
                                             latent=MICRO_LATENT, **kw)


@pytest.fixture(scope="module")
def cl_run(env):
    from t2s_train.recipes.contrastive import run

    out = env["dir"] / "cl"
    r1 = run(_cl_cfg(env, out, 1, ckpt_every=1))
    r2 = run(_cl_cfg(env, out, 40))
    assert r1.step == 1 and r2.resumed_from == 1 and r2.step == 40
    return out


# ------------------------------------------------------------------------------------------ MoCo
def _moco(**kw):
    from t2s_train.models.contrastive import MoCoConfig, TouchShapeMoCo

    latent = {**MICRO_LATENT, "in_channels": 3, "latent_size": 8}
    return TouchShapeMoCo(MoCoConfig.from_dict({**MICRO_MOCO, "momentum": 0.9, "touch": MICRO_TOUCH,
                                                "latent": latent, **kw}))


def test_moco_queue_and_momentum_mechanics():
    torch.manual_seed(0)
    m = _moco(queue_size=5)
    charts = torch.randn(3, 4, 25, 4) * 0.1
    lat = torch.randn(3, 3, 8, 8, 8)
    with torch.no_grad():
        for p in m.latent.parameters():
            p.add_(1.0)  # online ≠ momentum copy
    before = [p.clone() for p in m.latent_k.parameters()]
    online = [p.clone() for p in m.latent.parameters()]
    out = m.loss(charts, lat, torch.tensor([0, 1, 2]))
    for b, o, k in zip(before, online, m.latent_k.parameters()):
        assert torch.allclose(k, 0.9 * b + 0.1 * o, atol=1e-6)  # θ_k ← m θ_k + (1 − m) θ
        assert not k.requires_grad
    assert int(m.queue_ptr) == 3 and m.queue_ids[:3].tolist() == [0, 1, 2] and m.queue_ids[3:].tolist() == [-1, -1]
    with torch.no_grad():
        k = torch.nn.functional.normalize(m.latent_proj_k(m.latent_k(lat * m.latent_scale)), dim=-1)
    # the enqueued keys are those of the momentum encoder before this step's second update: unit vectors
    assert torch.allclose(m.queue_latent[:, :3].norm(dim=0), torch.ones(3), atol=1e-5)
    m.loss(charts, lat, torch.tensor([3, 4, 5]))
    assert int(m.queue_ptr) == 1 and m.queue_ids.tolist() == [5, 1, 2, 3, 4]  # ring buffer wraps
    assert torch.isfinite(out["loss"]) and k.shape == (3, 8)
    # same-object queue entries are masked out of the negatives
    q = m.query_touch(charts)
    _, logits = m._info_nce(q, q.detach(), m.queue_latent, torch.tensor([1, 2, 9]))
    assert torch.isinf(logits[0, 1 + 1]) and torch.isinf(logits[1, 1 + 2]) and torch.isfinite(logits[2]).all()
    # only the online encoders are optimised
    out["loss"].backward()
    assert m.touch.pe.weight.grad is not None and m.latent.head[0].weight.grad is not None
    assert all(p.grad is None for mod in m.momentum_modules() for p in mod.parameters())


def _in_batch_loss(path, store) -> float:
    """Cross-entropy of touch queries against the latent keys of all train objects (fixed grasps, no queue)."""
    from t2s_train.models.touch_tokens import select_grasps
    from t2s_train.data import ChartLatentDataset
    from t2s_train.runs import load_run

    m = load_run(path).model
    ds = ChartLatentDataset(store, "train")
    items = [ds[i] for i in range(len(ds))]
    ch = select_grasps(torch.stack([it["touch"] for it in items]), 3, torch.Generator().manual_seed(1),
                       counts=torch.full((len(items),), 3))
    with torch.no_grad():
        q = m.query_touch(ch)
        k = m.encode_latent(torch.stack([it["latent"] for it in items]), normalize=True)
        return float(torch.nn.functional.cross_entropy(q @ k.t() / m.config.temperature, torch.arange(len(items))))


def test_contrastive_training_reduces_loss_and_resumes(env, cl_run):
    from t2s_train.recipes.contrastive import encode_latent
    from t2s_train.runs import load_run

    first = _in_batch_loss(cl_run / "step-000000001.ckpt", env["store"])
    last = _in_batch_loss(cl_run, env["store"])
    assert last < 0.8 * first, (first, last)
    rows = (cl_run / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("step,") and len(rows) == 41
    run_ = load_run(cl_run)
    m, payload = run_.model, run_.payload
    assert payload["latent_shape"] == [3, 8, 8, 8] and payload["fingers"] == FINGERS
    f = encode_latent(cl_run, torch.zeros(2, 3, 8, 8, 8))
    assert f.shape == (2, MICRO_LATENT["dim"]) and torch.isfinite(f).all()


def test_touch_encoder_initialises_diffusion_and_mismatches_are_refused(env, cl_run, tmp_path):
    from t2s_train.checkpoint import load_checkpoint
    from t2s_train.errors import CheckpointError, ConfigError
    from t2s_train.encoders import init_touch_encoder
    from t2s_train.runs import load_run
    from t2s_train.recipes.diffusion import DiffusionTrainConfig, build_model, run

    def dcfg(out, **kw):
        kw = {"batch_size": 2, "ckpt_every": 1, "device": "cpu", "max_grasps": 3, "steps": 1, "touch": {"width": 4},
              **kw}
        return DiffusionTrainConfig.for_preset("tiny", env["store"], out, env["vq"], unet=MICRO_UNET, **kw)

    info = {"fingers": FINGERS, "actions": ACTIONS}
    model = build_model(dcfg(tmp_path / "x", mode="T"), info, (3, 8, 8, 8), 1.0)
    init_touch_encoder(model, cl_run, (3, 8, 8, 8), FINGERS)
    cl = load_run(cl_run).model
    for k, v in cl.touch.state_dict().items():
        assert torch.equal(model.encoders["touch"].state_dict()[k], v), k
    with pytest.raises(CheckpointError, match="latents"):
        init_touch_encoder(model, cl_run, (3, 4, 4, 4), FINGERS)
    with pytest.raises(CheckpointError, match="fingers"):
        init_touch_encoder(model, cl_run, (3, 8, 8, 8), FINGERS + 1)
    poke = build_model(dcfg(tmp_path / "p", mode="T", touch_mode="poke"), info, (3, 8, 8, 8), 1.0)
    with pytest.raises(CheckpointError, match="trained on grasp touches.*--touch-mode poke"):
        init_touch_encoder(poke, cl_run, (3, 8, 8, 8), FINGERS)  # a grasp encoder for a poke diffusion
    wide = build_model(dcfg(tmp_path / "y", mode="T", touch={"width": 8}), info, (3, 8, 8, 8), 1.0)
    with pytest.raises(ConfigError, match="differs"):
        init_touch_encoder(wide, cl_run, (3, 8, 8, 8), FINGERS)
    with pytest.raises(ConfigError, match="--touch-encoder"):
        run(dcfg(tmp_path / "v", mode="V", touch_encoder=cl_run))
    with pytest.raises(Exception, match="t2s-train contrastive"):
        run(dcfg(tmp_path / "m", mode="T", touch_encoder=tmp_path / "missing"))
    # through the recipe: the run records it and trains from it, the encoder fixed (the paper's Fig. 2)
    res = run(dcfg(tmp_path / "t", mode="T", touch_encoder=cl_run, steps=3, lr=1e-2))
    assert res.step == 3 and load_checkpoint(res.checkpoint)["touch_encoder"] == str(cl_run)
    trained = load_run(tmp_path / "t").model
    for k, v in cl.touch.state_dict().items():  # bit-identical after 3 steps
        assert torch.equal(trained.encoders["touch"].state_dict()[k], v), k
    first = load_checkpoint(tmp_path / "t" / "step-000000001.ckpt")["model"]
    assert not torch.equal(first["unet.conv_out.weight"], trained.state_dict()["unet.conv_out.weight"])  # UNet trains
    tuned = run(dcfg(tmp_path / "f", mode="T", touch_encoder=cl_run, steps=3, lr=1e-2, finetune_encoder=True))
    assert tuned.step == 3
    moved = load_run(tmp_path / "f").model.encoders["touch"].state_dict()
    assert any(not torch.equal(moved[k], v) for k, v in cl.touch.state_dict().items())  # --finetune-encoder
    # the CPU protocol's ablation row T + CL: the touch grid beside the contrastive tokens, EMA with warm-up, bf16
    hyb = run(dcfg(tmp_path / "h", mode="T", touch_encoder=cl_run, steps=3, conditioning="hybrid", ema=0.999,
                   ema_warmup=True, precision="bf16"))
    ck = load_checkpoint(hyb.checkpoint)
    assert hyb.step == 3 and ck["touch_encoder"] == str(cl_run) and "ema" in ck
    for k, v in cl.touch.state_dict().items():  # the EMA of a fixed encoder is the encoder
        torch.testing.assert_close(ck["ema"][f"encoders.touch.{k}"].float(), v.float())


def test_contrastive_names_missing_latents(tmp_path, env):
    from t2s_data.store import ObjectTable, create_or_check_objects
    from t2s_train.errors import StoreError
    from t2s_train.recipes.contrastive import run

    bare = tmp_path / "bare.zarr"
    create_or_check_objects(bare, {"name": "x"}, ObjectTable(["a"], ["train"], ["x"], ["s"]), force=False)
    with pytest.raises(StoreError, match="t2s-data encode"):
        run(_cl_cfg({**env, "store": bare}, tmp_path / "o", 1))


# ------------------------------------------------------------------------------------------ fusion
def test_eq4_block_is_the_formula_written_out():
    """Eq. 4 on random tensors against the formula evaluated element by element:
    M(c, k, j, i) = λ · F₃ᵉ(c, k, j, i) · exp(F₁ᵈ(c, k, j, i)) / Σ_c′ exp(F₁ᵈ(c′, k, j, i)); the block returns F₁ᵈ + M."""
    import math

    from t2s_train.models.fusion import Eq4Fusion

    rng = np.random.default_rng(4)
    B, C, D, H, W = 2, 5, 3, 4, 2
    fd = 3.0 * rng.normal(size=(B, C, D, H, W))  # decoder feature F₁ᵈ (large values: the softmax is not flat)
    fe = rng.normal(size=(B, C, D, H, W))  # touch-voxel encoder feature F₃ᵉ
    lam = 0.7
    want = np.empty_like(fd)
    for b in range(B):
        for c in range(C):
            for k in range(D):
                for j in range(H):
                    for i in range(W):
                        den = sum(math.exp(fd[b, c2, k, j, i]) for c2 in range(C))
                        want[b, c, k, j, i] = lam * fe[b, c, k, j, i] * math.exp(fd[b, c, k, j, i]) / den
    f = Eq4Fusion(C).double()
    assert isinstance(f.lam, torch.nn.Parameter) and float(f.lam.detach()) == 0.0
    assert list(dict(f.named_parameters())) == ["lam"]  # λ is the block's only parameter
    d, e = torch.from_numpy(fd), torch.from_numpy(fe)
    assert torch.equal(f(d, e), d)  # λ = 0: the decoder feature unchanged
    with torch.no_grad():
        f.lam.fill_(lam)
    np.testing.assert_allclose(f.fusion_feature(d, e).detach().numpy(), want, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(f(d, e).detach().numpy(), fd + want, rtol=1e-12, atol=1e-14)
    d.requires_grad_(True)
    e.requires_grad_(True)
    f(d, e).square().sum().backward()
    assert f.lam.grad != 0 and e.grad.abs().sum() > 0 and d.grad is not None


def test_fusion_decoder_adds_m_at_every_level_and_voxelisation():
    from t2s_train.errors import CheckpointError
    from t2s_train.models.fusion import (
        Eq4Fusion,
        FusionDecoder,
        level_shapes,
        voxelize_points,
    )
    from t2s_train.models.vqvae import VQVAE, get_preset

    occ = voxelize_points(np.array([[-1, -1, -1], [1, 1, 1], [0.01, 0, 0], [3, 0, 0]]), 5)
    assert occ.sum() == 3 and occ[0, 0, 0] == occ[4, 4, 4] == occ[2, 2, 2] == 1

    cfg = get_preset("tiny", resolution=R, ch_mult=(1, 2), n_embed=64)
    assert level_shapes(cfg) == [(8, 8), (8, 16)]
    vq = VQVAE(cfg).eval()
    fd = FusionDecoder.from_vqvae(vq).eval()
    assert fd.model_config()["fusion"]["block"] == "eq4" and all(isinstance(f, Eq4Fusion) for f in fd.fuse)
    z = torch.randn(2, *cfg.latent_shape)
    occ = (torch.rand(2, 1, R, R, R) < 0.05).float()
    with torch.no_grad():
        assert torch.allclose(fd(z, occ), vq.decode(z), atol=1e-5)  # starts as the VQ-VAE decoder
    feats = fd.voxel_encoder(occ)
    assert [tuple(x.shape[1:]) for x in feats] == [(8, 8, 8, 8), (8, 16, 16, 16)]
    # where M enters: added to the decoder feature at the input of each decoder level
    with torch.no_grad():
        for k, f in enumerate(fd.fuse):
            f.lam.fill_(0.5 + k)
        dec = fd.decoder
        h = dec.mid(dec.conv_in(fd.post_quant_conv(fd.quantize.lookup(fd.quantize.codes(z)))))
        for k, level in enumerate(dec.up):
            h = level(h + (0.5 + k) * feats[k] * torch.softmax(h, dim=1))
        want = dec.conv_out(torch.nn.functional.silu(dec.norm_out(h))) / cfg.input_scale
        torch.testing.assert_close(fd(z, occ), want)
        assert not torch.allclose(fd(z, occ), vq.decode(z), atol=1e-4)
    with pytest.raises(ValueError, match="latent"):
        fd(torch.randn(1, 3, 4, 4, 4), occ[:1])

    # a checkpoint of the earlier softmax gate (its model_config has no `block`) is refused by name
    again = FusionDecoder.from_config(fd.model_config())
    again.load_state_dict(fd.state_dict())
    with pytest.raises(CheckpointError, match="softmax-gate.*t2s-train fusion"):
        FusionDecoder.from_config({**fd.model_config(), "fusion": {"width": 8}})


def test_chart_points_sample_the_valid_charts_deterministically():
    from t2s_data.charts import chart_points, faces, template
    from t2s_train.data import points_of
    from t2s_train.errors import ConfigError

    A, F = 4, 3
    charts = np.zeros((A, F, 25, 4), np.float32)
    rng = np.random.default_rng(1)
    for a in range(A):
        for f in range(F):
            charts[a, f, :, :3] = template() * 10 + rng.normal(size=3)  # flat charts, z = the shift
            charts[a, f, :, 3] = 2
    charts[1, 0, :, :3], charts[1, 0, :, 3] = 0.3, 1  # no touch: every vertex at the sensor
    charts[2, 2] = 0  # no intersection
    p = chart_points(charts, [0, 1, 2], per_chart=50)
    assert p.shape == ((3 + 2 + 2) * 50, 3) and p.dtype == np.float32  # 7 valid charts among the 9
    np.testing.assert_array_equal(p, chart_points(charts, [0, 1, 2], per_chart=50))  # deterministic
    # a chart's points do not depend on the other actions asked, and lie on that chart's triangles
    q = chart_points(charts, [2], per_chart=50)
    np.testing.assert_array_equal(q, p[-100:])
    for k, f in enumerate((0, 1)):
        v = charts[2, f, :, :3].astype(np.float64)
        pts = q[50 * k:50 * (k + 1)]
        np.testing.assert_allclose(pts[:, 2], v[0, 2], atol=1e-5)  # in the chart's plane
        assert (pts[:, :2] >= v[:, :2].min(0) - 1e-5).all() and (pts[:, :2] <= v[:, :2].max(0) + 1e-5).all()
    assert not np.array_equal(chart_points(charts, [0], 50, seed=1), chart_points(charts, [0], 50, seed=0))
    assert chart_points(charts, [], 50).shape == (0, 3) and faces().shape == (32, 3)
    np.testing.assert_array_equal(points_of(charts, [0, 1, 2], "charts"), chart_points(charts, [0, 1, 2]))
    with pytest.raises(ConfigError, match="touch-points"):
        points_of(charts, [0], "gt")


def test_fusion_training_reduces_loss(env, tmp_path):
    from t2s_train.runs import load_run
    from t2s_train.data import FusionDataset
    from t2s_train.recipes.fusion import FusionTrainConfig, evaluate, run

    # 24 steps: Eq. 4's touch term is λ · T · softmax(D), about λ T / C, so λ needs more steps than the
    # earlier softmax gate's λ · C · a ⊙ T did (12)
    cfg = FusionTrainConfig.for_preset("tiny", env["store"], tmp_path / "fu", env["vq"], steps=24, batch_size=2,
                                       lr=3e-3, device="cpu", val_every=24, ckpt_every=12, log_every=1)
    res = run(cfg)
    assert res.step == 24 and (tmp_path / "fu" / "step-000000012.ckpt").is_file()
    assert list((tmp_path / "fu").glob("preview-step-*.png"))  # every run writes preview PNGs (README)
    run_ = load_run(tmp_path / "fu")
    model, payload = run_.model, run_.payload
    vq = load_run(env["vq"], kind="vqvae").model
    ds = FusionDataset(env["store"], "train")
    m = evaluate(model, vq, ds, 3, "cpu")
    after, before = m["val_l1"], m["val_l1_vqvae"]
    assert after < 0.8 * before, (before, after)
    # given another object's latent, the touches bring the decoded surface near them closer to the truth
    assert m["val_near_touch"] < m["val_near_none"], m
    assert any(lam != 0 for lam in model.lambdas)  # λ learnt
    assert np.isfinite(res.metrics["val_l1"]) and payload["latent_shape"] == [3, 8, 8, 8]
    assert payload["touch_points"] == "charts" and payload["model_config"]["fusion"]["block"] == "eq4"
    env["fusion"] = tmp_path / "fu"


def test_fusion_val_objects_validates_on_an_even_spread_of_the_split(env):
    """``--val-objects n``: n val objects spread evenly over the split, in order; the config checks it and a
    resumed run may change it (not part of the run's identity)."""
    from t2s_train.data import FusionDataset
    from t2s_train.errors import ConfigError
    from t2s_train.recipes.fusion import FusionTrainConfig

    ds = FusionDataset(env["store"], "all")
    assert len(ds) >= 5
    sub = ds.spread(3)
    assert len(sub) == 3 and len(ds) == len(ds.indices)  # a copy: the original keeps every object
    want = ds.indices[[0, int(np.rint((len(ds) - 1) / 2)), len(ds) - 1]]
    np.testing.assert_array_equal(sub.indices, want)
    np.testing.assert_array_equal(sub[1]["latent"].numpy(), ds[int(np.flatnonzero(ds.indices == want[1])[0])]
                                  ["latent"].numpy())
    assert len(ds.spread(0)) == len(ds) == len(ds.spread(10 * len(ds)))
    cfg = FusionTrainConfig.for_preset("tiny", env["store"], Path("out"), env["vq"], val_objects=3)
    assert cfg.identity() == FusionTrainConfig.for_preset("tiny", env["store"], Path("out"), env["vq"]).identity()
    with pytest.raises(ConfigError, match="val-objects"):
        FusionTrainConfig.for_preset("tiny", env["store"], Path("out"), env["vq"], val_objects=-1).validate()


def test_fusion_one_rank_ddp_path_equals_the_plain_run(env, tmp_path, request):
    """The fusion recipe under torchrun with one process (gloo): the same weights as a plain run."""
    from t2s_train.checkpoint import load_checkpoint
    from t2s_train.recipes.fusion import FusionTrainConfig, run

    def cfg(out):
        return FusionTrainConfig.for_preset("tiny", env["store"], out, env["vq"], steps=3, batch_size=2, lr=3e-3,
                                            device="cpu", val_every=3, ckpt_every=3)

    run(cfg(tmp_path / "plain"))
    request.getfixturevalue("torchrun_one_rank")  # after the plain run: from here on, torchrun's environment
    run(cfg(tmp_path / "ddp"))
    a, b = (load_checkpoint(tmp_path / x / "step-000000003.ckpt")["model"] for x in ("plain", "ddp"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)


# ------------------------------------------------------------------------------------------ reconstruct
@pytest.fixture(scope="module")
def diff_run(env):
    from t2s_train.recipes.diffusion import DiffusionTrainConfig, run

    out = env["dir"] / "diff"
    run(DiffusionTrainConfig.for_preset("tiny", env["store"], out, env["vq"], mode="T", steps=2, batch_size=2,
                                        ckpt_every=2, device="cpu", max_grasps=3, unet=MICRO_UNET,
                                        touch={"width": 4}))
    assert list(out.glob("preview-step-*.png"))  # every run writes preview PNGs (README)
    return out


@pytest.fixture(scope="module")
def fu_run(env):
    from t2s_train.recipes.fusion import FusionTrainConfig, run as run_fusion

    fu = env["dir"] / "fu1"
    run_fusion(FusionTrainConfig.for_preset("tiny", env["store"], fu, env["vq"], steps=1, batch_size=2,
                                            device="cpu"))
    return fu


def test_reconstruct_writes_a_store_that_t2s_eval_scores(env, diff_run, fu_run, tmp_path):
    from typer.testing import CliRunner

    from t2s_train.eval_cli import app as eval_app
    from t2s_train.reconstruct import app

    fu = fu_run
    out = tmp_path / "recon.zarr"
    r = CliRunner().invoke(app, ["--store", str(env["store"]), "--diffusion", str(diff_run), "--fusion", str(fu),
                                 "--touches", "2", "--split", "all", "--steps", "3", "--previews", "1",
                                 "--out", str(out), "--device", "cpu"])
    assert r.exit_code in (0, 1), r.output  # 1 = some reconstruction is an empty mesh (recorded, not dropped)
    import zarr

    g = zarr.open_group(str(out), mode="r")
    assert g.attrs["kind"] == "reconstruction" and g.attrs["t2s_schema_version"] == 1
    assert g["sdf"].shape == (N_OBJ, R, R, R) and [str(x) for x in g["ids"][:]] == [f"obj{i}" for i in range(N_OBJ)]
    st, err = g["status/reconstruct"][:], g["errors/reconstruct"][:]
    assert set(st.tolist()) <= {1, 2} and all(("empty mesh" in str(e)) == (s == 2) for s, e in zip(st, err))
    assert (r.exit_code == 1) == bool((st == 2).any())
    assert g["actions"][0].tolist() == [0, 1] and (tmp_path / "recon-obj0.png").is_file()
    xr = pytest.importorskip("xarray")  # consolidated, with object / x / y / z coordinates (docs/stores.md)
    one = xr.open_zarr(out).sel(object="obj1")
    np.testing.assert_array_equal(one["sdf"].values, g["sdf"][1])
    np.testing.assert_array_equal(one["actions"].values, g["actions"][1])
    r = CliRunner().invoke(eval_app, ["--metric", "cd", "--pred", str(out), "--gt", str(env["store"]),
                                      "--frame", "canonical", "--units", "l2", "--points", "300", "--draws", "1",
                                      "--out", str(tmp_path / "ev")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "ev" / "cd_summary.json").is_file()
    # an existing --out is refused without --force
    r = CliRunner().invoke(app, ["--store", str(env["store"]), "--diffusion", str(diff_run), "--out", str(out)])
    assert r.exit_code == 2 and "--force" in r.output


def test_fusion_on_predicted_charts_needs_no_ground_truth_points(env, diff_run, tmp_path):
    """A store without `touch/grasp/points` (charts only, as a robot has) trains the fusion decoder and
    reconstructs with it; the ground-truth contacts are only the named oracle, refused there."""
    import zarr

    from t2s_train.errors import StoreError
    from t2s_train.inference import Touch2ShapePipeline
    from t2s_train.recipes.fusion import FusionTrainConfig
    from t2s_train.recipes.fusion import run as run_fusion
    from t2s_train.reconstruct import ReconstructConfig, run
    from t2s_train.runs import load_run

    store = _make_store(tmp_path / "charts-only.zarr", env["vq"], points=False)
    assert "touch/grasp/points" not in zarr.open_group(str(store), mode="r")
    fu = tmp_path / "fu"
    run_fusion(FusionTrainConfig.for_preset("tiny", store, fu, env["vq"], steps=2, batch_size=2, device="cpu",
                                            val_every=2, ckpt_every=2))
    assert load_run(fu).payload["touch_points"] == "charts"
    out = tmp_path / "r.zarr"
    res = run(ReconstructConfig(store, diff_run, out, fusion=fu, touches=2, split="all", steps=2, previews=1,
                                device="cpu"))
    assert res.objects == N_OBJ
    r = zarr.open_group(str(out), mode="r")
    assert r.attrs["method"] == "touch2shape-T+fusion" and r.attrs["touch_points"] == "charts"
    assert r.attrs["settings"]["touch_points"] == "charts" and np.isfinite(r["sdf"][:]).all()
    # the fusion decoder saw the touches: the voxels of the points on the charts of actions 0 and 1
    pipe = Touch2ShapePipeline.from_runs(diff_run, fusion=fu)
    g = zarr.open_group(str(store), mode="r")
    out_ = pipe(charts=g["charts"][:1], actions=[0, 1], steps=2, seed=0)
    assert pipe.fusion_touch_points == "charts" and float(out_.occupancy.sum()) > 0
    with pytest.raises(StoreError, match="render-touch"):
        run(ReconstructConfig(store, diff_run, tmp_path / "o.zarr", fusion=fu, touches=2, steps=2, device="cpu",
                              touch_points="oracle"))
    with pytest.raises(StoreError, match="render-touch"):
        run_fusion(FusionTrainConfig.for_preset("tiny", store, tmp_path / "fo", env["vq"], steps=1, device="cpu",
                                                touch_points="oracle"))


def test_oracle_contacts_are_explicit_and_labelled(env, diff_run, tmp_path, caplog):
    """--touch-points oracle: a fusion run on the ground-truth patches, recorded as such; the reconstruction
    store and the report name it; the test-time default on an oracle-trained decoder warns."""
    import zarr

    from t2s_train.recipes.fusion import FusionTrainConfig
    from t2s_train.recipes.fusion import run as run_fusion
    from t2s_train.reconstruct import ReconstructConfig, run
    from t2s_train.report import touch_input
    from t2s_train.runs import load_run

    fu = tmp_path / "fo"
    run_fusion(FusionTrainConfig.for_preset("tiny", env["store"], fu, env["vq"], steps=1, batch_size=2, device="cpu",
                                            touch_points="oracle"))
    assert load_run(fu).payload["touch_points"] == "oracle"

    def recon(name, **kw):
        run(ReconstructConfig(env["store"], diff_run, tmp_path / name, fusion=fu, touches=2, split="all", steps=2,
                              previews=0, device="cpu", limit=2, **kw))
        return zarr.open_group(str(tmp_path / name), mode="r")

    o = recon("o.zarr", touch_points="oracle")
    assert o.attrs["method"] == "touch2shape-T+fusion+oracle-contacts" and touch_input(dict(o.attrs)) == "oracle"
    with caplog.at_level("WARNING", logger="t2s_train.reconstruct"):
        c = recon("c.zarr")
    assert "ORACLE" in caplog.text and touch_input(dict(c.attrs)) == "charts"
    assert not np.array_equal(o["sdf"][:], c["sdf"][:])  # the same samples, other touch voxels
    assert touch_input({"method": "touch2shape-T+fusion"}) == "oracle"  # stores from before the choice: GT points
    assert touch_input({"method": "touch2shape-T"}) is None


def test_load_run_gives_each_run_its_type(env, cl_run, diff_run, fu_run):
    from t2s_train.diffusion import DDIMScheduler
    from t2s_train.errors import CheckpointError
    from t2s_train.models.contrastive import TouchShapeMoCo
    from t2s_train.models.fusion import FusionDecoder
    from t2s_train.models.latent_diffusion import LatentDiffusion
    from t2s_train.models.vqvae import VQVAE
    from t2s_train.runs import ContrastiveRun, DiffusionRun, FusionRun, VQVAERun, load_run

    for path, cls, model in ((env["vq"], VQVAERun, VQVAE), (cl_run, ContrastiveRun, TouchShapeMoCo),
                             (diff_run, DiffusionRun, LatentDiffusion), (fu_run, FusionRun, FusionDecoder)):
        r = load_run(path)
        assert type(r) is cls and isinstance(r.model, model) and not r.model.training, path
        assert r.path.parent == path and r.path.suffix == ".ckpt" and r.config == r.payload["model_config"]
        assert r.train_config.get("out", str(path)) == str(path) and r.step == r.payload.get("step")
        assert type(load_run(r.path, kind=cls.kind)) is cls  # a .ckpt file as well as its folder
    d = load_run(diff_run)
    assert isinstance(d.scheduler, DDIMScheduler) and d.latent_shape == (3, 8, 8, 8) and d.vqvae_checkpoint.is_file()
    with pytest.raises(CheckpointError, match="not a diffusion model"):
        load_run(env["vq"], kind="diffusion")
    with pytest.raises(CheckpointError, match="not a fusion decoder"):
        load_run(diff_run, kind="fusion")


def test_pipeline_reproduces_t2s_reconstruct(env, diff_run, fu_run, tmp_path):
    """Touch2ShapePipeline on one object = reconstruct.run's T-SDF, with and without the fusion decoder."""
    import zarr

    from t2s_train.data import grid_of, touch_points
    from t2s_train.inference import Touch2ShapePipeline, decode_with
    from t2s_train.reconstruct import ReconstructConfig, run

    g = zarr.open_group(str(env["store"]), mode="r")
    origin, voxel, _ = grid_of(g)
    seed, obj, acts = 3, 1, [0, 2]
    for fusion in (None, fu_run):
        out = tmp_path / f"r{fusion is not None}.zarr"
        run(ReconstructConfig(env["store"], diff_run, out, fusion=fusion, touches=3, split="all", steps=3, seed=seed,
                              previews=0, device="cpu", batch_size=1, limit=obj + 1))
        want = zarr.open_group(str(out), mode="r")["sdf"][obj]
        pipe = Touch2ShapePipeline.from_runs(diff_run, fusion=fusion)
        res = pipe(charts=g["charts"][obj:obj + 1], actions=[0, 1, 2], steps=3, seed=seed * 1_000_003 + obj,
                   touch_points=[touch_points(g, obj, [0, 1, 2])], grid=(origin, voxel))
        np.testing.assert_array_equal(res.sdf[0], want)
        # without touch_points the pipeline samples them on the given charts, as reconstruct does by default
        dflt = pipe(charts=g["charts"][obj:obj + 1], actions=[0, 1, 2], steps=3, seed=seed * 1_000_003 + obj,
                    grid=(origin, voxel))
        np.testing.assert_array_equal(dflt.sdf[0], want)
        assert res.latents.shape == (1, 3, 8, 8, 8) and (res.occupancy is None) == (fusion is None)
        if fusion is None:  # the latents are those reconstruct decoded through the VQ-VAE
            with torch.no_grad():
                np.testing.assert_array_equal(decode_with(pipe.vqvae, res.latents).numpy()[0], want)
    other = pipe(charts=g["charts"][obj:obj + 1], actions=acts, steps=3, seed=seed, decode=False)
    assert other.sdf is None and not torch.equal(other.latents, res.latents)


def test_bf16_inference_stays_near_fp32_and_is_recorded(env, diff_run, tmp_path):
    """--precision bf16: the store holds what the pipeline's bf16 path gives, within bf16's rounding of the
    fp32 T-SDF (relative L2 < 15 % for this 2-step micro model; the CPU protocol's trained UNet: 0.5 % per ε), and the option is part of the store's config; an unknown one is refused."""
    import zarr

    from t2s_train.errors import ConfigError
    from t2s_train.inference import Touch2ShapePipeline, inference_autocast
    from t2s_train.reconstruct import ReconstructConfig, run

    g = zarr.open_group(str(env["store"]), mode="r")
    sdfs = {}
    for prec in ("fp32", "bf16"):
        out = tmp_path / f"{prec}.zarr"
        run(ReconstructConfig(env["store"], diff_run, out, touches=3, split="all", steps=3, seed=3, previews=0,
                              device="cpu", batch_size=1, limit=2, precision=prec))
        sdfs[prec] = np.asarray(zarr.open_group(str(out), mode="r")["sdf"][:2])
    a, b = sdfs["fp32"], sdfs["bf16"]
    rel = float(np.linalg.norm(a - b) / np.linalg.norm(a))
    assert 0 < rel < 0.15, rel  # bf16 really ran (not bit-identical) and stays close
    pipe = Touch2ShapePipeline.from_runs(diff_run)
    pipe.precision = "bf16"
    res = pipe(charts=g["charts"][1:2], actions=[0, 1, 2], steps=3, seed=3 * 1_000_003 + 1)
    np.testing.assert_array_equal(res.sdf[0], b[1])
    cfg = ReconstructConfig(env["store"], diff_run, tmp_path / "x.zarr", precision="bf16")
    assert cfg.to_dict()["precision"] == "bf16"
    assert "precision" not in ReconstructConfig(env["store"], diff_run, tmp_path / "x.zarr").to_dict()
    with pytest.raises(ConfigError, match="precision"):
        ReconstructConfig(env["store"], diff_run, tmp_path / "x.zarr", precision="fp8").validate()
    with pytest.raises(ConfigError, match="precision"):
        inference_autocast("cpu", "fp16")


def test_reconstruct_step_is_redone_once_its_diffusion_run_moves_on(env, diff_run, tmp_path):
    """A pipeline's reconstruction records the checkpoints it sampled with: after the diffusion run resumes to
    more steps (here: in an earlier, interrupted pipeline call), the step is pending again, not done."""
    import shutil

    from t2s_train.steps import RECONSTRUCT

    run_dir = tmp_path / "diff"
    shutil.copytree(diff_run, run_dir)
    cfg = RECONSTRUCT.build({"store": env["store"], "diffusion": run_dir, "out": tmp_path / "r.zarr", "touches": 1,
                             "split": "all", "steps": 2, "previews": 0, "device": "cpu", "limit": 1})
    assert RECONSTRUCT.state(cfg).state == "pending"
    RECONSTRUCT.run(cfg, None, None)
    assert RECONSTRUCT.state(cfg).state == "done", RECONSTRUCT.state(cfg)
    shutil.copy(run_dir / "step-000000002.ckpt", run_dir / "step-000000004.ckpt")  # the run, resumed
    st = RECONSTRUCT.state(cfg)
    assert st.state == "pending" and "other checkpoints" in st.detail
    RECONSTRUCT.run(cfg, None, None)
    assert RECONSTRUCT.state(cfg).state == "done"


def test_random_actions_are_drawn_per_object_and_reproduce_the_pipeline(env, diff_run, fu_run, tmp_path):
    """actions="random" (the paper's ablation protocol): distinct actions per object, seeded by (seed, id),
    stored per row; each row equals the pipeline given that object's own actions."""
    import zarr

    from t2s_train.data import grid_of, touch_points
    from t2s_train.errors import ConfigError
    from t2s_train.inference import Touch2ShapePipeline
    from t2s_train.reconstruct import ReconstructConfig, chosen_actions, run

    draws = {oid: chosen_actions(5, 50, "random", object_id=oid, seed=0) for oid in ("a/1", "a/2", "b/1")}
    assert all(len(set(a)) == 5 and all(0 <= x < 50 for x in a) for a in draws.values())
    assert len({tuple(a) for a in draws.values()}) == 3  # objects differ
    assert chosen_actions(5, 50, "random", object_id="a/1", seed=0) == draws["a/1"]  # reproducible
    assert chosen_actions(5, 50, "random", object_id="a/1", seed=1) != draws["a/1"]  # the seed matters
    assert sorted(chosen_actions(50, 50, "random", object_id="a/1")) == list(range(50))
    with pytest.raises(ConfigError):
        chosen_actions(51, 50, "random", object_id="a/1")

    out, seed = tmp_path / "rand.zarr", 2
    run(ReconstructConfig(env["store"], diff_run, out, fusion=fu_run, touches=2, actions="random", split="all",
                          steps=2, seed=seed, previews=0, device="cpu", batch_size=2, limit=3))
    r = zarr.open_group(str(out), mode="r")
    g = zarr.open_group(str(env["store"]), mode="r")
    total = g["charts"].shape[1]  # the test store's actions
    ids = [str(i) for i in r["ids"][:]]
    acts = r["actions"][:]
    assert [list(a) for a in acts] == [chosen_actions(2, total, "random", object_id=i, seed=seed) for i in ids]
    assert len({tuple(a) for a in acts}) > 1 and len(ids) > 1
    origin, voxel, _ = grid_of(g)
    gids = [str(i) for i in g["ids"][:]]
    pipe = Touch2ShapePipeline.from_runs(diff_run, fusion=fu_run)
    j = gids.index(ids[1])  # the second object of the first batch: its own actions, its batch's seed
    res = pipe(charts=g["charts"][[gids.index(ids[0]), j]], actions=[list(acts[0]), list(acts[1])], steps=2,
               seed=seed * 1_000_003 + gids.index(ids[0]),
               touch_points=[touch_points(g, gids.index(ids[0]), list(acts[0])), touch_points(g, j, list(acts[1]))],
               grid=(origin, voxel))
    np.testing.assert_array_equal(res.sdf[1], r["sdf"][1])


def test_reconstruct_refine_steps_fit_the_touch_points(env, diff_run, tmp_path):
    """--refine-steps: the decoded T-SDF is nearer zero at the grasps' touch points; 0 grasps are left alone."""
    import zarr

    from t2s_train.data import touch_points
    from t2s_train.inference import sample_sdf
    from t2s_train.reconstruct import ReconstructConfig, run

    def recon(name, touches, steps):
        run(ReconstructConfig(env["store"], diff_run, tmp_path / name, touches=touches, split="all", steps=3,
                              previews=0, device="cpu", refine_steps=steps, refine_lr=0.1, refine_prior=0.0))
        return zarr.open_group(str(tmp_path / name), mode="r")

    g = zarr.open_group(str(env["store"]), mode="r")
    plain, refined = recon("plain.zarr", 2, 0), recon("refined.zarr", 2, 15)
    assert refined.attrs["method"] == "touch2shape-T+refine15" and refined.attrs["settings"]["refine_steps"] == 15

    def at_touches(out):
        return np.mean([float(sample_sdf(torch.from_numpy(np.asarray(out["sdf"][i]))[None],
                                         torch.from_numpy(touch_points(g, i, [0, 1])).float()[None],
                                         (-1.0, -1.0, -1.0), 2 / (R - 1)).abs().mean()) for i in range(N_OBJ)])

    assert at_touches(refined) < 0.8 * at_touches(plain), (at_touches(refined), at_touches(plain))
    np.testing.assert_array_equal(recon("r0.zarr", 0, 15)["sdf"][:], recon("p0.zarr", 0, 0)["sdf"][:])


def test_reconstruct_refuses_missing_stages_and_mismatches(env, diff_run, tmp_path):
    from t2s_train.errors import CheckpointError, ConfigError, StoreError
    from t2s_train.reconstruct import ReconstructConfig, run

    def cfg(**kw):
        kw = {"store": env["store"], "diffusion": diff_run, "out": tmp_path / "r.zarr", "steps": 1, "device": "cpu",
              "touches": 1, **kw}
        return ReconstructConfig(**kw)

    with pytest.raises(CheckpointError, match="does not exist"):
        run(cfg(diffusion=tmp_path / "nope"))
    with pytest.raises(CheckpointError, match="t2s-train fusion"):
        run(cfg(fusion=tmp_path / "nofusion"))
    with pytest.raises(ConfigError, match="at most 3 grasps"):
        run(cfg(touches=5))
    nocharts = _make_store(tmp_path / "nc.zarr", env["vq"], charts=False)
    with pytest.raises(StoreError, match="t2s-data charts"):
        run(cfg(store=nocharts))
    three = _make_store(tmp_path / "f3.zarr", env["vq"], fingers=3)
    with pytest.raises(CheckpointError, match="charts per grasp"):
        run(cfg(store=three))
    # a VQ-VAE with another latent size than the diffusion's is refused
    from t2s_train.checkpoint import save_checkpoint
    from t2s_train.models.vqvae import VQVAE, get_preset

    other = tmp_path / "vq4"
    other.mkdir()
    c4 = get_preset("tiny", resolution=R, ch_mult=(1, 2, 4), n_embed=64)
    save_checkpoint(other / "step-000000001.ckpt", {"model_name": "vqvae", "model_config": c4.to_dict(),
                                                    "model": VQVAE(c4).state_dict()})
    with pytest.raises(CheckpointError, match="latent"):
        run(cfg(vqvae=other))


# ------------------------------------------------------------------------------------------ ablation
def test_ablation_trains_every_row_and_writes_the_table(env, tmp_path):
    import json

    from t2s_train.ablation import ROWS, AblationConfig, run

    cfg = AblationConfig(env["store"], env["vq"], tmp_path / "abl", touches=2, split="test", diffusion_steps=1,
                         cl_steps=2, fusion_steps=1, sample_steps=2, device="cpu",
                         diffusion={"unet": MICRO_UNET, "touch": {"width": 4}, "view": MICRO_VIEW, "batch_size": 2,
                                    "max_grasps": 3},
                         contrastive={"touch": MICRO_TOUCH, "latent": MICRO_LATENT, "moco": MICRO_MOCO,
                                      "batch_size": 4, "max_grasps": 3},
                         fusion={"batch_size": 2, "max_grasps": 3},
                         metric={"frame": "canonical", "units": "l2", "points": 200, "draws": 1})
    rows = run(cfg, log=lambda s: None)
    assert [r["row"] for r in rows] == list(ROWS)
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 6 and all(r["objects"] == 1 for r in ok)
    assert all(np.isfinite(r["cd_mean"]) for r in ok if r["empty"] == 0)
    from t2s_train.recipes.diffusion import DiffusionTrainConfig

    assert DiffusionTrainConfig.load(tmp_path / "abl" / "diff-v-cl").view_encoder == tmp_path / "abl" / "cl-view"
    from t2s_train.checkpoint import load_checkpoint

    assert load_checkpoint(tmp_path / "abl" / "diff-tv-cl")["touch_encoder"] == str(tmp_path / "abl" / "cl")
    assert (tmp_path / "abl" / "ablation.csv").read_text().count("\n") == 7
    assert json.loads((tmp_path / "abl" / "ablation.json").read_text())["rows"][0]["row"] == "T"
    assert [r["touch_points"] for r in rows] == ["", "", "charts", "", "", "charts"]
    # the oracle contacts: their own fusion run, and the rows say so
    from dataclasses import replace

    orc = run(replace(cfg, touch_points="oracle", rows=("T + CL + F",)), log=lambda s: None)
    assert [r["row"] for r in orc] == ["T + CL + F (oracle contacts)"] and orc[0]["touch_points"] == "oracle"
    assert (tmp_path / "abl" / "fusion-oracle").is_dir() and (tmp_path / "abl" / "recon-t-cl-f-oracle.zarr").is_dir()
    assert "T + CL + F (oracle contacts),T,True,True,oracle" in (tmp_path / "abl" / "ablation.csv").read_text()


def test_split_mask_takes_comma_lists():
    from t2s_train.data import split_mask
    from t2s_train.errors import StoreError

    names = ["train", "val", "test", "valid", "recon_train"]
    assert split_mask(names, "val,test").tolist() == [False, True, True, True, False]
    assert split_mask(names, "train").tolist() == [True, False, False, False, True]
    assert split_mask(names, "all").all()
    with pytest.raises(StoreError, match="unknown split 'val,tst'"):
        split_mask(names, "val,tst")
