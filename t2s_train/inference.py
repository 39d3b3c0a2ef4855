"""Inference: ``Touch2ShapePipeline`` — touch charts (and a view) → sampled latents → T-SDFs (paper Sec. 3).

In the spirit of diffusers' pipelines, one object holds what a reconstruction needs:

    diffusion   LatentDiffusion (its condition encoders = touch / view tokenizers inside), eval mode
    scheduler   DDIMScheduler of the diffusion's checkpoint
    vqvae       the VQ-VAE whose latents the diffusion samples (None: latents only)
    fusion      optional FusionDecoder (Eq. 4), fine-tuned from that VQ-VAE on the same latents
                (``fusion_touch_points``: the touch points it was trained on, "charts" or "oracle")

``Touch2ShapePipeline.from_runs(diffusion, fusion=None, vqvae=None, device=...)`` builds it from run
folders (``t2s_train.runs.load_run``), checking that the parts fit each other. A call

    out = pipe(charts=charts, actions=[0, 1, 2], steps=50, guidance=1.0, seed=0)

conditions on the charts (B, A, F, 25, 4) of the chosen actions (and ``view`` (B, H, W, 3) uint8 for
modes V / TV), samples latents by DDIM (η = 0 by default) with classifier-free guidance, optionally
refines them against the touch points (``refine``, our extension) and decodes them through the fusion
decoder (with the touch points voxelised) or the VQ-VAE. The touch points are ``touch_points`` when
given; otherwise, with a fusion decoder or refinement, they are sampled on the charts of the call
(``t2s_data.charts.chart_points`` on the chosen actions' valid charts) — the test-time input;
pass the ground-truth contact patches as ``touch_points`` only for an oracle figure. It returns a
``Touch2ShapeOutput``: latents (B, C, r, r, r) float32 in the store's latent units and T-SDFs (B, R, R, R) float32 (canonical units).

Draws: ``seed`` seeds one CPU generator that draws x_T (B, C, r, r, r) for the whole batch (and the
DDIM noise when η > 0), exactly as ``t2s-reconstruct`` does; ``x_T`` instead gives the initial noise
itself (the policy's per-object noise). Tensors follow the models' device.

``t2s-reconstruct`` (``t2s_train.reconstruct``), the policy's ``Reconstructor`` (and through them the
ablation and the report) use this pipeline; the functions below are its parts.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from .choices import INFERENCE_PRECISIONS
from .errors import CheckpointError, ConfigError, StoreError
from .models.latent_diffusion import MODES

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------------
# Conditions
# ---------------------------------------------------------------------------------------------------
def touch_condition(charts: np.ndarray, actions: Sequence[int], max_grasps: int) -> np.ndarray:
    """One object's charts (A, F, 25, 4) and the actions touched → model input (max_grasps · F, 25, 4), rest zero."""
    charts = np.asarray(charts, np.float32)
    if len(actions) > max_grasps:
        raise ConfigError(f"{len(actions)} grasps given, the model was trained with at most {max_grasps}")
    out = np.zeros((max_grasps,) + charts.shape[1:], np.float32)
    if len(actions):
        out[: len(actions)] = charts[np.asarray(actions, np.int64)]
    return out.reshape((-1,) + charts.shape[2:])


def touch_fingers(model_config: dict[str, Any]) -> int | None:
    """Charts per grasp the diffusion's touch tokens were sized for (its null sequence length); None without touch."""
    from .models.view_tokens import ViewTokenConfig

    if "touch" not in model_config["encoders"]:
        return None
    L = int(model_config["unet"]["null_tokens"])
    if "view" in model_config["encoders"]:
        L -= ViewTokenConfig.from_dict(model_config["encoders"]["view"]).tokens
    return L // int(model_config["token_cfg"]["max_grasps"])


# ---------------------------------------------------------------------------------------------------
# Sampling
# ---------------------------------------------------------------------------------------------------
def check_inference_precision(precision: str) -> None:
    """ConfigError unless ``precision`` is one of INFERENCE_PRECISIONS."""
    if precision not in INFERENCE_PRECISIONS:
        raise ConfigError(f"precision must be one of {', '.join(INFERENCE_PRECISIONS)}, got {precision!r}")


