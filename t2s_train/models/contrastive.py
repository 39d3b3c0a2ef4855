"""Contrastive touch encoder (issue 6, paper Eq. 3): MoCo between touch charts and shape latents.

Notation (He et al. 2020, MoCo; Touch2Shape Eq. 3):

    q    = normalize(h_q(f_q(charts)))          query: touch-token encoder, pooled over the present charts
    k+   = normalize(h_k(g_k(latent)))          positive key: the momentum latent encoder on the same object
    k_i  = queue of K earlier keys (negatives)
    L_cl = −log exp(q·k+ / τ) / (exp(q·k+ / τ) + Σ_i exp(q·k_i / τ))                        (Eq. 3)
    θ_k ← m θ_k + (1 − m) θ                                                                (MoCo Eq. 2)

f_q is a ``TouchTokenizer`` (the same module as the diffusion's touch tokens, so its weights can
initialise them) and ``pooled`` gives its (B, d) feature. g is ``LatentEncoder`` (3 × r³ latent →
d), reused by the exploration policy (``encode_latent``). The keys come from the momentum copy g_k
of g; g itself is trained by the symmetric term (latent queries against a queue of momentum touch
keys, ``symmetric=True``): with keys only, g would never receive a gradient and its momentum copy
would stay at its initialisation. Queue entries of the same object as a query are masked out of
its negatives (``queue_ids``): on a small set the queue holds the same object again.

``modality`` picks the query encoder f_q (``QUERY_ENCODERS``): "touch" (default; the charts above)
or "view" — the diffusion's ``ViewTokenizer`` on the initial RGB view (B, H, W, 3) uint8, its
tokens mean-pooled to the (B, d) feature (the ablation's "V + CL"). The MoCo machinery and the
latent key encoder are the same. The query modules are named after the modality (``touch``,
``touch_proj``, ``touch_k``, ``touch_proj_k``, ``queue_touch``; ``view``, … for views), so touch
checkpoints from before the view variant load unchanged, and a model config without ``modality``
is a touch model.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import ConfigError
from .touch_tokens import TouchTokenConfig, TouchTokenizer
from .view_tokens import ViewTokenConfig, ViewTokenizer


@dataclass(frozen=True)
class LatentEncoderConfig:
    in_channels: int = 3  # the VQ-VAE's z_channels
    latent_size: int = 16  # r of the (C, r, r, r) latent
    width: int = 32  # channels of the first conv; doubled at each stride-2 level
    levels: int = 2  # stride-2 3³ convs (16³ → 8³ → 4³)
    dim: int = 64  # output feature

    def validate(self) -> None:
        if min(self.in_channels, self.latent_size, self.width, self.dim) < 1 or self.levels < 0:
            raise ConfigError(f"latent encoder: positive sizes and levels ≥ 0 expected, got {self}")
        if self.latent_size % (2 ** self.levels):
            raise ConfigError(f"latent encoder: latent_size {self.latent_size} not divisible by 2^{self.levels}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "LatentEncoderConfig":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


POOL = 2  # the latent encoder's last feature grid is average-pooled to POOL³ cells


class LatentEncoder(nn.Module):
    """Shape latent (B, C, r, r, r) → feature (B, dim): 3³ convs, stride-2 levels, average pool to 2³, MLP."""

    def __init__(self, config: LatentEncoderConfig | None = None):
        super().__init__()
        self.config = cfg = config or LatentEncoderConfig()
        cfg.validate()
        layers: list[nn.Module] = [nn.Conv3d(cfg.in_channels, cfg.width, 3, padding=1), nn.SiLU()]
        c = cfg.width
        for _ in range(cfg.levels):
            layers += [nn.Conv3d(c, 2 * c, 3, stride=2, padding=1), nn.SiLU()]
            c *= 2
        # no per-sample normalisation (it would remove the latent's overall level, i.e. much of the shape's size),
        # and a 2³ pooled grid rather than a global mean, so the feature keeps where the shape is
        layers.append(nn.AdaptiveAvgPool3d(POOL))
        self.body = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(c * POOL ** 3, cfg.dim), nn.SiLU(), nn.Linear(cfg.dim, cfg.dim))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        if z.ndim != 5 or z.shape[1] != cfg.in_channels or tuple(z.shape[2:]) != (cfg.latent_size,) * 3:
            raise ValueError(f"latent must be (B, {cfg.in_channels}, {cfg.latent_size}, {cfg.latent_size}, "
                             f"{cfg.latent_size}), got {tuple(z.shape)}")
        p = next(self.parameters())
        return self.head(self.body(z.to(device=p.device, dtype=p.dtype)).flatten(1))


@dataclass(frozen=True)
class QueryEncoder:
    """A query modality: its token config / module (the diffusion's condition encoder) and the (B, d) pooling."""

    config: type
    module: type
    pool: Callable[[nn.Module, torch.Tensor], torch.Tensor]
    inputs: str  # what the query encoder reads (error messages, docs)


QUERY_ENCODERS: dict[str, QueryEncoder] = {
    # mean of the present charts' tokens (zeros if none)
    "touch": QueryEncoder(TouchTokenConfig, TouchTokenizer, lambda m, x: m.pooled(x), "charts (B, K, 25, 4)"),
    # mean of the token_grid² view tokens (average-pooled features + the mean position embedding)
    "view": QueryEncoder(ViewTokenConfig, ViewTokenizer, lambda m, x: m(x).mean(1), "rgb (B, H, W, 3) uint8"),
}
"""Query encoders of the contrastive model by modality (``MoCoConfig.modality``)."""


@dataclass(frozen=True)
class MoCoConfig:
    touch: dict[str, Any] = field(default_factory=dict)  # TouchTokenConfig (modality "touch")
    latent: dict[str, Any] = field(default_factory=dict)  # LatentEncoderConfig
    proj_dim: int = 32  # dimension of q and k (after the projection heads)
    queue_size: int = 64  # K negatives
    temperature: float = 0.1  # τ
    momentum: float = 0.99  # m
    symmetric: bool = True  # also latent queries against momentum query-encoder keys (trains g)
    modality: str = "touch"  # QUERY_ENCODERS: "touch" (charts) or "view" (the initial RGB view)
    view: dict[str, Any] = field(default_factory=dict)  # ViewTokenConfig (modality "view")

    def validate(self) -> None:
        if self.modality not in QUERY_ENCODERS:
            raise ConfigError(f"MoCo: modality must be one of {', '.join(QUERY_ENCODERS)}, got {self.modality!r}")
        if self.proj_dim < 1 or self.queue_size < 1:
            raise ConfigError(f"MoCo: proj_dim and queue_size ≥ 1 expected, got {self.proj_dim}, {self.queue_size}")
        if not self.temperature > 0:
            raise ConfigError(f"MoCo: temperature τ must be > 0, got {self.temperature}")
        if not 0 <= self.momentum < 1:
            raise ConfigError(f"MoCo: momentum m must be in [0, 1), got {self.momentum}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MoCoConfig":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


def _proj(din: int, dout: int) -> nn.Module:
    """Projection head with BatchNorm (MoCo v2/v3): it removes the component all objects share, which otherwise
    dominates the features of similar shapes and lets q·k ignore which object it is."""
    return nn.Sequential(nn.Linear(din, din), nn.BatchNorm1d(din), nn.SiLU(), nn.Linear(din, dout))



class TouchShapeMoCo(nn.Module):
    """Queries of the modality's encoder, latent keys, momentum encoders, queues; ``loss(x, latent, ids)`` is Eq. 3.

    ``x`` is what the query encoder reads: touch charts (B, K, 25, 4) or views (B, H, W, 3) uint8.
    """

    def __init__(self, config: MoCoConfig):
        super().__init__()
        config.validate()
        self.config = config
        self.modality = q = config.modality
        spec = QUERY_ENCODERS[q]
        self.add_module(q, spec.module(spec.config.from_dict(getattr(config, q))))
        self.latent = LatentEncoder(LatentEncoderConfig.from_dict(config.latent))
        qd, ld = self.query_encoder.config.dim, self.latent.config.dim
        self.add_module(f"{q}_proj", _proj(qd, config.proj_dim))
        self.latent_proj = _proj(ld, config.proj_dim)
        # momentum copies (no gradient)
        self.latent_k, self.latent_proj_k = copy.deepcopy(self.latent), copy.deepcopy(self.latent_proj)
        self.add_module(f"{q}_k", copy.deepcopy(self.query_encoder))
        self.add_module(f"{q}_proj_k", copy.deepcopy(self.query_proj))
        for m in self.momentum_modules():
            for p in m.parameters():
                p.requires_grad_(False)
        K = config.queue_size
        self.register_buffer("queue_latent", F.normalize(torch.randn(config.proj_dim, K), dim=0))
        self.register_buffer(f"queue_{q}", F.normalize(torch.randn(config.proj_dim, K), dim=0))
        self.register_buffer("queue_ids", torch.full((K,), -1, dtype=torch.long))  # object of each entry (-1: random)
        self.register_buffer("queue_ptr", torch.zeros((), dtype=torch.long))
        # store latents × latent_scale (1 / std of the train latents, as the diffusion's) enter the latent encoder
        self.register_buffer("latent_scale", torch.tensor(1.0))

    # the query modules, by the modality's names (touch, touch_proj, touch_k, touch_proj_k, queue_touch; view, …)
    @property
    def query_encoder(self) -> nn.Module:
        return getattr(self, self.modality)

    @property
    def query_proj(self) -> nn.Module:
        return getattr(self, f"{self.modality}_proj")

    @property
    def query_encoder_k(self) -> nn.Module:
        return getattr(self, f"{self.modality}_k")

    @property
    def query_proj_k(self) -> nn.Module:
        return getattr(self, f"{self.modality}_proj_k")

    @property
    def queue_query(self) -> torch.Tensor:
        return getattr(self, f"queue_{self.modality}")

    def model_config(self) -> dict[str, Any]:
        q = self.modality
        d = {q: self.query_encoder.config.to_dict(), "latent": self.latent.config.to_dict(),
             **{k: v for k, v in self.config.to_dict().items() if k not in ("touch", "view", "latent", "modality")}}
        if q != "touch":  # absent = touch (the checkpoints before the view variant)
            d["modality"] = q
        return d

    @classmethod
    def from_config(cls, d: dict[str, Any]) -> "TouchShapeMoCo":
        return cls(MoCoConfig.from_dict(d))

    def online_modules(self) -> list[nn.Module]:
        return [self.latent, self.latent_proj, self.query_encoder, self.query_proj]

    def momentum_modules(self) -> list[nn.Module]:
        return [self.latent_k, self.latent_proj_k, self.query_encoder_k, self.query_proj_k]

    @torch.no_grad()
    def momentum_update(self) -> None:
        """θ_k ← m θ_k + (1 − m) θ for each momentum module (MoCo Eq. 2)."""
        m = self.config.momentum
        for on, mo in zip(self.online_modules(), self.momentum_modules()):
            for p, pk in zip(on.parameters(), mo.parameters()):
                pk.mul_(m).add_(p.detach(), alpha=1 - m)

    @torch.no_grad()
    def enqueue(self, k_latent: torch.Tensor, k_query: torch.Tensor, ids: torch.Tensor) -> None:
        """Replace the oldest B entries of both queues (FIFO, a ring buffer of size K)."""
        K, B = self.config.queue_size, k_latent.shape[0]
        idx = (self.queue_ptr + torch.arange(B, device=self.queue_ptr.device)) % K
        self.queue_latent[:, idx] = k_latent.t().to(self.queue_latent.dtype)
        self.queue_query[:, idx] = k_query.t().to(self.queue_query.dtype)
        self.queue_ids[idx] = ids.to(self.queue_ids.device)
        self.queue_ptr.fill_(int((self.queue_ptr + B) % K))

    def pooled(self, x: torch.Tensor, momentum: bool = False) -> torch.Tensor:
        """The (B, d) feature of the (momentum) query encoder: pooled touch tokens or mean view tokens."""
        return QUERY_ENCODERS[self.modality].pool(self.query_encoder_k if momentum else self.query_encoder, x)

    def query(self, x: torch.Tensor) -> torch.Tensor:
        """Unit queries q (B, proj_dim) of the online query encoder."""
        return F.normalize(self.query_proj(self.pooled(x)), dim=-1)

    @torch.no_grad()
    def query_key(self, x: torch.Tensor) -> torch.Tensor:
        """Unit keys (B, proj_dim) of the momentum query encoder (the symmetric term's positives)."""
        return F.normalize(self.query_proj_k(self.pooled(x, momentum=True)), dim=-1)

    def query_touch(self, charts: torch.Tensor) -> torch.Tensor:
        if self.modality != "touch":
            raise ValueError(f"query_touch: this contrastive model's queries are {self.modality}, not touch")
        return self.query(charts)

    def query_latent(self, latent: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.latent_proj(self.latent(latent)), dim=-1)

    @torch.no_grad()
    def latent_key(self, latent: torch.Tensor) -> torch.Tensor:
        """Unit keys k+ (B, proj_dim) of the momentum latent encoder; ``latent`` already × latent_scale."""
        return F.normalize(self.latent_proj_k(self.latent_k(latent)), dim=-1)

    def _info_nce(self, q, k_pos, queue, ids):
        """Eq. 3 over the batch: logits [q·k+, q·k_i] / τ, positive at index 0; same-object negatives masked."""
        l_pos = (q * k_pos).sum(-1, keepdim=True)
        l_neg = q @ queue.clone().detach()
        if ids is not None:
            l_neg = l_neg.masked_fill(ids[:, None].to(self.queue_ids.device) == self.queue_ids[None], float("-inf"))
        logits = torch.cat([l_pos, l_neg], dim=1) / self.config.temperature
        target = torch.zeros(q.shape[0], dtype=torch.long, device=q.device)
        return F.cross_entropy(logits, target), logits

    def loss(self, x: torch.Tensor, latent: torch.Tensor, ids: torch.Tensor | None = None,
             update: bool = True) -> dict[str, torch.Tensor]:
        """x = the query input (charts (B, K, 25, 4) or views (B, H, W, 3)), latent (B, C, r, r, r) in store units,
        ids (B,) object indices → {"loss", "loss_<modality>", "loss_latent", "acc"}.

        With ``update`` the momentum encoders step and the keys are enqueued after the loss
        (MoCo's order: the current keys are not negatives of their own batch).
        """
        latent = latent.to(self.latent_scale.device) * self.latent_scale
        if update:
            self.momentum_update()
        q = self.query(x)
        k_l, k_q = self.latent_key(latent), self.query_key(x)
        loss_q, logits = self._info_nce(q, k_l, self.queue_latent, ids)
        # acc: the positive strictly above every negative (ties count as misses)
        out = {f"loss_{self.modality}": loss_q, "acc": (logits[:, 0] > logits[:, 1:].amax(1)).float().mean()}
        if self.config.symmetric:
            loss_l, _ = self._info_nce(self.query_latent(latent), k_q, self.queue_query, ids)
            out["loss_latent"] = loss_l
            out["loss"] = 0.5 * (loss_q + loss_l)
        else:
            out["loss"] = loss_q
        if update:
            self.enqueue(k_l, k_q, ids if ids is not None else torch.full((q.shape[0],), -1, dtype=torch.long))
        return out

    @torch.no_grad()
    def encode_latent(self, latent: torch.Tensor, normalize: bool = False) -> torch.Tensor:
        """Latent (B, C, r, r, r) in store units (the `latent` array) → feature (B, dim), or the unit query if asked.

        The policy's state encoder (issue 7): the online latent encoder g, trained against touch keys.
        """
        z = torch.as_tensor(latent).to(self.latent_scale.device, torch.float32) * self.latent_scale
        return self.query_latent(z) if normalize else self.latent(z)
