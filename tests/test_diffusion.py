"""Latent diffusion (issue 6): scheduler against analytic facts, UNet and condition tokens, training mechanics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from t2s_train.diffusion import DDIMScheduler, ScheduleConfig, classifier_free_guidance, ddim_sample

MICRO_UNET = {"model_channels": 8, "ch_mult": [1, 2], "num_res_blocks": 1, "attention_ds": [1, 2], "num_heads": 2,
              "context_dim": 16, "norm_groups": 4}
MICRO_TOUCH = {"width": 4}
MICRO_VIEW = {"width": 4, "stages": 2, "image_size": 32, "token_grid": 2}
N_OBJ, ACTIONS, FINGERS = 6, 6, 2


pytestmark = pytest.mark.usefixtures("one_thread_module")


# ------------------------------------------------------------------------------------------ scheduler
def test_linear_schedule_values():
    s = DDIMScheduler()
    b = s.betas.numpy()
    assert b.shape == (1000,) and s.betas.dtype == torch.float64
    assert b[0] == pytest.approx(0.00085, rel=1e-12) and b[-1] == pytest.approx(0.012, rel=1e-12)
    k = np.arange(1000)
    ref = (math.sqrt(0.00085) + k / 999 * (math.sqrt(0.012) - math.sqrt(0.00085))) ** 2  # linspace in √β
    assert np.allclose(b, ref, rtol=1e-12, atol=0)
    ab = s.alphas_cumprod.numpy()
    assert np.allclose(ab, np.exp(np.cumsum(np.log1p(-ref))), rtol=1e-10)
    assert np.all(np.diff(ab) < 0)
    assert ab[0] == pytest.approx(1 - 0.00085) and ab[-1] == pytest.approx(0.0046600, abs=2e-6)
    plain = DDIMScheduler(ScheduleConfig(beta_schedule="linear_beta")).betas.numpy()
    assert np.allclose(plain, np.linspace(0.00085, 0.012, 1000))
    with pytest.raises(ValueError, match="beta_schedule"):
        DDIMScheduler(ScheduleConfig(beta_schedule="cosine"))
    assert s.timesteps(1000).tolist() == list(range(999, -1, -1))
    assert s.timesteps(50)[:3].tolist() == [980, 960, 940] and s.timesteps(50)[-1] == 0


def test_q_sample_moments():
    s = DDIMScheduler()
    g = torch.Generator().manual_seed(0)
    n, x0 = 400_000, 2.0
    for t in (0, 300, 999):
        eps = torch.randn(n, generator=g, dtype=torch.float64)
        xt = s.q_sample(torch.full((n,), x0, dtype=torch.float64), eps, torch.full((n,), t))
        ab = float(s.alphas_cumprod[t])
        assert float(xt.mean()) == pytest.approx(math.sqrt(ab) * x0, abs=4 * math.sqrt((1 - ab) / n) + 1e-12)
        assert float(xt.var()) == pytest.approx(1 - ab, rel=0.01)
    assert s.training_target(None, eps, None) is eps


@pytest.mark.parametrize("n_steps", [1000, 50, 7])
def test_ddim_with_true_eps_recovers_x0(n_steps):
    s = DDIMScheduler()
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(4, 3, 5, dtype=torch.float64, generator=g)
    eps = torch.randn(x0.shape, dtype=torch.float64, generator=g)
    ts = s.timesteps(n_steps).tolist()
    x = s.q_sample(x0, eps, torch.full((4,), ts[0]))
    for i, t in enumerate(ts):
        prev = ts[i + 1] if i + 1 < len(ts) else -1
        x, x0_pred = s.step(eps, t, x, prev, eta=0.0)
        assert torch.allclose(x0_pred, x0, atol=1e-10)
        if prev >= 0:  # η = 0 with the true ε stays on the forward marginal of the same ε
            assert torch.allclose(x, s.q_sample(x0, eps, torch.full((4,), prev)), atol=1e-10)
    assert torch.allclose(x, x0, atol=1e-10)
    with pytest.raises(ValueError, match="prev_t"):
        s.step(eps, 5, x, 5)


def _gaussian_eps(s: DDIMScheduler, mu: float, sigma: float):
    """Optimal ε*(x_t, t) = E[ε | x_t] for x_0 ~ N(mu, sigma²): √(1−ᾱ)(x_t − √ᾱ mu) / (ᾱ sigma² + 1 − ᾱ)."""

    def eps_fn(x, t):
        ab = s.alphas_cumprod[t.cpu()].to(x.dtype)[:, None]
        return (1 - ab).sqrt() * (x - ab.sqrt() * mu) / (ab * sigma ** 2 + 1 - ab)

    return eps_fn


def _ddim_variance(s: DDIMScheduler, sigma: float, n_steps: int, eta: float) -> float:
    """Exact variance of x_0 after the DDIM chain with ε* from the x_T marginal (the chain is linear in x).

    x_prev = gain · x_t + const + σ_t z with gain = (√ᾱ' √ᾱ sigma² + √(1 − ᾱ' − σ_t²) √(1 − ᾱ)) / v_t,
    v_t = ᾱ sigma² + 1 − ᾱ, so Var(x_prev) = gain² Var(x_t) + σ_t².
    """
    ab = s.alphas_cumprod.tolist()
    ts = s.timesteps(n_steps).tolist()
    var = ab[ts[0]] * sigma ** 2 + 1 - ab[ts[0]]
    for i, t in enumerate(ts):
        a, ap = ab[t], (ab[ts[i + 1]] if i + 1 < len(ts) else 1.0)
        sig = eta * math.sqrt((1 - ap) / (1 - a)) * math.sqrt(1 - a / ap)
        gain = (math.sqrt(ap * a) * sigma ** 2 + math.sqrt(max(1 - ap - sig ** 2, 0)) * math.sqrt(1 - a)) / (
            a * sigma ** 2 + 1 - a)
        var = gain ** 2 * var + sig ** 2
    return var


@pytest.mark.parametrize("n_steps,eta,tol", [(1000, 0.0, 0.02), (50, 0.0, 0.15), (1000, 1.0, 0.03), (50, 1.0, 0.25)])
def test_ddim_on_gaussian_toy_matches_data_moments(n_steps, eta, tol):
    """Sampling with the analytic ε* from the true x_T marginal gives x_0 with mean mu and variance sigma².

    The variance matches the exact variance of the discretised chain (3 %, sampling error) and sigma²
    within ``tol``. With sigma = 0.4 the discretised chain shrinks the variance (analytically) by
    1.2 % (1000 steps) and 12.7 % (50 steps) at η = 0; by 2.6 % and 22.6 % at η = 1 (the fixed
    posterior variance of DDPM is not the true one for big steps).
    """
    s = DDIMScheduler()
    mu, sigma, n = 0.7, 0.4, 20_000
    g = torch.Generator().manual_seed(2)
    t0 = int(s.timesteps(n_steps)[0])
    ab = float(s.alphas_cumprod[t0])
    x_T = math.sqrt(ab) * mu + math.sqrt(ab * sigma ** 2 + 1 - ab) * torch.randn(n, 1, generator=g, dtype=torch.float64)
    x0 = ddim_sample(_gaussian_eps(s, mu, sigma), (n, 1), s, n_steps, eta=eta, generator=g, x_T=x_T)
    predicted = _ddim_variance(s, sigma, n_steps, eta)
    assert float(x0.mean()) == pytest.approx(mu, abs=0.015)
    assert float(x0.var()) == pytest.approx(predicted, rel=0.03)
    assert predicted == pytest.approx(sigma ** 2, rel=tol)


def test_classifier_free_guidance():
    eu, ec = torch.tensor([1.0, -2.0]), torch.tensor([3.0, 0.0])
    assert torch.equal(classifier_free_guidance(eu, ec, 0.0), eu)
    assert torch.equal(classifier_free_guidance(eu, ec, 1.0), ec)
    assert torch.allclose(classifier_free_guidance(eu, ec, 3.0), eu + 3 * (ec - eu))


# ------------------------------------------------------------------------------------------ models
def test_unet_shapes_and_cross_attention_uses_condition():
    from t2s_train.models.unet3d import UNet3D, UNet3DConfig

    torch.manual_seed(0)
    m = UNet3D(UNet3DConfig.from_dict({**MICRO_UNET, "latent_size": 8, "null_tokens": 3}))
    x, t = torch.randn(2, 3, 8, 8, 8), torch.tensor([10, 900])
    c1, c2 = torch.randn(2, 3, 16), torch.randn(2, 3, 16)
    y1 = m(x, t, c1)
    assert y1.shape == x.shape
    assert not torch.allclose(y1, m(x, t, c2), atol=1e-6)  # the condition reaches the output
    # a different token count works; the null sequence is used for context=None and for dropped rows
    assert m(x, t, torch.randn(2, 7, 16)).shape == x.shape
    y_null = m(x, t, None)
    y_mix = m(x, t, c1, drop=torch.tensor([True, False]))
    assert torch.allclose(y_mix[0], y_null[0], atol=1e-6) and torch.allclose(y_mix[1], y1[1], atol=1e-6)
    c = c1.clone().requires_grad_(True)
    m(x, t, c).square().mean().backward()
    assert c.grad.abs().sum() > 0 and m.null_context.grad is None
    m(x, t, None).square().mean().backward()
    assert m.null_context.grad.abs().sum() > 0


def test_unet_presets_build_and_count():
    from t2s_train.models.unet3d import UNet3D, get_preset, parameter_count

    tiny = UNet3D(get_preset("tiny"))
    assert parameter_count(tiny) == 3_518_051
    with torch.device("meta"):  # paper: 0.95 B parameters; built and run forward/backward on the meta device
        paper = UNet3D(get_preset("paper"))
        y = paper(torch.randn(1, 3, 16, 16, 16), torch.tensor([5]), torch.randn(1, 4, 768))
        y.sum().backward()
    assert parameter_count(paper) == 948_707_971 and y.shape == (1, 3, 16, 16, 16)
    assert paper.conv_in.weight.grad is not None


def test_touch_tokens_on_synthetic_charts():
    from t2s_train.models.touch_tokens import TouchTokenConfig, TouchTokenizer, select_grasps

    torch.manual_seed(0)
    tok = TouchTokenizer(TouchTokenConfig(dim=16, width=4))
    charts = torch.randn(2, 5, 25, 4) * 0.05
    charts[..., 3] = 2.0
    charts[0, 3] = 0  # a missing chart
    out, mask = tok(charts)
    assert out.shape == (2, 5, 16) and mask.tolist() == [[True, True, True, False, True], [True] * 5]
    assert torch.all(out[0, 3] == 0)
    moved = charts.clone()
    moved[1, 2, :, :3] += torch.tensor([0.3, 0.0, 0.0])  # move one chart: only its token changes
    out2, _ = tok(moved)
    assert not torch.allclose(out2[1, 2], out[1, 2]) and torch.allclose(out2[1, :2], out[1, :2])
    perm = torch.tensor([4, 0, 2, 1, 3])
    assert torch.allclose(tok(charts[:, perm])[0], out[:, perm], atol=1e-6)  # one token per chart, no mixing
    assert tok.pooled(charts).shape == (2, 16)
    per_obj = torch.ones(3, ACTIONS, FINGERS, 25, 4)
    sel = select_grasps(per_obj, 4, torch.Generator().manual_seed(0), counts=torch.tensor([0, 2, 4]))
    assert sel.shape == (3, 4 * FINGERS, 25, 4)
    assert [int((sel[b].abs().amax((-1, -2)) > 0).sum()) for b in range(3)] == [0, 2 * FINGERS, 4 * FINGERS]
    with pytest.raises(ValueError, match="charts must be"):
        tok(torch.zeros(2, 5, 24, 4))


def test_view_tokens_shape():
    from t2s_train.models.view_tokens import ViewTokenConfig, ViewTokenizer

    v = ViewTokenizer(ViewTokenConfig(dim=16, **MICRO_VIEW))
    rgb = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    out = v(rgb)
    assert out.shape == (2, 4, 16) and torch.isfinite(out).all()


# ------------------------------------------------------------------------------------------ training
def _make_store(path: Path, charts: bool = True, view: bool = True) -> Path:
    """A t2s store with synthetic latents (N, 3, 8, 8, 8), views and charts (N, A, F, 25, 4)."""
    from t2s_data.store import OK, ObjectTable, create_or_check_objects, ensure_stage_arrays

    ids = [f"obj{i}" for i in range(N_OBJ)]
    split = ["train"] * (N_OBJ - 1) + ["val"]
    g = create_or_check_objects(path, {"name": "synthetic"}, ObjectTable(ids, split, ["x"] * N_OBJ, ["s"] * N_OBJ),
                                force=False)
    rng = np.random.default_rng(0)
    base = rng.normal(size=(3, 8, 8, 8)).astype(np.float32)
    lat = g.create_array("latent", shape=(N_OBJ, 3, 8, 8, 8), dtype="float32", chunks=(1, 3, 8, 8, 8))
    lat[:] = (base + 0.3 * rng.normal(size=(N_OBJ, 3, 8, 8, 8))).astype(np.float32) * 2.0
    ensure_stage_arrays(g, "encode", N_OBJ)
    g["status/encode"][:] = OK
    if view:
        g.create_array("view/rgb", shape=(N_OBJ, 64, 64, 3), dtype="uint8", chunks=(1, 64, 64, 3))[:] = \
            rng.integers(0, 256, (N_OBJ, 64, 64, 3), dtype=np.uint8)
        ensure_stage_arrays(g, "view", N_OBJ)
        g["status/view"][:] = OK
    if charts:
        c = rng.normal(scale=0.05, size=(N_OBJ, ACTIONS, FINGERS, 25, 4)).astype(np.float32)
        c[..., 3] = 2.0
        c[:, 1, 0] = 0.0  # a missing chart
        g.create_array("charts", shape=c.shape, dtype="float32", chunks=(1,) + c.shape[1:])[:] = c
    return path


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    return _make_store(tmp_path_factory.mktemp("diff") / "s.zarr")


@pytest.fixture(scope="module")
def vq(tmp_path_factory) -> Path:
    """A VQ-VAE run folder stand-in (the synthetic latents name no checkpoint; only the file's presence counts)."""
    d = tmp_path_factory.mktemp("vq")
    (d / "step-000000001.ckpt").write_bytes(b"")
    return d


def _cfg(store, out, vq, mode="TV", steps=6, **kw):
    from t2s_train.recipes.diffusion import DiffusionTrainConfig

    kw = {"batch_size": 2, "ckpt_every": 3, "log_every": 1, "device": "cpu", "max_grasps": 3, "lr": 2e-3, **kw}
    return DiffusionTrainConfig.for_preset("tiny", store, out, vq, mode=mode, steps=steps, unet=MICRO_UNET,
                                           touch=MICRO_TOUCH, view=MICRO_VIEW, **kw)


def _fixed_loss(run, store) -> float:
    """Mean loss (the run's parametrisation, ε or v) over every train object at fixed t, ε and conditions
    (no dropout)."""
    from t2s_train.data import LatentDataset
    from t2s_train.recipes.diffusion import MODES, diffusion_loss

    model = run.model
    ds = LatentDataset(store, "train", MODES[model.mode])
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    model.eval()
    with torch.no_grad():
        return float(np.mean([diffusion_loss(model, run.scheduler, batch, torch.Generator().manual_seed(k))
                              for k in range(4)]))


def test_training_reduces_loss_and_sampling(store, vq, tmp_path):
    from t2s_train.inference import sample, touch_condition
    from t2s_train.recipes.diffusion import run
    from t2s_train.runs import load_run

    out = tmp_path / "run"
    # the paper's ε-prediction schedule: its loss scale is the one the 0.8 below was set for (the tiny
    # preset's v-prediction is held to its own bars in tests/test_diffusion_learns.py)
    eps = {"prediction": "eps", "zero_terminal_snr": False, "timestep_spacing": "leading"}
    r1 = run(_cfg(store, out, vq, mode="T", steps=1, ckpt_every=1, schedule=eps))
    before = _fixed_loss(load_run(out), store)
    r2 = run(_cfg(store, out, vq, mode="T", steps=40, ckpt_every=20, schedule=eps))
    assert r1.step == 1 and r2.resumed_from == 1 and r2.step == 40
    d = load_run(out)
    model, sched, payload = d.model, d.scheduler, d.payload
    after = _fixed_loss(d, store)
    assert after < 0.8 * before, (before, after)
    assert (out / "config.json").is_file() and (out / "metrics.csv").read_text().count("\n") == 41
    assert payload["model_config"]["unet"]["null_tokens"] == 3 * FINGERS
    import zarr

    charts = zarr.open_group(str(store), mode="r")["charts"][:2]
    cond = {"touch": np.stack([touch_condition(c, [0, 2], 3) for c in charts])}
    z = sample(model, sched, cond, steps=5, guidance=2.0, seed=3)
    assert z.shape == (2, 3, 8, 8, 8) and torch.isfinite(z).all()
    assert torch.equal(z, sample(model, sched, cond, steps=5, guidance=2.0, seed=3))
    assert sample(model, sched, None, n=1, steps=3).shape == (1, 3, 8, 8, 8)


def test_determinism_and_resume_equal_uninterrupted(store, vq, tmp_path):
    from t2s_train.checkpoint import load_checkpoint
    from t2s_train.recipes.diffusion import run

    run(_cfg(store, tmp_path / "a", vq, steps=6))
    run(_cfg(store, tmp_path / "b", vq, steps=6))
    run(_cfg(store, tmp_path / "c", vq, steps=3))
    res = run(_cfg(store, tmp_path / "c", vq, steps=6))
    assert res.resumed_from == 3 and res.step == 6
    a, b, c = (load_checkpoint(tmp_path / x)["model"] for x in "abc")
    for k in a:
        assert torch.equal(a[k], b[k]), k  # same seed, same weights
        assert torch.equal(a[k], c[k]), k  # resumed = uninterrupted
    assert (tmp_path / "a" / "metrics.csv").read_text() .splitlines()[1:][:6] != []
    la = [r.split(",")[3] for r in (tmp_path / "a" / "metrics.csv").read_text().splitlines()[1:]]
    lc = [r.split(",")[3] for r in (tmp_path / "c" / "metrics.csv").read_text().splitlines()[1:]]
    assert la == lc


def test_missing_conditions_and_bad_config_are_named(tmp_path, vq, store):
    from t2s_train.errors import ConfigError, StoreError
    from t2s_train.recipes.diffusion import run

    bare = _make_store(tmp_path / "bare.zarr", charts=False, view=False)
    with pytest.raises(StoreError, match="t2s-data charts"):
        run(_cfg(bare, tmp_path / "o", vq, mode="T"))
    with pytest.raises(StoreError, match="t2s-data render-view"):
        run(_cfg(bare, tmp_path / "o", vq, mode="V"))
    with pytest.raises(ConfigError, match="--mode"):
        run(_cfg(store, tmp_path / "o", vq, mode="X"))
    with pytest.raises(ConfigError, match="zero_terminal_snr needs prediction 'v'"):  # over the tiny preset's schedule
        run(_cfg(store, tmp_path / "o", vq, mode="T", schedule={"prediction": "eps"}))
    with pytest.raises(ConfigError, match="timestep_spacing"):
        run(_cfg(store, tmp_path / "o", vq, mode="T", schedule={"timestep_spacing": "middle"}))
    run(_cfg(store, tmp_path / "o2", vq, mode="V", steps=1))
    with pytest.raises(ConfigError, match="another config"):
        run(_cfg(store, tmp_path / "o2", vq, mode="V", steps=2, lr=1e-3))


def test_cli_diffusion(store, vq, tmp_path):
    from typer.testing import CliRunner

    from t2s_train.cli import app

    r = CliRunner().invoke(app, ["diffusion", "--store", str(store), "--vqvae", str(vq), "--mode", "V",
                                 "--out", str(tmp_path / "cli"), "--steps", "1", "--batch-size", "1",
                                 "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "cli" / "step-000000001.ckpt").is_file()
    bare = _make_store(tmp_path / "bare.zarr", charts=False, view=False)
    r = CliRunner().invoke(app, ["diffusion", "--store", str(bare), "--vqvae", str(vq), "--mode", "T",
                                 "--out", str(tmp_path / "cli2")])
    assert r.exit_code == 2 and "t2s-data charts" in r.output


def test_paper_unet_heads_follow_num_head_channels():
    """SDFusion's img2shape UNet (PROTOCOLS.md): num_head_channels 32 → 14 heads at 448 channels (ds 2), 28 at
    896 (ds 4 and the middle); the tiny preset keeps its fixed head count."""
    from t2s_train.models.unet3d import UNet3D, get_preset

    with torch.device("meta"):
        paper = UNet3D(get_preset("paper"))
    heads = {b.attn.attn2.q.in_features: b.attn.attn2.heads for blocks in paper.down for b in blocks if b.attn}
    assert heads == {448: 14, 896: 28} and paper.mid_attn.attn1.heads == 28
    tiny = UNet3D(get_preset("tiny"))
    assert {b.attn.attn1.heads for blocks in tiny.down for b in blocks if b.attn} == {4}
    from t2s_train.errors import ConfigError

    with pytest.raises(ConfigError, match="num_head_channels"):
        get_preset("tiny", num_head_channels=24).validate()


def test_ddim_from_a_noised_latent_starts_at_start_t():
    """start_t: the chain begins at the first DDIM timestep ≤ start_t; with the true ε from a latent noised to
    exactly that timestep it lands on the latent (both parametrisations)."""
    from t2s_train.diffusion import start_timestep

    g = torch.Generator().manual_seed(5)
    for cfg in (ScheduleConfig(), ScheduleConfig(prediction="v", zero_terminal_snr=True, timestep_spacing="trailing")):
        s = DDIMScheduler(cfg)
        first = start_timestep(s, 25, 600)
        assert first <= 600 and first in s.timesteps(25).tolist()
        assert all(t > 600 for t in s.timesteps(25).tolist() if t > first)
        x0 = torch.randn(3, 2, 4, dtype=torch.float64, generator=g)
        eps = torch.randn(x0.shape, dtype=torch.float64, generator=g)
        xt = s.q_sample(x0, eps, torch.full((3,), first))
        seen = []

        def out_fn(x, t):
            seen.append(int(t[0]))
            return s.training_target(x0, eps, t)

        z = ddim_sample(out_fn, x0.shape, s, 25, x_T=xt, start_t=600, dtype=torch.float64)
        assert seen[0] == first and torch.allclose(z, x0, atol=1e-8)
    with pytest.raises(ValueError, match="start_t"):
        start_timestep(DDIMScheduler(), 25, -5)


def test_v_prediction_and_zero_terminal_snr():
    """v = √ᾱ ε − √(1−ᾱ) x_0 and its inverse (``split``); the rescaled schedule ends at ᾱ = 0 with √ᾱ_0 kept
    and stays decreasing (Lin et al., Alg. 1); ε-prediction cannot be combined with it; trailing steps start at T − 1."""
    g = torch.Generator().manual_seed(9)
    base = DDIMScheduler()
    z = DDIMScheduler(ScheduleConfig(prediction="v", zero_terminal_snr=True, timestep_spacing="trailing"))
    ab, ab0 = z.alphas_cumprod, base.alphas_cumprod
    assert float(ab[-1]) == 0.0 and float(ab[0]) == pytest.approx(float(ab0[0]), rel=1e-12)
    assert bool((ab[1:] < ab[:-1]).all())
    sab, sab0 = ab.sqrt(), ab0.sqrt()  # the rescale is affine in √ᾱ
    lin = (sab0 - sab0[-1]) * sab0[0] / (sab0[0] - sab0[-1])
    assert torch.allclose(sab, lin, atol=1e-12)
    assert z.timesteps(25)[0] == 999 and z.timesteps(25)[-1] == 39 and base.timesteps(25)[0] == 960
    x0 = torch.randn(4, 3, dtype=torch.float64, generator=g)
    eps = torch.randn(4, 3, dtype=torch.float64, generator=g)
    t = torch.tensor([0, 400, 998, 999])
    v = z.training_target(x0, eps, t)
    a = ab[t].sqrt()[:, None]
    assert torch.allclose(v, a * eps - (1 - a ** 2).sqrt() * x0, atol=1e-12)
    assert torch.allclose(v[-1], -x0[-1])  # at ᾱ = 0 the target is −x_0
    x0_hat, eps_hat = z.split(v, z.q_sample(x0, eps, t), t)
    assert torch.allclose(x0_hat, x0, atol=1e-10) and torch.allclose(eps_hat, eps, atol=1e-10)
    x0_hat, eps_hat = base.split(eps, base.q_sample(x0, eps, t), t)
    assert torch.allclose(x0_hat, x0, atol=1e-8) and torch.equal(eps_hat, eps)
    with pytest.raises(ValueError, match="zero_terminal_snr"):
        DDIMScheduler(ScheduleConfig(zero_terminal_snr=True))
    assert ScheduleConfig.from_dict({"beta_end": 0.012}) == ScheduleConfig()  # old checkpoints: the paper's schedule