def inference_autocast(device: torch.device | str, precision: str = "fp32"):
    """The context of a forward pass at ``precision`` (INFERENCE_PRECISIONS): none for fp32, else autocast.
    On the 2-core CPU host bf16 runs the tiny UNet 1.6× and the VQ-VAE decoder 1.9× faster (docs/models.md)."""
    import contextlib

    check_inference_precision(precision)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


@torch.no_grad()
def sample(model, scheduler, cond: dict[str, Any] | None, n: int | None = None, steps: int = 100,
           guidance: float = 1.0, eta: float = 0.0, seed: int | None = 0, generator: torch.Generator | None = None,
           x_T: torch.Tensor | None = None, start_t: int | None = None, precision: str = "fp32") -> torch.Tensor:
    """DDIM samples (B, C, r, r, r) float32 in the VQ-VAE's latent units (the store's `latent`), on the model's device.

    cond : {source: batch} of the model's mode (touch: (B, K, 25, 4) token-ready charts, e.g. from
    ``touch_condition``, or per-object (B, A, F, 25, 4); view: (B, H, W, 3) uint8), or None for
    unconditional samples (then give n). Guidance ε = ε_u + s (ε_c − ε_u) with s = ``guidance``
    (s = 1: conditional only; PROTOCOLS.md); ``steps`` DDIM steps with η = ``eta`` (PROTOCOLS.md:
    100–200, η = 0). Draws come from ``generator``, else from a CPU generator seeded with ``seed``
    (None: no generator); ``x_T`` (B, C, r, r, r), when given, is the initial noise (not drawn), in the
    model's scaled units; with ``start_t`` it is x at ``diffusion.start_timestep(…, start_t)`` and the
    chain starts there (partial denoising of a noised latent). ``precision``: the network's
    evaluations (``inference_autocast``); ε is returned in float32 to the DDIM update.
    """
    from .diffusion import classifier_free_guidance, ddim_sample

    p = next(model.parameters())
    check_inference_precision(precision)  # before any work
    amp = functools.partial(inference_autocast, p.device, precision)
    gen = generator if generator is not None else (None if seed is None else torch.Generator().manual_seed(seed))
    ctx = None
    if cond is not None:
        cond = {k: torch.as_tensor(np.asarray(v)) if not torch.is_tensor(v) else v for k, v in cond.items()}
        ctx = model.context(cond, train=False, generator=gen)
        n = len(ctx)
    if n is None and x_T is None:
        raise ConfigError("sample: give cond, n or x_T")
    shape = tuple(x_T.shape) if x_T is not None else (n, model.latent_channels) + (model.unet.config.latent_size,) * 3

    def eps_fn(x, t):
        with amp():
            if ctx is None:
                return model(x, t, None).float()
            e_c = model(x, t, ctx).float()
            if guidance == 1.0:
                return e_c
            return classifier_free_guidance(model(x, t, None).float(), e_c, guidance)

    z = ddim_sample(eps_fn, shape, scheduler, steps, eta=eta, generator=gen, device=p.device, dtype=p.dtype,
                    x_T=None if x_T is None else x_T.to(p.device), start_t=start_t)
    return (z / model.latent_scale).float()


# ---------------------------------------------------------------------------------------------------
# Decoding
# ---------------------------------------------------------------------------------------------------
def decode_with(decoder, z: torch.Tensor, occupancy: torch.Tensor | None = None, quantize: bool = True
                ) -> torch.Tensor:
    """T-SDF (B, R, R, R) of latents z (B, C, r, r, r) through a VQ-VAE (``decode``) or a FusionDecoder
    (with ``occupancy`` (B, 1, R, R, R); None = no touch)."""
    from .models.fusion import FusionDecoder

    if isinstance(decoder, FusionDecoder):
        if occupancy is None:
            R = decoder.vq_config.resolution
            occupancy = torch.zeros((z.shape[0], 1, R, R, R), dtype=z.dtype, device=z.device)
        return decoder(z, occupancy, quantize=quantize)[:, 0]
    return decoder.decode(z, quantize=quantize)[:, 0]


