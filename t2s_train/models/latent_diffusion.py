"""The conditional latent diffusion model (paper Eq. 2): condition sources, the condition, ``LatentDiffusion``.

Model side only (diffusers' model / scheduler / pipeline split): the training recipe is
``t2s_train.recipes.diffusion``, the DDIM sampling and decoding ``t2s_train.inference``, the
scheduler ``t2s_train.diffusion``, the store datasets ``t2s_train.data``.

Shapes: latents z (B, C, r, r, r) (the VQ-VAE's, ×``latent_scale``); condition tokens (B, L, d)
with d = the UNet's context_dim; touch charts (B, K, 25, 4) token-ready or (B, A, F, 25, 4) per
object; views (B, H, W, 3) uint8; the hybrid spatial touch grid (B, S, r, r, r).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, StoreError

MODES: dict[str, tuple[str, ...]] = {"T": ("touch",), "V": ("view",), "TV": ("touch", "view")}
"""Diffusion modes: the condition sources (``CONDITIONS``) each one concatenates."""

TOUCH_MODES = ("grasp", "poke")
"""Which touches the touch condition reads: ActiveVT grasps (`charts`) or TouchSDF single-sensor pokes
(`charts_poke`); the model records a non-default one in its ``token_cfg`` ("touch_mode")."""

CONDITIONING = ("crossattn", "hybrid")
"""How the touch condition enters the UNet: ``crossattn`` = tokens by cross-attention (the paper);
``hybrid`` = LDM's hybrid: also a spatial touch grid (models/touch_grid.py) concatenated to z_t."""

TOKEN_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {"touch": {"width": 64}, "view": {"width": 64, "stages": 4, "image_size": 256, "token_grid": 8}},
    "tiny": {"touch": {"width": 16}, "view": {"width": 8, "stages": 3, "image_size": 128, "token_grid": 4}},
}
"""Touch / view token configs per preset (dim = the UNet's context_dim); the contrastive encoders match them."""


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

    def build(self, cfg: Any, dim: int, info: dict[str, Any]) -> nn.Module:
        raise NotImplementedError

    def n_tokens(self, cfg: Any, info: dict[str, Any]) -> int:
        raise NotImplementedError

    def select(self, raw: torch.Tensor, generator: torch.Generator | None, cfg: dict[str, Any]) -> torch.Tensor:
        """The model input of a raw batch (touch: per-object charts → a random grasp subset); default as is."""
        return raw

    def tokens(self, module: nn.Module, raw: torch.Tensor, train: bool, generator: torch.Generator | None,
               cfg: dict[str, Any]) -> torch.Tensor:
        raise NotImplementedError


class TouchCondition(ConditionSource):
    """`charts` (N, A, F, 25, 4) → touch tokens (one per chart of max_grasps grasps × F fingers).

    ``touch_mode`` "poke" reads `charts_poke` (N, P, 1, 25, 4) instead: one poke = one action of one
    chart, so max_grasps counts pokes (docs/protocols.md, "ShapeNet pokes")."""

    name = "touch"
    stage_hint = "t2s-data charts --store {store}"

    def __init__(self, touch_mode: str = "grasp"):
        from t2s_data.charts import array_name, stage_name

        if touch_mode not in TOUCH_MODES:
            raise ConfigError(f"touch mode must be one of {', '.join(TOUCH_MODES)}, got {touch_mode!r}")
        self.touch_mode = touch_mode
        self.array = array_name(touch_mode, "checkpoint")  # charts / charts_poke
        self.status = stage_name(touch_mode, "checkpoint")  # status/charts / status/charts-poke
        if touch_mode != "grasp":
            self.stage_hint = f"t2s-data charts --store {{store}} --mode {touch_mode} --checkpoint RUN"

    def build(self, cfg, dim, info):
        from .touch_tokens import TouchTokenConfig, TouchTokenizer

        return TouchTokenizer(TouchTokenConfig.from_dict({**cfg.touch, "dim": dim}))

    def n_tokens(self, cfg, info):
        return cfg.max_grasps * int(info["fingers"])

    def select(self, raw, generator, cfg):
        from .touch_tokens import select_grasps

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
        from .view_tokens import ViewTokenConfig, ViewTokenizer

        return ViewTokenizer(ViewTokenConfig.from_dict({**cfg.view, "dim": dim}))

    def n_tokens(self, cfg, info):
        from .view_tokens import ViewTokenConfig

        return ViewTokenConfig.from_dict(cfg.view).tokens

    def tokens(self, module, raw, train, generator, cfg):
        return module(raw)


