"""Training recipe of the conditional latent diffusion (issue 6, Eq. 2): config, loop, checkpoints, sampling.

Steps of one iteration (PROTOCOLS.md "3D VQ-VAE and latent diffusion"):

1. a batch of latents z_0 (B, 3, 16, 16, 16) (the store's un-quantised `latent`, train split,
   multiplied by ``latent_scale`` = 1 / std of the train latents, as LDM's scale_factor) and their
   raw conditions (``StepBatchSampler``: the batch of a step depends only on (seed, step));
2. condition tokens c (B, L, d) from the mode's sources in ``CONDITIONS`` (T: touch charts → one
   token per chart, a random 1…max_grasps grasps per object; V: view tokens; TV: both, one
   modality zeroed with p = 0.5 per object, PROTOCOLS.md); for classifier-free guidance the whole
   sequence is replaced by the learned null sequence with p = ``p_uncond``; with ``conditioning``
   "hybrid" (LDM's concat + cross-attention) the same charts also give a spatial touch grid
   (models/touch_grid.py) concatenated to z_t, zeroed wherever the touch condition is dropped;
3. t ~ U{0, …, 999}, ε ~ N(0, I), z_t = √ᾱ_t z_0 + √(1 − ᾱ_t) ε (``DDIMScheduler.q_sample``);
4. L = ‖ε − ε_θ(z_t, t, c)‖² (eps-prediction, L2; paper Eq. 2), one Adam step
   (hybrid: ε_θ([z_t, grid(c)], t, c)).

All draws of steps 2–3 come from a generator seeded by (seed, step), so a resumed run repeats an
uninterrupted one exactly. The run folder holds ``config.json`` (``DiffusionTrainConfig``),
``step-000001000.ckpt`` (the model config, weights, optimiser, step) and ``metrics.csv``.
``sample`` runs DDIM with guidance and returns latents in the VQ-VAE's units; ``decode_samples``
turns them into T-SDFs through the VQ-VAE decoder.
"""

from __future__ import annotations

import json
import logging
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn

from ..errors import CheckpointError, ConfigError, StoreError

log = logging.getLogger(__name__)

MODES: dict[str, tuple[str, ...]] = {"T": ("touch",), "V": ("view",), "TV": ("touch", "view")}
METRIC_COLUMNS = ["step", "epoch", "lr", "loss", "seconds"]

CONDITIONING = ("crossattn", "hybrid")
"""How the touch condition enters the UNet: ``crossattn`` = tokens by cross-attention (the paper);
``hybrid`` = LDM's hybrid: also a spatial touch grid (models/touch_grid.py) concatenated to z_t."""

DEFAULTS: dict[str, dict[str, Any]] = {
    # PROTOCOLS.md, Touch2Shape training: diffusion 1M iterations, lr 1e-5, batch 12
    "paper": {"lr": 1e-5, "batch_size": 12, "steps": 1_000_000, "max_grasps": 10},
    # CPU, minutes: a 20× larger learning rate, batch 4
    "tiny": {"lr": 2e-4, "batch_size": 4, "steps": 400, "max_grasps": 5},
}
TOKEN_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {"touch": {"width": 64}, "view": {"width": 64, "stages": 4, "image_size": 256, "token_grid": 8}},
    "tiny": {"touch": {"width": 16}, "view": {"width": 8, "stages": 3, "image_size": 128, "token_grid": 4}},
}


# ---------------------------------------------------------------------------------------------------
# Condition registry: where a condition comes from in the store and how it becomes tokens.
# ---------------------------------------------------------------------------------------------------
class ConditionSource:
    """One condition modality. Subclasses set ``name``, ``array``, ``stage_hint`` and the methods."""

    name: str = ""
    array: str = ""
    stage_hint: str = ""
    status: str | None = None  # status/<stage> that must be ok for an object to be used, if present

    def check(self, g, store: Path) -> None:
        if self.array not in g:
            raise StoreError(f"mode needs `{self.array}` ({self.name} condition) but store {store} has none; "
                             f"run `{self.stage_hint.format(store=store)}` first")

    def ok(self, g) -> np.ndarray | None:
        from t2s_data.store import OK

        if self.status and f"status/{self.status}" in g:
            return g[f"status/{self.status}"][:] == OK
        return None

    def load(self, g, index: int) -> np.ndarray:
        return np.asarray(g[self.array][index])

    def build(self, cfg: "DiffusionTrainConfig", dim: int, info: dict[str, Any]) -> nn.Module:
        raise NotImplementedError

    def n_tokens(self, cfg: "DiffusionTrainConfig", info: dict[str, Any]) -> int:
        raise NotImplementedError

    def select(self, raw: torch.Tensor, generator: torch.Generator | None, cfg: dict[str, Any]) -> torch.Tensor:
        """The model input of a raw batch (touch: per-object charts → a random grasp subset); default as is."""
        return raw

    def tokens(self, module: nn.Module, raw: torch.Tensor, train: bool, generator: torch.Generator | None,
               cfg: dict[str, Any]) -> torch.Tensor:
        raise NotImplementedError