def decode_samples(vqvae, latents: torch.Tensor) -> np.ndarray:
    """Sampled latents (B, C, r, r, r) → T-SDFs (B, R, R, R) float32 through the VQ-VAE decoder (quantised first)."""
    from .decode import decode_latent

    return decode_latent(vqvae, latents)


def sample_sdf(sdf: torch.Tensor, points: torch.Tensor, grid_origin, voxel_size: float) -> torch.Tensor:
    """Trilinear T-SDF values (B, P) at canonical points (B, P, 3) of grids sdf (B, R, R, R) (index order xyz).

    Node (i, j, k) sits at origin + (i, j, k) · voxel_size; points outside the grid take the border value.
    Differentiable in ``sdf`` (``F.grid_sample``, align_corners=True).
    """
    import torch.nn.functional as F

    R = sdf.shape[-1]
    o = torch.as_tensor(np.asarray(grid_origin, np.float32), device=points.device, dtype=points.dtype)
    u = (points - o) / (float(voxel_size) * (R - 1)) * 2 - 1  # [-1, 1] per axis (x, y, z)
    grid = u.flip(-1)[:, :, None, None, :]  # grid_sample's last dim is (W, H, D) = (z, y, x)
    return F.grid_sample(sdf[:, None], grid.to(sdf.dtype), mode="bilinear", padding_mode="border",
                         align_corners=True)[:, 0, :, 0, 0]


def refine_latent(decoder, z: torch.Tensor, points: Sequence[Any], grid_origin=(-1.0, -1.0, -1.0),
                  voxel_size: float | None = None, steps: int = 20, lr: float = 0.05, prior: float = 1.0,
                  occupancy: torch.Tensor | None = None, max_points: int = 4096, seed: int = 0) -> torch.Tensor:
    """Touch-consistency refinement of sampled latents (our extension beyond the paper; docs/models.md).

    z (B, C, r, r, r) in the VQ-VAE's latent units; points: per row the observed touch points (P_b, 3),
    canonical frame (rows with none are returned unchanged). ``steps`` Adam steps (lr ``lr``) on z minimise

        z = z_s + σ_s u,   L(u) = mean_p |SDF_z(p)| / τ  +  prior · mean(u²)

    over u (starting at 0), with SDF_z the decoded T-SDF (trilinear at p), τ = one voxel, z_s the sampled
    latent and σ_s its standard deviation (so ``lr`` is a step in units of σ_s): the touched
    points are on the surface (DeepSDF / TouchSDF-style latent optimisation, here with the sample as
    the prior instead of a zero-mean code). The codebook snap is a straight-through estimator
    (z + (q(z) − z) detached), so the refined latent still decodes through the quantiser. ``decoder``
    is a VQ-VAE or a FusionDecoder (then ``occupancy`` (B, 1, R, R, R) is its touch voxels). Each row
    uses at most ``max_points`` points (a seeded random subset). Returns the refined z (detached).
    """
    from .models.fusion import FusionDecoder

    if steps <= 0 or not any(len(p) for p in points):
        return z.detach()
    p0 = next(decoder.parameters())
    dev, dt = p0.device, p0.dtype
    quant = decoder.quantize
    R = decoder.vq_config.resolution if isinstance(decoder, FusionDecoder) else decoder.config.resolution
    h = 2.0 / (R - 1) if voxel_size is None else float(voxel_size)
    rng = np.random.default_rng(seed)
    rows = [b for b, p in enumerate(points) if len(p)]  # only rows with touches are optimised
    n = max(1, min(max_points, max(len(points[b]) for b in rows)))
    pts = np.zeros((len(rows), n, 3), np.float32)
    w = np.zeros((len(rows), n), np.float32)
    for k, b in enumerate(rows):
        p = np.asarray(points[b], np.float32).reshape(-1, 3)
        if len(p) > n:
            p = p[rng.choice(len(p), n, replace=False)]
        pts[k, : len(p)], w[k, : len(p)] = p, 1.0 / len(p)
    pts_t, w_t = torch.from_numpy(pts).to(dev, dt), torch.from_numpy(w).to(dev, dt)
    sel = torch.as_tensor(rows, device=z.device)
    z0 = z.detach()[sel].to(dev, dt)
    sigma = z0.flatten(1).std(1).clamp(min=1e-6)[:, None, None, None, None]
    u = torch.zeros_like(z0, requires_grad=True)  # z = z_s + σ u: lr and the prior are in units of the sample's std
    opt = torch.optim.Adam([u], lr=lr)
    occ = None if occupancy is None else occupancy[sel.to(occupancy.device)].to(dev, dt)
    req = [q.requires_grad for q in decoder.parameters()]
    for q in decoder.parameters():
        q.requires_grad_(False)
    try:
        with torch.enable_grad():
            for _ in range(int(steps)):
                zr = z0 + sigma * u
                zq = zr + (quant.lookup(quant.codes(zr)) - zr).detach()
                sdf = decode_with(decoder, zq, occ, quantize=False)
                surf = (sample_sdf(sdf, pts_t, grid_origin, h).abs() * w_t).sum(1) / h
                prox = (u ** 2).flatten(1).mean(1)
                loss = (surf + prior * prox).sum()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
    finally:
        for q, r_ in zip(decoder.parameters(), req):
            q.requires_grad_(r_)
    out = z.detach().clone()
    out[sel] = (z0 + sigma * u).detach().to(out.device, out.dtype)
    return out