CONDITIONS: dict[str, ConditionSource] = {"touch": TouchCondition(), "view": ViewCondition()}
"""Registry of condition sources by name; a mode (``MODES``) lists the sources it concatenates."""

_POKE_TOUCH = TouchCondition("poke")


def condition_source(name: str, touch_mode: str = "grasp") -> ConditionSource:
    """The source ``name`` of ``CONDITIONS``, its touch charts read from the ``touch_mode``'s array
    (grasp: `charts`, poke: `charts_poke`); tokens are made the same way for both."""
    if name == "touch" and touch_mode != "grasp":
        if touch_mode != "poke":
            raise ConfigError(f"touch mode must be one of {', '.join(TOUCH_MODES)}, got {touch_mode!r}")
        return _POKE_TOUCH
    return CONDITIONS[name]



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
        from .touch_grid import SPATIAL_CHANNELS
        from .touch_tokens import TouchTokenConfig, TouchTokenizer
        from .unet3d import UNet3D, UNet3DConfig
        from .view_tokens import ViewTokenConfig, ViewTokenizer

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
    def touch_mode(self) -> str:
        """The touches its touch condition was trained on (``TOUCH_MODES``; absent in token_cfg = grasp)."""
        return str(self.token_cfg.get("touch_mode", "grasp"))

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
        from .touch_grid import touch_grid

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


def build_model(cfg, info: dict[str, Any], latent_shape: Sequence[int], latent_scale: float) -> LatentDiffusion:
    """A new ``LatentDiffusion`` of a ``DiffusionTrainConfig`` (mode, unet, touch, view, max/min_grasps,
    conditioning) for a store's ``info`` ({"fingers", "actions", "resolution"}) and latent shape (C, r, r, r)."""
    from .unet3d import UNet3DConfig

    names = MODES[cfg.mode]
    base = UNet3DConfig.from_dict(cfg.unet)
    L = sum(CONDITIONS[n].n_tokens(cfg, info) for n in names)
    from .touch_grid import SPATIAL_CHANNELS

    hybrid = getattr(cfg, "conditioning", "crossattn") == "hybrid"
    C = int(latent_shape[0])
    unet = {**base.to_dict(), "in_channels": C + (SPATIAL_CHANNELS if hybrid else 0), "out_channels": C,
            "latent_size": int(latent_shape[1]), "null_tokens": L}
    UNet3DConfig.from_dict(unet).validate()
    enc = {"touch": {**cfg.touch, "dim": base.context_dim}, "view": {**cfg.view, "dim": base.context_dim}}
    spatial = None
    if hybrid:  # the T-SDF resolution the latent grid covers (the store's `sdf`; 4 × latent by default)
        spatial = {"channels": SPATIAL_CHANNELS, "resolution": int(info.get("resolution") or 4 * int(latent_shape[1]))}
    token_cfg = {"max_grasps": cfg.max_grasps, "min_grasps": cfg.min_grasps}
    touch_mode = getattr(cfg, "touch_mode", "grasp")
    if touch_mode != "grasp" and "touch" in names:  # grasp models keep the model config they always had
        token_cfg["touch_mode"] = touch_mode
    return LatentDiffusion(cfg.mode, unet, {n: enc[n] for n in names}, token_cfg, latent_scale,
                           conditioning="hybrid" if hybrid else "crossattn", spatial=spatial)