class TouchCondition(ConditionSource):
    """`charts` (N, A, F, 25, 4) → touch tokens (one per chart of max_grasps grasps × F fingers)."""

    name, array, status = "touch", "charts", "charts"
    stage_hint = "t2s-data charts --store {store}"

    def build(self, cfg, dim, info):
        from ..models.touch_tokens import TouchTokenConfig, TouchTokenizer

        return TouchTokenizer(TouchTokenConfig.from_dict({**cfg.touch, "dim": dim}))

    def n_tokens(self, cfg, info):
        return cfg.max_grasps * int(info["fingers"])

    def select(self, raw, generator, cfg):
        from ..models.touch_tokens import select_grasps

        if raw.ndim == 5:  # per-object charts (B, A, F, 25, 4): training draws the given grasps
            raw = select_grasps(raw, cfg["max_grasps"], generator, min_grasps=cfg["min_grasps"])
        return raw

    def tokens(self, module, raw, train, generator, cfg):
        return module(self.select(raw, generator, cfg))[0]


class ViewCondition(ConditionSource):
    """`view/rgb` (N, 256, 256, 3) uint8 → view tokens (token_grid² of them)."""

    name, array, status = "view", "view/rgb", "view"
    stage_hint = "t2s-data render-view --store {store}"

    def build(self, cfg, dim, info):
        from ..models.view_tokens import ViewTokenConfig, ViewTokenizer

        return ViewTokenizer(ViewTokenConfig.from_dict({**cfg.view, "dim": dim}))

    def n_tokens(self, cfg, info):
        from ..models.view_tokens import ViewTokenConfig

        return ViewTokenConfig.from_dict(cfg.view).tokens

    def tokens(self, module, raw, train, generator, cfg):
        return module(raw)


CONDITIONS: dict[str, ConditionSource] = {"touch": TouchCondition(), "view": ViewCondition()}
"""Registry of condition sources by name; a mode (``MODES``) lists the sources it concatenates."""