def load_matching_fusion(fusion: Path, vqvae, vq_path, diffusion: Path, diffusion_payload: dict[str, Any],
                         device):
    """(decoder, checkpoint payload) of a `t2s-train fusion` run that can decode the diffusion's samples
    (same VQ-VAE, same latents), eval mode."""
    from .runs import load_run

    run = load_run(fusion, device, kind="fusion")
    model, fpay = run.model, run.payload
    if model.vq_config != vqvae.config:
        raise CheckpointError(f"--fusion {fusion} was fine-tuned from another VQ-VAE (config differs from {vq_path}'s)")
    want = diffusion_payload.get("latent_sha256")
    if fpay.get("latent_sha256") and want and fpay["latent_sha256"] != want:
        raise CheckpointError(f"--fusion {fusion} and --diffusion {diffusion} were trained on latents of different "
                              "VQ-VAE checkpoints")
    return model, fpay


# ---------------------------------------------------------------------------------------------------
# The pipeline
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RefineSettings:
    """Touch-consistency refinement of the sampled latents before decoding (``refine_latent``); steps 0 = off."""

    steps: int = 0
    lr: float = 0.05
    prior: float = 1.0


@dataclass(frozen=True)
class Touch2ShapeOutput:
    """latents (B, C, r, r, r) float32 (store latent units, the model's device, before refinement);
    sdf (B, R, R, R) float32 numpy (canonical units; None with decode=False); occupancy (B, 1, R, R, R)
    of the fusion decoder's touch voxels (None without fusion)."""

    latents: torch.Tensor
    sdf: np.ndarray | None = None
    occupancy: torch.Tensor | None = None


