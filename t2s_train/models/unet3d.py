"""3D UNet ε_θ(x_t, t, c) on the VQ-VAE latent (3 × 16³) with cross-attention to condition tokens.

Layout (LDM's openaimodel UNet as SDFusion uses it, in 3D; PROTOCOLS.md "3D VQ-VAE and latent
diffusion"):

    t → sinusoidal(ch) → Linear(4ch) → SiLU → Linear(4ch) = temb
    conv_in 3³ (in_channels → ch)
    down, level ℓ (channels ch·ch_mult[ℓ], downsampling factor ds = 2^ℓ):
        num_res_blocks × [ResBlock(temb) (+ SpatialTransformer if ds ∈ attention_ds)],
        then a stride-2 3³ conv (not after the last level)
    middle: ResBlock → SpatialTransformer → ResBlock
    up, levels reversed: (num_res_blocks + 1) × [concat skip → ResBlock (+ SpatialTransformer)],
        then ×2 nearest upsampling + 3³ conv (not after the first level)
    GroupNorm → SiLU → conv_out 3³ (→ out_channels) = ε_θ

    ResBlock           = GroupNorm → SiLU → conv 3³ → + Linear(SiLU(temb)) → GroupNorm → SiLU → dropout
                         → conv 3³ (zero-initialised), + (1³ conv) shortcut
    SpatialTransformer = GroupNorm → 1³ conv → tokens (B, r³, C) → [LN → self-attention, LN →
                         cross-attention to the context (B, L, context_dim), LN → GEGLU feed-forward],
                         each residual → 1³ conv, + input

Three options beyond SDFusion's layout (off in the ``paper`` preset, on in ``tiny``; docs/models.md
"Making the diffusion use its condition"):

    context_norm      LayerNorm(context_dim) on the present tokens before cross-attention (the touch
                      tokens have norm ≈ 0.7 at d = 64: their keys / values vanish beside the stream)
    pooled_context    temb += Linear(LN(mean of the present tokens)) (a zero-initialised projection;
                      Imagen's / SD-XL's pooled text embedding): the condition reaches every ResBlock
                      through its timestep projection, not only the attention levels
    query_pos         tokens += Linear(pe(voxel centre)) in every SpatialTransformer (pe: NeRF-style
                      sin / cos of the centre in [-1, 1]³, 4 octaves; zero-initialised Linear): a voxel
                      query knows where it is, so cross-attention can match it with a touch's position

The condition is a token sequence ``context`` (B, L, context_dim). For classifier-free guidance the
model holds a learned null sequence ``null_context`` (null_tokens, context_dim); ``context=None``
(or ``drop`` True for a row) uses it instead. Device and dtype follow the inputs; the model records
its constructor config (``UNet3DConfig``) so a checkpoint rebuilds it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import ConfigError


@dataclass(frozen=True)
class UNet3DConfig:
    """Constructor arguments of UNet3D (stored in every checkpoint and config.json)."""

    in_channels: int = 3
    out_channels: int = 3
    latent_size: int = 16
    model_channels: int = 224
    ch_mult: tuple[int, ...] = (1, 2, 4, 4)
    num_res_blocks: int = 2
    attention_ds: tuple[int, ...] = (2, 4)  # LDM's attention_resolutions: the downsampling factors with attention
    num_heads: int = 8
    num_head_channels: int = 0  # > 0: heads = channels // this at every level (LDM's num_head_channels), else num_heads
    context_dim: int = 768
    null_tokens: int = 1
    norm_groups: int = 32
    dropout: float = 0.0
    context_norm: bool = False  # LayerNorm on the condition tokens (docstring)
    pooled_context: bool = False  # the tokens' masked mean added to the timestep embedding (docstring)
    query_pos: bool = False  # positional encoding of the voxel queries in the transformers (docstring)

    def __post_init__(self):
        object.__setattr__(self, "ch_mult", tuple(int(m) for m in self.ch_mult))
        object.__setattr__(self, "attention_ds", tuple(int(m) for m in self.attention_ds))

    def validate(self) -> None:
        if not self.ch_mult:
            raise ConfigError("ch_mult must list at least one level")
        ds = 2 ** (len(self.ch_mult) - 1)
        if self.latent_size % ds:
            raise ConfigError(f"latent_size {self.latent_size} is not divisible by the UNet's downsampling {ds} "
                              f"(ch_mult {list(self.ch_mult)})")
        for name in ("in_channels", "out_channels", "model_channels", "num_heads", "context_dim", "null_tokens"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be ≥ 1, got {getattr(self, name)}")
        if self.num_head_channels < 0:
            raise ConfigError(f"num_head_channels must be ≥ 0 (0 = num_heads heads), got {self.num_head_channels}")
        for m in self.ch_mult:
            per = self.num_head_channels or None
            if per is not None and (self.model_channels * m) % per:
                raise ConfigError(f"model_channels × ch_mult ({self.model_channels * m}) must be divisible by "
                                  f"num_head_channels {per}")
            if per is None and (self.model_channels * m) % self.num_heads:
                raise ConfigError(f"model_channels × ch_mult ({self.model_channels * m}) must be divisible by "
                                  f"num_heads {self.num_heads}")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ch_mult"], d["attention_ds"] = list(self.ch_mult), list(self.attention_ds)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "UNet3DConfig":
        known = cls.__dataclass_fields__
        return cls(**{k: v for k, v in d.items() if k in known})


PRESETS: dict[str, UNet3DConfig] = {
    # SDFusion's UNet, its img2shape config (PROTOCOLS.md): model_channels 224, [1, 2, 4, 4], 2 res blocks,
    # attention at ds 2 and 4, num_head_channels 32 (7 / 14 / 28 heads), one transformer layer, context 768
    "paper": UNet3DConfig(num_head_channels=32),
    # CPU, minutes: 32 channels, two levels of attention (8³, 4³ and the middle)
    "tiny": UNet3DConfig(model_channels=32, ch_mult=(1, 2, 2), num_res_blocks=1, attention_ds=(2, 4), num_heads=4,
                         context_dim=64, norm_groups=8, context_norm=True, pooled_context=True, query_pos=True),
}


def get_preset(name: str, **overrides) -> UNet3DConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown UNet config {name!r}; available: {', '.join(sorted(PRESETS))}")
    d = PRESETS[name].to_dict()
    d.update({k: v for k, v in overrides.items() if v is not None})
    return UNet3DConfig.from_dict(d)


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) of integer or real timesteps t (B,) (Vaswani et al.; DDPM)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, 1)) if dim % 2 else emb


def _norm(c: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(c, groups), c, eps=1e-6)


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, temb: int, groups: int, dropout: float):
        super().__init__()
        self.norm1, self.conv1 = _norm(cin, groups), nn.Conv3d(cin, cout, 3, padding=1)
        self.temb = nn.Linear(temb, cout)
        self.norm2, self.drop = _norm(cout, groups), nn.Dropout(dropout)
        self.conv2 = nn.Conv3d(cout, cout, 3, padding=1)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)
        self.skip = nn.Conv3d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, temb):
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + self.temb(F.silu(temb))[:, :, None, None, None]
        h = self.conv2(self.drop(F.silu(self.norm2(h))))
        return self.skip(x) + h


class Attention(nn.Module):
    """Multi-head (scaled dot-product) attention of queries (B, N, C) to keys/values (B, L, Cc)."""

    def __init__(self, c: int, heads: int, context_dim: int | None = None):
        super().__init__()
        cc = context_dim or c
        self.heads = heads
        self.q, self.k, self.v = nn.Linear(c, c, bias=False), nn.Linear(cc, c, bias=False), nn.Linear(cc, c, bias=False)
        self.out = nn.Linear(c, c)

    def forward(self, x, context=None):
        context = x if context is None else context
        B, N, C = x.shape
        h = self.heads
        q = self.q(x).view(B, N, h, C // h).transpose(1, 2)
        k = self.k(context).view(B, context.shape[1], h, C // h).transpose(1, 2)
        v = self.v(context).view(B, context.shape[1], h, C // h).transpose(1, 2)
        o = F.scaled_dot_product_attention(q, k, v)
        return self.out(o.transpose(1, 2).reshape(B, N, C))


POS_FREQS = 4


def voxel_positions(X: int, Y: int, Z: int, device, dtype) -> torch.Tensor:
    """pe of the voxel centres (X·Y·Z, 3 + 6·POS_FREQS) in x-major order, centres in [-1, 1]³."""
    axes = [(torch.arange(n, device=device, dtype=dtype) + 0.5) / n * 2 - 1 for n in (X, Y, Z)]
    p = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    a = p[..., None] * (2.0 ** torch.arange(POS_FREQS, device=device, dtype=dtype)) * math.pi
    return torch.cat([p, torch.sin(a).flatten(1), torch.cos(a).flatten(1)], -1)


class SpatialTransformer(nn.Module):
    """Self-attention over the voxels, cross-attention to the context, feed-forward (one layer)."""

    def __init__(self, c: int, heads: int, context_dim: int, groups: int, query_pos: bool = False):
        super().__init__()
        self.pos = nn.Linear(3 + 6 * POS_FREQS, c) if query_pos else None
        if self.pos is not None:
            nn.init.zeros_(self.pos.weight)
            nn.init.zeros_(self.pos.bias)
        self.norm = _norm(c, groups)
        self.proj_in, self.proj_out = nn.Conv3d(c, c, 1), nn.Conv3d(c, c, 1)
        self.ln1, self.attn1 = nn.LayerNorm(c), Attention(c, heads)
        self.ln2, self.attn2 = nn.LayerNorm(c), Attention(c, heads, context_dim)
        self.ln3 = nn.LayerNorm(c)
        self.ff_in, self.ff_out = nn.Linear(c, 8 * c), nn.Linear(4 * c, c)  # GEGLU, inner 4c

    def forward(self, x, context):
        B, C, X, Y, Z = x.shape
        h = self.proj_in(self.norm(x)).flatten(2).transpose(1, 2)  # (B, r³, C)
        if self.pos is not None:
            h = h + self.pos(voxel_positions(X, Y, Z, h.device, h.dtype))[None]
        h = h + self.attn1(self.ln1(h))
        h = h + self.attn2(self.ln2(h), context)
        a, g = self.ff_in(self.ln3(h)).chunk(2, dim=-1)
        h = h + self.ff_out(a * F.gelu(g))
        return x + self.proj_out(h.transpose(1, 2).reshape(B, C, X, Y, Z))


class _Block(nn.Module):
    def __init__(self, res: ResBlock, attn: SpatialTransformer | None):
        super().__init__()
        self.res, self.attn = res, attn

    def forward(self, x, temb, context):
        x = self.res(x, temb)
        return self.attn(x, context) if self.attn is not None else x


class UNet3D(nn.Module):
    """ε_θ(x_t, t, context): x (B, C, r, r, r), t (B,) int64, context (B, L, context_dim) or None."""

    def __init__(self, config: UNet3DConfig):
        super().__init__()
        config.validate()
        self.config = cfg = config
        ch, g, temb = cfg.model_channels, cfg.norm_groups, 4 * cfg.model_channels
        self.time_mlp = nn.Sequential(nn.Linear(ch, temb), nn.SiLU(), nn.Linear(temb, temb))
        self.null_context = nn.Parameter(torch.randn(cfg.null_tokens, cfg.context_dim) * 0.02)
        self.context_ln = nn.LayerNorm(cfg.context_dim) if cfg.context_norm else None
        if cfg.pooled_context:
            self.pool_ln, self.pool_proj = nn.LayerNorm(cfg.context_dim), nn.Linear(cfg.context_dim, temb)
            nn.init.zeros_(self.pool_proj.weight)
            nn.init.zeros_(self.pool_proj.bias)
        else:
            self.pool_ln = self.pool_proj = None
        self.conv_in = nn.Conv3d(cfg.in_channels, ch, 3, padding=1)

        def heads(c):
            return c // cfg.num_head_channels if cfg.num_head_channels else cfg.num_heads

        def attn(c, ds):
            return (SpatialTransformer(c, heads(c), cfg.context_dim, g, cfg.query_pos) if ds in cfg.attention_ds
                    else None)

        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        skips, c = [ch], ch
        for lvl, m in enumerate(cfg.ch_mult):
            ds, blocks = 2 ** lvl, nn.ModuleList()
            for _ in range(cfg.num_res_blocks):
                blocks.append(_Block(ResBlock(c, ch * m, temb, g, cfg.dropout), attn(ch * m, ds)))
                c = ch * m
                skips.append(c)
            self.down.append(blocks)
            last = lvl == len(cfg.ch_mult) - 1
            self.downsample.append(nn.Identity() if last else nn.Conv3d(c, c, 3, stride=2, padding=1))
            if not last:
                skips.append(c)
        self.mid1 = ResBlock(c, c, temb, g, cfg.dropout)
        self.mid_attn = SpatialTransformer(c, heads(c), cfg.context_dim, g, cfg.query_pos)
        self.mid2 = ResBlock(c, c, temb, g, cfg.dropout)
        self.up = nn.ModuleList()
        self.upsample = nn.ModuleList()
        for lvl, m in reversed(list(enumerate(cfg.ch_mult))):
            ds, blocks = 2 ** lvl, nn.ModuleList()
            for _ in range(cfg.num_res_blocks + 1):
                blocks.append(_Block(ResBlock(c + skips.pop(), ch * m, temb, g, cfg.dropout), attn(ch * m, ds)))
                c = ch * m
            self.up.append(blocks)
            self.upsample.append(nn.Conv3d(c, c, 3, padding=1) if lvl > 0 else nn.Identity())
        self.norm_out = _norm(c, g)
        self.conv_out = nn.Conv3d(c, cfg.out_channels, 3, padding=1)

    def null(self, batch: int) -> torch.Tensor:
        """The learned null condition (batch, null_tokens, context_dim)."""
        return self.null_context[None].expand(batch, -1, -1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, context: torch.Tensor | None = None,
                drop: torch.Tensor | None = None) -> torch.Tensor:
        """ε_θ (B, out_channels, r, r, r). ``drop`` (B,) bool: rows that get the null condition instead.

        A context shorter or longer than ``null_tokens`` is fine (cross-attention takes any L), but
        rows of one batch share L, so ``drop`` needs context's L == null_tokens.
        """
        B = x.shape[0]
        if context is None:
            context = self.null(B)
        elif drop is not None:
            if context.shape[1] != self.config.null_tokens:
                raise ValueError(f"drop needs a context of null_tokens = {self.config.null_tokens} tokens, "
                                 f"got {context.shape[1]}")
            context = torch.where(drop.to(context.device)[:, None, None], self.null(B).to(context.dtype), context)
        context = context.to(x.dtype)
        temb = self.time_mlp(timestep_embedding(t, self.config.model_channels).to(x.dtype))
        if self.pool_proj is not None or self.context_ln is not None:
            present = (context.abs().amax(-1) > 0).to(context.dtype)[..., None]  # tokens of missing charts are 0
            if self.pool_proj is not None:  # the masked mean of the tokens
                pooled = (context * present).sum(1) / present.sum(1).clamp_min(1.0)
                temb = temb + self.pool_proj(self.pool_ln(pooled))
            if self.context_ln is not None:  # missing tokens stay zero
                context = self.context_ln(context) * present
        h = self.conv_in(x)
        hs = [h]
        for blocks, down in zip(self.down, self.downsample):
            for b in blocks:
                h = b(h, temb, context)
                hs.append(h)
            if not isinstance(down, nn.Identity):
                h = down(h)
                hs.append(h)
        h = self.mid2(self.mid_attn(self.mid1(h, temb), context), temb)
        for blocks, up in zip(self.up, self.upsample):
            for b in blocks:
                h = b(torch.cat([h, hs.pop()], dim=1), temb, context)
            if not isinstance(up, nn.Identity):
                h = up(F.interpolate(h, scale_factor=2.0, mode="nearest"))
        return self.conv_out(F.silu(self.norm_out(h)))


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