# ---------------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DiffusionTrainConfig:
    """Everything that determines a diffusion training run (written to config.json)."""

    store: Path
    out: Path
    vqvae: Path
    mode: str = "T"
    preset: str = "tiny"
    unet: dict[str, Any] = field(default_factory=dict)  # UNet3DConfig overrides of the preset
    touch: dict[str, Any] = field(default_factory=dict)  # TouchTokenConfig (dim = the UNet's context_dim)
    view: dict[str, Any] = field(default_factory=dict)  # ViewTokenConfig
    schedule: dict[str, Any] = field(default_factory=dict)  # ScheduleConfig; {} = PROTOCOLS.md's
    steps: int = 400
    batch_size: int = 4
    lr: float = 2e-4
    betas: tuple[float, float] = (0.9, 0.999)
    seed: int = 0
    device: str = "auto"
    ckpt_every: int = 200
    log_every: int = 10
    p_uncond: float = 0.1  # condition dropout for classifier-free guidance
    p_modality: float = 0.5  # TV: one modality dropped with this probability (PROTOCOLS.md)
    max_grasps: int = 5
    min_grasps: int = 1
    deterministic: bool = True
    touch_encoder: Path | None = None  # `t2s-train contrastive` run whose touch encoder initialises the touch tokens
    conditioning: str = "crossattn"  # CONDITIONING: "hybrid" adds the spatial touch grid to the UNet input
    view_encoder: Path | None = None  # `t2s-train contrastive --modality view` run: initialises the view tokens

    @classmethod
    def for_preset(cls, preset: str, store: Path, out: Path, vqvae: Path, mode: str = "T",
                   **overrides) -> "DiffusionTrainConfig":
        from ..models.unet3d import get_preset

        if preset not in DEFAULTS:
            raise ConfigError(f"unknown --config {preset!r}; available: {', '.join(sorted(DEFAULTS))}")
        unet = get_preset(preset, **(overrides.pop("unet", None) or {})).to_dict()
        touch = {**TOKEN_PRESETS[preset]["touch"], **(overrides.pop("touch", None) or {})}
        view = {**TOKEN_PRESETS[preset]["view"], **(overrides.pop("view", None) or {})}
        kw = {**DEFAULTS[preset], **{k: v for k, v in overrides.items() if v is not None}}
        return cls(store=Path(store), out=Path(out), vqvae=Path(vqvae), mode=mode, preset=preset, unet=unet,
                   touch=touch, view=view, **kw)

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        for name in ("steps", "batch_size", "ckpt_every", "log_every", "max_grasps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be ≥ 1, got {getattr(self, name)}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"--lr must be in (0, 1), got {self.lr}")
        if not 0 <= self.p_uncond < 1 or not 0 <= self.p_modality <= 1:
            raise ConfigError(f"p_uncond in [0, 1) and p_modality in [0, 1] expected, got {self.p_uncond}, "
                              f"{self.p_modality}")
        if not 0 <= self.min_grasps <= self.max_grasps:
            raise ConfigError(f"need 0 ≤ min_grasps ≤ max_grasps, got {self.min_grasps}, {self.max_grasps}")
        if self.conditioning not in CONDITIONING:
            raise ConfigError(f"--conditioning must be one of {', '.join(CONDITIONING)}, got {self.conditioning!r}")
        if self.conditioning == "hybrid" and "touch" not in MODES.get(self.mode, ()):
            raise ConfigError(f"--conditioning hybrid needs a touch condition (--mode T or TV), got --mode {self.mode}")
        if self.touch_encoder is not None and "touch" not in MODES.get(self.mode, ()):
            raise ConfigError(f"--touch-encoder needs a touch condition (--mode T or TV), got --mode {self.mode}")
        if self.view_encoder is not None and "view" not in MODES.get(self.mode, ()):
            raise ConfigError(f"--view-encoder needs a view condition (--mode V or TV), got --mode {self.mode}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["store"], d["out"], d["vqvae"], d["betas"] = str(self.store), str(self.out), str(self.vqvae), list(self.betas)
        d["touch_encoder"] = None if self.touch_encoder is None else str(self.touch_encoder)
        d["view_encoder"] = None if self.view_encoder is None else str(self.view_encoder)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DiffusionTrainConfig":
        kw = {k: v for k, v in d.items() if k in {f.name for f in fields(cls)}}
        for k in ("store", "out", "vqvae"):
            kw[k] = Path(kw[k])
        if "betas" in kw:
            kw["betas"] = tuple(kw["betas"])
        for k in ("touch_encoder", "view_encoder"):
            if kw.get(k) is not None:
                kw[k] = Path(kw[k])
        return cls(**kw)

    @classmethod
    def load(cls, path: Path) -> "DiffusionTrainConfig":
        p = Path(path)
        return cls.from_dict(json.loads((p / "config.json" if p.is_dir() else p).read_text()))

    def identity(self) -> dict[str, Any]:
        """What a resumed run must share with the stored one (steps may grow, the device may change)."""
        d = self.to_dict()
        for k in ("steps", "device", "out", "store", "vqvae", "ckpt_every", "log_every"):
            d.pop(k)
        return d


# ---------------------------------------------------------------------------------------------------
# The model: condition encoders + UNet (+ the latent scale, a buffer)
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Condition:
    """What ``LatentDiffusion.context`` returns: tokens (B, L, d) for cross-attention and, for hybrid
    conditioning, the spatial touch grid (B, S, r, r, r) concatenated to z_t (else None)."""

    tokens: torch.Tensor
    spatial: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    def repeat_interleave(self, repeats: int, dim: int = 0) -> "Condition":
        if dim != 0:
            raise ValueError("Condition.repeat_interleave repeats rows (dim 0) only")
        return Condition(self.tokens.repeat_interleave(repeats, dim=0),
                         None if self.spatial is None else self.spatial.repeat_interleave(repeats, dim=0))

    def __getitem__(self, index) -> "Condition":
        return Condition(self.tokens[index], None if self.spatial is None else self.spatial[index])

    def to(self, *args, **kwargs) -> "Condition":
        return Condition(self.tokens.to(*args, **kwargs),
                         None if self.spatial is None else self.spatial.to(*args, **kwargs))


class LatentDiffusion(nn.Module):
    """Condition encoders of a mode and the UNet ε_θ; ``model_config()`` rebuilds it (``from_config``).

    ``conditioning`` "hybrid" (LDM's ``conditioning_key: hybrid``): the UNet's input is z_t
    concatenated with the spatial touch grid of the same charts (``spatial`` = {"channels",
    "resolution"}: models/touch_grid.py; the UNet's in_channels = latent + spatial channels), and
    cross-attention to the tokens stays. The null condition (context None, or ``drop``) has a zero grid.
    """

    def __init__(self, mode: str, unet: dict[str, Any], encoders: dict[str, dict[str, Any]],
                 token_cfg: dict[str, Any], latent_scale: float = 1.0, conditioning: str = "crossattn",
                 spatial: dict[str, Any] | None = None):
        super().__init__()
        from ..models.touch_grid import SPATIAL_CHANNELS
        from ..models.touch_tokens import TouchTokenConfig, TouchTokenizer
        from ..models.unet3d import UNet3D, UNet3DConfig
        from ..models.view_tokens import ViewTokenConfig, ViewTokenizer

        if mode not in MODES:
            raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if conditioning not in CONDITIONING:
            raise ConfigError(f"conditioning must be one of {', '.join(CONDITIONING)}, got {conditioning!r}")
        self.mode, self._unet_cfg, self._enc_cfg, self.token_cfg = mode, dict(unet), dict(encoders), dict(token_cfg)
        self.conditioning = conditioning
        self.spatial_cfg: dict[str, Any] | None = None
        if conditioning == "hybrid":
            if "touch" not in MODES[mode]:
                raise ConfigError(f"hybrid conditioning needs a touch condition, mode {mode} has none")
            self.spatial_cfg = {"channels": SPATIAL_CHANNELS, "resolution": 64, **(spatial or {})}
            if self.spatial_cfg["channels"] != SPATIAL_CHANNELS:
                raise ConfigError(f"this code makes {SPATIAL_CHANNELS} spatial touch channels, the model config "
                                  f"asks for {self.spatial_cfg['channels']}")
        self.unet = UNet3D(UNet3DConfig.from_dict(unet))
        if self.unet.config.in_channels != self.unet.config.out_channels + self.spatial_channels:
            raise ConfigError(f"UNet in_channels {self.unet.config.in_channels} ≠ latent channels "
                              f"{self.unet.config.out_channels} + spatial channels {self.spatial_channels}")
        if self.spatial_channels:  # the grid's input weights start at zero: a new model ignores it until
            with torch.no_grad():  # gradients say otherwise (random weights made it a perturbation)
                self.unet.conv_in.weight[:, self.latent_channels:] = 0.0
        build = {"touch": lambda d: TouchTokenizer(TouchTokenConfig.from_dict(d)),
                 "view": lambda d: ViewTokenizer(ViewTokenConfig.from_dict(d))}
        self.encoders = nn.ModuleDict({n: build[n](encoders[n]) for n in MODES[mode]})
        self.register_buffer("latent_scale", torch.tensor(float(latent_scale)))

    @property
    def spatial_channels(self) -> int:
        return 0 if self.spatial_cfg is None else int(self.spatial_cfg["channels"])

    @property
    def latent_channels(self) -> int:
        return self.unet.config.out_channels

    def model_config(self) -> dict[str, Any]:
        d = {"mode": self.mode, "unet": self._unet_cfg, "encoders": self._enc_cfg, "token_cfg": self.token_cfg}
        if self.conditioning != "crossattn":  # absent = cross-attention only (checkpoints before hybrid)
            d.update(conditioning=self.conditioning, spatial=dict(self.spatial_cfg or {}))
        return d

    @classmethod
    def from_config(cls, d: dict[str, Any]) -> "LatentDiffusion":
        return cls(d["mode"], d["unet"], d["encoders"], d["token_cfg"], conditioning=d.get("conditioning", "crossattn"),
                   spatial=d.get("spatial"))

    def context(self, cond: dict[str, torch.Tensor], train: bool = False, generator: torch.Generator | None = None,
                p_modality: float = 0.0) -> Condition:
        """The condition (``Condition``: tokens (B, L, context_dim), spatial grid if hybrid) of raw
        conditions {source name: batch}.

        TV training: per row, with probability p_modality one of the two modalities (each with
        probability ½) has its tokens zeroed (PROTOCOLS.md: a modality dropped with p = 0.5); a
        dropped touch modality zeroes the spatial touch grid too.
        """
        names = MODES[self.mode]
        missing = [n for n in names if n not in cond]
        if missing:
            raise ConfigError(f"mode {self.mode} needs conditions {list(names)}, missing {missing}")
        raw = {n: CONDITIONS[n].select(cond[n], generator, self.token_cfg) for n in names}
        parts = [CONDITIONS[n].tokens(self.encoders[n], raw[n], train, generator, self.token_cfg) for n in names]
        spatial = self.spatial(raw["touch"]) if self.spatial_cfg is not None else None
        if train and len(parts) > 1 and p_modality > 0:
            B = parts[0].shape[0]
            drop = torch.rand(B, generator=generator) < p_modality
            which = torch.randint(0, len(parts), (B,), generator=generator)
            keep = [(~(drop & (which == i))) for i in range(len(parts))]
            parts = [p * k.to(p.device, p.dtype)[:, None, None] for p, k in zip(parts, keep)]
            if spatial is not None:
                spatial = spatial * keep[names.index("touch")].to(spatial.device, spatial.dtype)[:, None, None, None, None]
        return Condition(torch.cat(parts, dim=1), spatial)

    def spatial(self, charts: torch.Tensor) -> torch.Tensor:
        """The spatial touch grid (B, S, r, r, r) of token-ready charts (B, K, 25, 4), on the model's device."""
        from ..models.touch_grid import touch_grid

        if self.spatial_cfg is None:
            raise ConfigError("this diffusion model has no spatial touch condition (conditioning crossattn)")
        p = next(self.parameters())
        return touch_grid(charts.to(p.device), self.unet.config.latent_size,
                          int(self.spatial_cfg["resolution"])).to(p.dtype)

    def forward(self, x_t, t, context: "Condition | torch.Tensor | None" = None, drop=None):
        """ε_θ(x_t, t, c). ``context`` None = the null condition (null tokens, zero grid); ``drop`` (B,)
        bool: rows that get the null condition. A bare token tensor is accepted by cross-attention models."""
        tokens, spatial = (context.tokens, context.spatial) if isinstance(context, Condition) else (context, None)
        if self.spatial_cfg is not None:
            B, r = x_t.shape[0], x_t.shape[-1]
            if spatial is None:
                if tokens is not None:
                    raise ValueError("a hybrid model needs a Condition with the spatial grid (model.context(...)), "
                                     "got bare tokens")
                spatial = x_t.new_zeros((B, self.spatial_channels, r, r, r))
            elif drop is not None:
                spatial = spatial * (~drop.to(spatial.device))[:, None, None, None, None].to(spatial.dtype)
            x_t = torch.cat([x_t, spatial.to(x_t.dtype)], dim=1)
        return self.unet(x_t, t, tokens, drop)


# ---------------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------------
class LatentDataset(torch.utils.data.Dataset):
    """Item i = {"latent": (C, r, r, r) float32, <source>: raw condition, "index": int}; lazy Zarr reads."""

    def __init__(self, store: Path, split: str, sources: Sequence[str]):
        from t2s_data.store import OK, open_store

        from ..data import SPLITS

        self.store, self.sources = Path(store), tuple(sources)
        g = open_store(self.store, "r")
        if "latent" not in g or "status/encode" not in g:
            raise StoreError(f"store {store} has no latents (array `latent`); run `t2s-data encode --store {store} "
                             "--checkpoint RUN` first (RUN = a `t2s-train vqvae` run folder)")
        for s in self.sources:
            CONDITIONS[s].check(g, self.store)
        ok = g["status/encode"][:] == OK
        for s in self.sources:
            m = CONDITIONS[s].ok(g)
            ok = ok if m is None else ok & m
        names = np.asarray([str(x) for x in g["split"][:]])
        ok &= np.isin(names, SPLITS[split]) if split != "all" else True
        self.indices = np.flatnonzero(ok).astype(np.int64)
        self.latent_shape = tuple(g["latent"].shape[1:])
        self.latent_attrs = dict(g["latent"].attrs)
        self.info = {"fingers": int(g["charts"].shape[2]) if "charts" in g else 0,
                     "actions": int(g["charts"].shape[1]) if "charts" in g else 0,
                     "resolution": int(g["sdf"].shape[1]) if "sdf" in g else 0}
        self._g = None

    def __len__(self) -> int:
        return len(self.indices)

    def _group(self):
        from t2s_data.store import open_store

        if self._g is None:
            self._g = open_store(self.store, "r")
        return self._g

    def __getitem__(self, i: int) -> dict[str, Any]:
        index = int(self.indices[i])
        g = self._group()
        item = {"latent": torch.from_numpy(np.asarray(g["latent"][index], np.float32)), "index": index}
        for s in self.sources:
            item[s] = torch.from_numpy(np.ascontiguousarray(CONDITIONS[s].load(g, index)))
        return item

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_g"] = None
        return d

    def latent_std(self, limit: int = 256) -> float:
        g = self._group()
        z = np.stack([np.asarray(g["latent"][int(j)], np.float32) for j in self.indices[:limit]])
        return float(z.std())


def _vqvae_for_latents(vqvae: Path, attrs: dict[str, Any]) -> Path:
    """The checkpoint of run/file ``vqvae`` that encoded the store's latents (by SHA-256); CheckpointError if none."""
    from ..checkpoint import list_checkpoints, resolve_checkpoint, sha256_file

    want = attrs.get("checkpoint_sha256")
    p = Path(vqvae).expanduser()
    cands = [c for _, c in list_checkpoints(p)] if p.is_dir() else [resolve_checkpoint(p)]
    if not cands:
        resolve_checkpoint(p)  # raises with the fix
    if want is None:
        return cands[-1]
    for c in reversed(cands):
        if sha256_file(c) == want:
            return c
    raise CheckpointError(f"the store's latents were encoded with VQ-VAE checkpoint sha256 {want[:12]}… "
                          f"({attrs.get('checkpoint', '?')}); --vqvae {vqvae} holds no such checkpoint. Give that "
                          "run, or re-encode with `t2s-data encode --force --checkpoint RUN`")


# ---------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DiffusionResult:
    out: Path
    step: int
    resumed_from: int
    checkpoint: Path
    metrics: dict[str, float]
    seconds: float
    parameters: int


def step_generator(seed: int, step: int) -> torch.Generator:
    """The CPU generator of all random draws of optimiser step ``step`` (0-based)."""
    return torch.Generator().manual_seed(seed * 1_000_003 + step + 7_919)


def build_model(cfg: DiffusionTrainConfig, info: dict[str, Any], latent_shape: Sequence[int],
                latent_scale: float) -> LatentDiffusion:
    from ..models.unet3d import UNet3DConfig

    names = MODES[cfg.mode]
    base = UNet3DConfig.from_dict(cfg.unet)
    L = sum(CONDITIONS[n].n_tokens(cfg, info) for n in names)
    from ..models.touch_grid import SPATIAL_CHANNELS

    hybrid = getattr(cfg, "conditioning", "crossattn") == "hybrid"
    C = int(latent_shape[0])
    unet = {**base.to_dict(), "in_channels": C + (SPATIAL_CHANNELS if hybrid else 0), "out_channels": C,
            "latent_size": int(latent_shape[1]), "null_tokens": L}
    UNet3DConfig.from_dict(unet).validate()
    enc = {"touch": {**cfg.touch, "dim": base.context_dim}, "view": {**cfg.view, "dim": base.context_dim}}
    spatial = None
    if hybrid:  # the T-SDF resolution the latent grid covers (the store's `sdf`; 4 × latent by default)
        spatial = {"channels": SPATIAL_CHANNELS, "resolution": int(info.get("resolution") or 4 * int(latent_shape[1]))}
    return LatentDiffusion(cfg.mode, unet, {n: enc[n] for n in names},
                           {"max_grasps": cfg.max_grasps, "min_grasps": cfg.min_grasps}, latent_scale,
                           conditioning="hybrid" if hybrid else "crossattn", spatial=spatial)


def diffusion_loss(model: LatentDiffusion, scheduler, batch: dict[str, Any], generator: torch.Generator,
                   p_uncond: float = 0.0, p_modality: float = 0.0, device="cpu") -> torch.Tensor:
    """Steps 2–4 of the module docstring on one batch; every draw from ``generator``."""
    z0 = batch["latent"].to(device) * model.latent_scale
    B = z0.shape[0]
    cond = {n: batch[n] for n in MODES[model.mode]}
    ctx = model.context(cond, train=True, generator=generator, p_modality=p_modality)
    drop = torch.rand(B, generator=generator) < p_uncond
    t = torch.randint(0, 1000 if scheduler is None else scheduler.T, (B,), generator=generator)
    eps = torch.randn(z0.shape, generator=generator).to(device=z0.device, dtype=z0.dtype)
    zt = scheduler.q_sample(z0, eps, t)
    pred = model(zt, t.to(device), ctx, drop.to(device))
    return torch.mean((pred - scheduler.training_target(z0, eps, t)) ** 2)


class _LossModule(nn.Module):
    """``diffusion_loss`` as a module, so that DistributedDataParallel can wrap one forward = one loss."""

    def __init__(self, model: LatentDiffusion, scheduler, p_uncond: float, p_modality: float, device):
        super().__init__()
        self.model, self.scheduler, self.p_uncond, self.p_modality, self.device = (model, scheduler, p_uncond,
                                                                                   p_modality, device)

    def forward(self, batch: dict[str, Any], generator: torch.Generator) -> torch.Tensor:
        return diffusion_loss(self.model, self.scheduler, batch, generator, self.p_uncond, self.p_modality, self.device)


def run(cfg: DiffusionTrainConfig, progress: Callable[[int], Any] | None = None) -> DiffusionResult:
    """Train (or resume) the diffusion model of ``cfg``; returns the last step's metrics.

    Under ``torchrun`` the run is data-parallel (t2s_train/distributed.py): each rank takes its share
    of a global batch of world_size × batch_size, gradients are averaged, rank 0 writes the run folder.
    """
    from .. import distributed as ddp
    from ..checkpoint import resolve_device

    cfg.validate()
    t_start = time.perf_counter()
    return ddp.launch(resolve_device(cfg.device), lambda dist_ctx, device: _train(cfg, progress, dist_ctx, device, t_start))


def _train(cfg: DiffusionTrainConfig, progress, dist_ctx, device: torch.device, t_start: float) -> DiffusionResult:
    from .. import distributed as ddp
    from ..checkpoint import (checkpoint_name, latest_checkpoint, load_checkpoint, metrics_io, open_run_folder,
                              save_checkpoint)
    from ..data import StepBatchSampler
    from ..diffusion import DDIMScheduler, ScheduleConfig
    from ..models.unet3d import parameter_count

    ds = LatentDataset(cfg.store, "train", MODES[cfg.mode])
    if len(ds) == 0:
        raise StoreError(f"store {cfg.store} has no object in the train split with an ok latent"
                         f"{' and ' + ', '.join(MODES[cfg.mode]) + ' condition' if MODES[cfg.mode] else ''}; "
                         "see `t2s-data info`")
    vq_ckpt = _vqvae_for_latents(cfg.vqvae, ds.latent_attrs)
    if "touch" in MODES[cfg.mode] and cfg.max_grasps > ds.info["actions"]:
        raise ConfigError(f"max_grasps {cfg.max_grasps} exceeds the store's {ds.info['actions']} actions")
    out = open_run_folder(cfg, write=dist_ctx.is_main)
    if len(ds) < dist_ctx.world_size:
        raise ConfigError(f"{len(ds)} training objects cannot be shared by {dist_ctx.world_size} data-parallel ranks")

    torch.manual_seed(cfg.seed)
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    latest = latest_checkpoint(out)
    ck = load_checkpoint(latest) if latest is not None else None
    scale = float(ck["model"]["latent_scale"]) if ck else 1.0 / max(ds.latent_std(), 1e-8)
    model = build_model(cfg, ds.info, ds.latent_shape, scale).to(device)
    scheduler = DDIMScheduler(ScheduleConfig.from_dict(cfg.schedule))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas))
    step = 0
    if ck is not None:
        if ck.get("model_config") != model.model_config():
            raise CheckpointError(f"{latest} holds another model config than --out's config.json (e.g. another "
                                  "store's chart count); choose a new --out")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
        log.info("resuming from %s (step %d)", latest, step)
    else:  # a new run: touch / view tokens start from the contrastive encoders (Eq. 3)
        from .contrastive import init_touch_encoder, init_view_encoder

        if cfg.touch_encoder is not None:
            init_touch_encoder(model, cfg.touch_encoder, ds.latent_shape, ds.info["fingers"],
                               ds.latent_attrs.get("checkpoint_sha256"))
        if cfg.view_encoder is not None:
            init_view_encoder(model, cfg.view_encoder, ds.latent_shape, ds.latent_attrs.get("checkpoint_sha256"))
    resumed_from = step
    rows: list[dict[str, Any]] = metrics_io(out / "metrics.csv", METRIC_COLUMNS, upto=step)
    sampler = StepBatchSampler(len(ds), cfg.batch_size * dist_ctx.world_size, cfg.seed, cfg.steps, start_step=step)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=ddp.ShardedBatches(sampler, dist_ctx), num_workers=0)
    loss_fn = ddp.wrap(_LossModule(model, scheduler, cfg.p_uncond, cfg.p_modality, device), dist_ctx, device)
    ck_path, last = latest, {}

    def checkpoint(s: int) -> Path:
        p = out / checkpoint_name(s)
        save_checkpoint(p, {"model_name": "diffusion", "model_config": model.model_config(),
                            "model": model.state_dict(), "optimizer": opt.state_dict(), "step": s,
                            "schedule": scheduler.config.to_dict(), "train_config": cfg.to_dict(),
                            "vqvae_checkpoint": str(vq_ckpt),
                            "latent_sha256": ds.latent_attrs.get("checkpoint_sha256"),
                            "latent_shape": list(ds.latent_shape), "touch_encoder": cfg.to_dict()["touch_encoder"],
                            "view_encoder": cfg.to_dict()["view_encoder"]})
        metrics_io(out / "metrics.csv", METRIC_COLUMNS, rows)
        return p

    model.train()
    with (progress(cfg.steps - step) if progress is not None else nullcontext(lambda n=1: None)) as advance:
        for batch in loader:
            gen = step_generator(ddp.rank_seed(cfg.seed, dist_ctx), step)
            loss = loss_fn(batch, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            last = {"step": step, "epoch": (step - 1) // sampler.per_epoch, "lr": cfg.lr,
                    "loss": ddp.mean(float(loss.detach()), dist_ctx, device)}
            if step % cfg.log_every == 0 or step == cfg.steps:
                rows.append({**{k: (repr(float(v)) if isinstance(v, float) else v) for k, v in last.items()},
                             "seconds": f"{time.perf_counter() - t_start:.2f}"})
            if step % cfg.ckpt_every == 0 or step == cfg.steps:
                if dist_ctx.is_main:
                    ck_path = checkpoint(step)
                ddp.barrier(dist_ctx)
                ck_path = out / checkpoint_name(step)
            advance(1)
    ddp.check_in_sync(model, dist_ctx, device)
    if ck_path is None:
        raise CheckpointError(f"no checkpoint was written to {out}")
    if step == resumed_from and rows:
        last = {k: float(v) for k, v in rows[-1].items() if v not in ("", None) and k != "seconds"}
    return DiffusionResult(out, step, resumed_from, ck_path, last, time.perf_counter() - t_start,
                           parameter_count(model))


# ---------------------------------------------------------------------------------------------------
# Loading and sampling
# ---------------------------------------------------------------------------------------------------
def load_diffusion(path: Path, device: str | torch.device = "cpu"):
    """(model in eval mode, scheduler, checkpoint payload) of a diffusion checkpoint or run folder."""
    from ..checkpoint import load_checkpoint, resolve_checkpoint
    from ..diffusion import DDIMScheduler, ScheduleConfig

    path = resolve_checkpoint(path)
    payload = load_checkpoint(path)
    if payload.get("model_name") != "diffusion":
        raise CheckpointError(f"{path} holds a {payload.get('model_name', 'vqvae')!r} model, not a diffusion model")
    model = LatentDiffusion.from_config(payload["model_config"])
    model.load_state_dict(payload["model"])
    return model.to(device).eval(), DDIMScheduler(ScheduleConfig.from_dict(payload["schedule"])), payload


def touch_condition(charts: np.ndarray, actions: Sequence[int], max_grasps: int) -> np.ndarray:
    """One object's charts (A, F, 25, 4) and the actions touched → model input (max_grasps · F, 25, 4), rest zero."""
    charts = np.asarray(charts, np.float32)
    if len(actions) > max_grasps:
        raise ConfigError(f"{len(actions)} grasps given, the model was trained with at most {max_grasps}")
    out = np.zeros((max_grasps,) + charts.shape[1:], np.float32)
    if len(actions):
        out[: len(actions)] = charts[np.asarray(actions, np.int64)]
    return out.reshape((-1,) + charts.shape[2:])


@torch.no_grad()
def sample(model: LatentDiffusion, scheduler, cond: dict[str, Any] | None, n: int | None = None,
           steps: int = 100, guidance: float = 1.0, eta: float = 0.0, seed: int = 0) -> torch.Tensor:
    """DDIM samples (B, C, r, r, r) float32 in the VQ-VAE's latent units (the store's `latent`).

    cond : {source: batch} of the model's mode (touch: (B, K, 25, 4) token-ready charts, e.g. from
    ``touch_condition``, or per-object (B, A, F, 25, 4); view: (B, H, W, 3) uint8), or None for
    unconditional samples (then give n). Guidance ε = ε_u + s (ε_c − ε_u) with s = ``guidance``
    (s = 1: conditional only; PROTOCOLS.md); ``steps`` DDIM steps with η = ``eta`` (PROTOCOLS.md:
    100–200, η = 0). Draws come from a generator seeded with ``seed``.
    """
    from ..diffusion import classifier_free_guidance, ddim_sample

    p = next(model.parameters())
    gen = torch.Generator().manual_seed(seed)
    ctx = None
    if cond is not None:
        cond = {k: torch.as_tensor(np.asarray(v)) if not torch.is_tensor(v) else v for k, v in cond.items()}
        ctx = model.context(cond, train=False, generator=gen)
        n = len(ctx)
    if n is None:
        raise ConfigError("sample: give cond or n")
    shape = (n, model.latent_channels) + (model.unet.config.latent_size,) * 3

    def eps_fn(x, t):
        if ctx is None:
            return model(x, t, None)
        e_c = model(x, t, ctx)
        if guidance == 1.0:
            return e_c
        return classifier_free_guidance(model(x, t, None), e_c, guidance)

    z = ddim_sample(eps_fn, shape, scheduler, steps, eta=eta, generator=gen, device=p.device, dtype=p.dtype)
    return (z / model.latent_scale).float()


def decode_samples(vqvae, latents: torch.Tensor) -> np.ndarray:
    """Sampled latents (B, C, r, r, r) → T-SDFs (B, R, R, R) float32 through the VQ-VAE decoder (quantised first)."""
    from ..decode import decode_latent

    return decode_latent(vqvae, latents)