class Touch2ShapePipeline:
    """The VQ-VAE, the diffusion model and scheduler (with its condition encoders) and an optional fusion decoder.

    Build it with ``from_runs`` (run folders or checkpoints), or directly from loaded modules.
    ``diffusion_payload`` is the diffusion checkpoint (its ``latent_sha256``, ``vqvae_checkpoint``,
    ``latent_shape``), {} when unknown.
    """

    def __init__(self, diffusion, scheduler, vqvae=None, fusion=None, diffusion_payload: dict[str, Any] | None = None,
                 vqvae_path: Path | None = None, fusion_payload: dict[str, Any] | None = None):
        if fusion is not None and vqvae is None:
            raise ConfigError("a fusion decoder needs the pipeline's VQ-VAE")
        self.diffusion, self.scheduler, self.vqvae, self.fusion = diffusion, scheduler, vqvae, fusion
        self.diffusion_payload = dict(diffusion_payload or {})
        self.fusion_payload = dict(fusion_payload or {})
        self.vqvae_path = vqvae_path
        self.precision = "fp32"  # of sample() and decode() (INFERENCE_PRECISIONS); set it after building

    @classmethod
    def from_runs(cls, diffusion, fusion: Path | None = None, vqvae: Path | None = None,
                  device: str | torch.device = "cpu", decoder: bool = True) -> "Touch2ShapePipeline":
        """The pipeline of a `t2s-train diffusion` run (a path or a loaded ``DiffusionRun``).

        ``vqvae``: its VQ-VAE run (default: the checkpoint the diffusion records); ``decoder`` False
        skips the VQ-VAE (latents only). ``fusion``: a `t2s-train fusion` run, refused unless it was
        fine-tuned from that VQ-VAE on the same latents. CheckpointError when a part is missing or does
        not fit.
        """
        from .runs import DiffusionRun, load_run

        d = diffusion if isinstance(diffusion, DiffusionRun) else load_run(diffusion, device, kind="diffusion")
        vq_model, vq_path = None, None
        if decoder:
            vq_path = vqvae or Path(d.payload.get("vqvae_checkpoint", ""))
            if not vq_path or not Path(vq_path).exists():
                raise CheckpointError(f"the diffusion's VQ-VAE checkpoint {vq_path or '?'} does not exist; give the "
                                      "run that encoded its latents with --vqvae")
            vq = load_run(vq_path, device, kind="vqvae")
            vq_model, vq_path = vq.model, vq.path
        fu, fpay = None, None
        if fusion is not None:
            if vq_model is None:
                raise ConfigError("a fusion decoder needs the pipeline's VQ-VAE (decoder=True)")
            fu, fpay = load_matching_fusion(Path(fusion), vq_model, vq_path,
                                            d.path if diffusion is d else Path(diffusion), d.payload, device)
        return cls(d.model, d.scheduler, vq_model, fu, d.payload, vq_path, fpay)

    # -------------------------------------------------------------- what the parts are
    @property
    def device(self) -> torch.device:
        return next(self.diffusion.parameters()).device

    @property
    def mode(self) -> str:
        return self.diffusion.mode

    @property
    def sources(self) -> tuple[str, ...]:
        """The condition sources of the diffusion's mode ("touch", "view")."""
        return MODES[self.mode]

    @property
    def max_grasps(self) -> int:
        return int(self.diffusion.token_cfg["max_grasps"])

    @property
    def touch_mode(self) -> str:
        """The touches the diffusion's touch condition reads: "grasp" (`charts`) or "poke" (`charts_poke`)."""
        return self.diffusion.touch_mode

    @property
    def charts_array(self) -> str:
        """The store array of the touch condition's charts (`charts` or `charts_poke`)."""
        from .models.latent_diffusion import condition_source

        return condition_source("touch", self.touch_mode).array

    @property
    def fingers(self) -> int | None:
        """Charts per grasp the touch tokens expect (None without a touch condition)."""
        return touch_fingers(self.diffusion.model_config())

    @property
    def latent_shape(self) -> tuple[int, ...]:
        """(C, r, r, r) of the sampled latents (the diffusion checkpoint's, else the UNet's)."""
        u = self.diffusion.unet.config
        return tuple(self.diffusion_payload.get("latent_shape") or (u.out_channels,) + (u.latent_size,) * 3)

    @property
    def fusion_touch_mode(self) -> str | None:
        """The touches the fusion decoder was trained on (grasp / poke; runs from before the choice: grasp);
        None without one."""
        if self.fusion is None:
            return None
        return str(self.fusion_payload.get("touch_mode", "grasp"))

    @property
    def fusion_touch_points(self) -> str | None:
        """The touch points the fusion decoder was trained on (``t2s_train.data.TOUCH_POINTS``; runs from
        before the choice existed were trained on the ground-truth patches: "oracle"); None without one."""
        if self.fusion is None:
            return None
        return str(self.fusion_payload.get("touch_points", "oracle"))

    @property
    def decoder(self):
        """What decodes: the fusion decoder if any, else the VQ-VAE (None: latents only)."""
        return self.fusion if self.fusion is not None else self.vqvae

    def check_store(self, g, store: Path, fingers: int | None = None) -> None:
        """Does a store fit the pipeline: the mode's conditions (`charts` with the expected charts per grasp,
        `view/rgb`) and, with a decoder, the VQ-VAE's latent shape and T-SDF resolution. ``fingers``: the
        charts per grasp when the store has no `charts` (grasps simulated on the fly). Typed errors name the fix."""
        from .data import grid_of
        from .runs import check_latent_compat

        if self.vqvae is not None:
            check_latent_compat(self.vqvae.config, self.latent_shape, store)
            if "sdf" in g:
                R = grid_of(g)[2]
                if self.vqvae.config.resolution != R:
                    raise CheckpointError(f"the VQ-VAE decodes {self.vqvae.config.resolution}³, store {store} holds "
                                          f"{R}³ T-SDFs")
        if "touch" in self.sources:
            arr = self.charts_array
            if arr not in g and fingers is None:
                poke = " --mode poke" if self.touch_mode == "poke" else ""
                raise StoreError(f"mode {self.mode} ({self.touch_mode} touches) needs `{arr}` but store {store} has "
                                 f"none; run `t2s-data charts --store {store}{poke} --checkpoint RUN` first")
            want_f, have_f = self.fingers, int(g[arr].shape[2]) if arr in g else int(fingers)
            if want_f != have_f:
                raise CheckpointError(f"the diffusion's touch tokens expect {want_f} charts per "
                                      f"{self.touch_mode}, store {store}'s `{arr}` has {have_f}")
        if "view" in self.sources and "view/rgb" not in g:
            raise StoreError(f"mode {self.mode} needs `view/rgb` but store {store} has none; run "
                             f"`t2s-data render-view --store {store}` first")

    # -------------------------------------------------------------- the steps of a call
    def condition(self, charts=None, view=None, actions=None) -> dict[str, np.ndarray]:
        """The raw condition {source: batch} of the mode.

        charts: (B, A, F, 25, 4) per-object charts with ``actions`` (one list for all rows, or one list
        per row; grasps beyond max_grasps are refused), or (B, K, 25, 4) token-ready charts (actions
        None); view: (B, H, W, 3) uint8.
        """
        cond: dict[str, np.ndarray] = {}
        if "touch" in self.sources:
            if charts is None:
                raise ConfigError(f"mode {self.mode} needs touch charts")
            if actions is None:
                cond["touch"] = np.asarray(charts, np.float32)
            else:
                per_row = len(actions) > 0 and not np.isscalar(actions[0])
                cond["touch"] = np.stack([touch_condition(c, list(actions[b]) if per_row else list(actions),
                                                          self.max_grasps) for b, c in enumerate(charts)])
        if "view" in self.sources:
            if view is None:
                raise ConfigError(f"mode {self.mode} needs the view (view/rgb)")
            cond["view"] = np.asarray(view) if not isinstance(view, np.ndarray) else view
        return cond

    def sample(self, cond: dict[str, Any], steps: int = 50, guidance: float = 1.0, eta: float = 0.0,
               seed: int | None = 0, generator: torch.Generator | None = None,
               x_T: torch.Tensor | None = None, start_t: int | None = None) -> torch.Tensor:
        """DDIM latents (B, C, r, r, r) of a raw condition (``sample``)."""
        return sample(self.diffusion, self.scheduler, cond, steps=steps, guidance=guidance, eta=eta, seed=seed,
                      generator=generator, x_T=x_T, start_t=start_t, precision=self.precision)

    @staticmethod
    def chart_points(charts, actions, seed: int = 0) -> list[np.ndarray]:
        """Per row the touch points (P_b, 3) canonical sampled on the valid charts of its actions
        (``t2s_data.charts.chart_points``); charts (B, A, F, 25, 4), actions one list or one per row."""
        from t2s_data.charts import chart_points

        per_row = len(actions) > 0 and not np.isscalar(actions[0])
        return [chart_points(np.asarray(c), list(actions[b]) if per_row else list(actions), seed=seed)
                for b, c in enumerate(charts)]

    def occupancy(self, touch_points: Sequence[np.ndarray], grid: tuple[Any, float] | None = None) -> torch.Tensor:
        """The fusion decoder's touch voxels (B, 1, R, R, R) of per-row canonical points (P_b, 3), on the device."""
        from .models.fusion import voxelize_points

        R = self.vqvae.config.resolution
        origin, voxel = grid if grid is not None else ((-1.0, -1.0, -1.0), 2.0 / (R - 1))
        occ = torch.from_numpy(np.stack([voxelize_points(p, R, origin, voxel) for p in touch_points]))[:, None]
        return occ.to(self.device)

    def decode(self, latents: torch.Tensor, touch_points: Sequence[np.ndarray] | None = None,
               grid: tuple[Any, float] | None = None, refine: RefineSettings | None = None, refine_seed: int = 0,
               occupancy: torch.Tensor | None = None) -> np.ndarray:
        """T-SDFs (B, R, R, R) float32 of latents (B, C, r, r, r).

        With a fusion decoder the rows' ``touch_points`` (canonical (P_b, 3); ``grid`` = (origin,
        voxel size) of the store's T-SDF grid, default the canonical cube) are voxelised into its touch
        input; with ``refine`` (steps > 0) and touch points the latents are first refined against them.
        """
        dec = self.decoder
        if dec is None:
            raise ConfigError("this pipeline has no decoder (built with decoder=False)")
        occ = occupancy
        if occ is None and self.fusion is not None and touch_points is not None:
            occ = self.occupancy(touch_points, grid)
        z = latents.to(self.device)
        if refine is not None and refine.steps > 0 and touch_points is not None:
            origin, voxel = grid if grid is not None else ((-1.0, -1.0, -1.0), None)
            z = refine_latent(dec, z, touch_points, origin, voxel, steps=refine.steps, lr=refine.lr,
                              prior=refine.prior, occupancy=occ, seed=refine_seed)
        with torch.no_grad(), inference_autocast(self.device, self.precision):
            return decode_with(dec, z.to(self.device), occ).float().cpu().numpy()

    def __call__(self, charts=None, view=None, actions=None, steps: int = 50, guidance: float = 1.0,
                 eta: float = 0.0, seed: int | None = 0, generator: torch.Generator | None = None,
                 x_T: torch.Tensor | None = None, decode: bool = True,
                 touch_points: Sequence[np.ndarray] | None = None, grid: tuple[Any, float] | None = None,
                 refine: RefineSettings | None = None, refine_seed: int = 0) -> Touch2ShapeOutput:
        """Condition → DDIM latents → (refinement) → T-SDFs; see the module docstring for the arguments' shapes."""
        z = self.sample(self.condition(charts, view, actions), steps=steps, guidance=guidance, eta=eta, seed=seed,
                        generator=generator, x_T=x_T)
        if not decode:
            return Touch2ShapeOutput(z)
        uses_points = self.fusion is not None or (refine is not None and refine.steps > 0)
        if touch_points is None and uses_points and charts is not None and actions is not None:
            touch_points = self.chart_points(charts, actions)
        occ = self.occupancy(touch_points, grid) if self.fusion is not None and touch_points is not None else None
        sdf = self.decode(z, touch_points, grid, refine, refine_seed, occupancy=occ)
        return Touch2ShapeOutput(z, sdf, occ)
