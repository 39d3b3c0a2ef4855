"""3D VQ-VAE of T-SDF grids (SDFusion layout): 64³ T-SDF → latent 3×16×16×16 → 64³ T-SDF.

Layout (PROTOCOLS.md, "3D VQ-VAE and latent diffusion"; taming-transformers' Encoder/Decoder in 3D):

    encoder:  conv_in 3³ → per level: num_res_blocks × ResnetBlock(GroupNorm, swish, 3³ conv),
              stride-2 downsampling (not after the last level) → middle: ResnetBlock, self-attention,
              ResnetBlock → GroupNorm, swish, conv_out 3³ to z_channels → quant_conv 1³
    quantise: nearest of n_embed codebook vectors of dim z_channels (straight-through gradient)
    decoder:  post_quant_conv 1³ → conv_in → middle → per level (reversed): (num_res_blocks + 1) ×
              ResnetBlock, ×2 nearest upsampling + 3³ conv → GroupNorm, swish, conv_out to 1 channel

Tensors are ``(B, 1, R, R, R)`` float32 T-SDFs in canonical units (index order x, y, z, negative
inside); the latent is ``(B, z_channels, R/2^(L-1), …)``. Device and dtype follow the tensors.
The model records its constructor config (``VQVAEConfig``) so a checkpoint rebuilds it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import ConfigError


PADDINGS = ("zeros", "replicate")


@dataclass(frozen=True)
class VQVAEConfig:
    """Constructor arguments of VQVAE (stored in every checkpoint and config.json)."""

    resolution: int = 64
    in_channels: int = 1
    ch: int = 64
    ch_mult: tuple[int, ...] = (1, 2, 4)
    num_res_blocks: int = 1
    z_channels: int = 3
    n_embed: int = 8192
    beta: float = 1.0  # commitment weight; SDFusion uses β = 1 (PROTOCOLS.md)
    mid_attention: bool = True
    norm_groups: int = 32  # GroupNorm groups (at most the channels); 0 = no normalisation layers
    input_scale: float = 1.0  # the network sees sdf × input_scale and predicts in the same units
    padding: str = "zeros"  # padding of the 3³ convs: "zeros" (taming/SDFusion) or "replicate"

    def __post_init__(self):
        object.__setattr__(self, "ch_mult", tuple(int(m) for m in self.ch_mult))

    @property
    def downsample(self) -> int:
        return 2 ** (len(self.ch_mult) - 1)

    @property
    def latent_shape(self) -> tuple[int, int, int, int]:
        s = self.resolution // self.downsample
        return (self.z_channels, s, s, s)

    def validate(self) -> None:
        if not self.ch_mult:
            raise ConfigError("ch_mult must list at least one level")
        if self.resolution % self.downsample:
            raise ConfigError(f"resolution {self.resolution} is not divisible by the downsampling {self.downsample}")
        if self.n_embed < 2:
            raise ConfigError(f"n_embed must be ≥ 2, got {self.n_embed}")
        if self.padding not in PADDINGS:
            raise ConfigError(f"padding must be one of {', '.join(PADDINGS)}, got {self.padding!r}")
        if self.norm_groups < 0:
            raise ConfigError(f"norm_groups must be ≥ 0 (0 = no normalisation), got {self.norm_groups}")
        if self.ch < 1 or self.num_res_blocks < 0 or self.z_channels < 1:
            raise ConfigError(f"ch, num_res_blocks, z_channels out of range: {self.ch}, {self.num_res_blocks}, {self.z_channels}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ch_mult"] = list(self.ch_mult)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "VQVAEConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: (tuple(v) if k == "ch_mult" else v) for k, v in d.items() if k in known})


PRESETS: dict[str, VQVAEConfig] = {
    # PROTOCOLS.md: channel multipliers [1, 2, 4] on base 64, codebook 8192 × 3, mid self-attention.
    "sdfusion": VQVAEConfig(),
    # Trains on the demo set on 2 CPU cores in minutes: same levels and blocks, 4 base channels,
    # 512 codes, and no mid self-attention (over 16³ = 4096 tokens it cost ~40% of a CPU step).
    # input_scale 5 = 1/truncation feeds the network values in [-1, 1] (the loss stays in canonical units).
    # No GroupNorm (norm_groups 0): with 4 channels a group is one channel, i.e. instance norm over the
    # grid, and the decoded sign of large flat interiors then depended on the shape's inside fraction
    # (held-out cylinder interior mis-signed, docs/benchmarks.md); it was also ~20% of a CPU step.
    "tiny": VQVAEConfig(ch=4, ch_mult=(1, 2, 4), num_res_blocks=1, n_embed=512, norm_groups=0, input_scale=5.0,
                        mid_attention=False),
}


def get_preset(name: str, **overrides) -> VQVAEConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown VQ-VAE config {name!r}; available: {', '.join(sorted(PRESETS))}")
    d = PRESETS[name].to_dict()
    d.update({k: v for k, v in overrides.items() if v is not None})
    return VQVAEConfig.from_dict(d)


def _norm(channels: int, groups: int) -> nn.Module:
    if groups == 0:
        return nn.Identity()
    return nn.GroupNorm(math.gcd(channels, groups), channels, eps=1e-6, affine=True)


def _conv3(cin: int, cout: int, padding: str = "zeros") -> nn.Conv3d:
    return nn.Conv3d(cin, cout, 3, padding=1, padding_mode=padding)


def swish(x: torch.Tensor) -> torch.Tensor:
    return x * torch.sigmoid(x)


class ResnetBlock(nn.Module):
    def __init__(self, cin: int, cout: int, groups: int, padding: str = "zeros"):
        super().__init__()
        self.norm1 = _norm(cin, groups)
        self.conv1 = _conv3(cin, cout, padding)
        self.norm2 = _norm(cout, groups)
        self.conv2 = _conv3(cout, cout, padding)
        self.nin_shortcut = nn.Conv3d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x):
        h = self.conv1(swish(self.norm1(x)))
        h = self.conv2(swish(self.norm2(h)))
        return self.nin_shortcut(x) + h


class AttnBlock(nn.Module):
    """Single-head self-attention over all voxels of the (coarsest) grid, with a residual."""

    def __init__(self, c: int, groups: int):
        super().__init__()
        self.norm = _norm(c, groups)
        self.qkv = nn.Conv3d(c, 3 * c, 1)
        self.proj_out = nn.Conv3d(c, c, 1)

    def forward(self, x):
        b, c, *s = x.shape
        q, k, v = self.qkv(self.norm(x)).reshape(b, 3, c, -1).transpose(-1, -2).unbind(1)  # (b, L, c) each
        h = F.scaled_dot_product_attention(q[:, None], k[:, None], v[:, None])[:, 0]
        return x + self.proj_out(h.transpose(-1, -2).reshape(b, c, *s))


class Downsample(nn.Module):
    """Stride-2 3³ conv after padding one voxel at the far end of each axis (taming's choice)."""

    def __init__(self, c: int, padding: str = "zeros"):
        super().__init__()
        self.conv = nn.Conv3d(c, c, 3, stride=2, padding=0)
        self.mode = "constant" if padding == "zeros" else padding

    def forward(self, x):
        return self.conv(F.pad(x, (0, 1, 0, 1, 0, 1), mode=self.mode))


class Upsample(nn.Module):
    def __init__(self, c: int, padding: str = "zeros"):
        super().__init__()
        self.conv = _conv3(c, c, padding)

    def forward(self, x):
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class Middle(nn.Module):
    def __init__(self, c: int, groups: int, attention: bool, padding: str = "zeros"):
        super().__init__()
        self.block_1 = ResnetBlock(c, c, groups, padding)
        self.attn_1 = AttnBlock(c, groups) if attention else nn.Identity()
        self.block_2 = ResnetBlock(c, c, groups, padding)

    def forward(self, x):
        return self.block_2(self.attn_1(self.block_1(x)))


class Encoder(nn.Module):
    def __init__(self, cfg: VQVAEConfig):
        super().__init__()
        g, pad = cfg.norm_groups, cfg.padding
        self.conv_in = _conv3(cfg.in_channels, cfg.ch, pad)
        levels = []
        cin = cfg.ch
        for i, m in enumerate(cfg.ch_mult):
            cout = cfg.ch * m
            blocks = []
            for _ in range(cfg.num_res_blocks):
                blocks.append(ResnetBlock(cin, cout, g, pad))
                cin = cout
            if i != len(cfg.ch_mult) - 1:
                blocks.append(Downsample(cin, pad))
            levels.append(nn.Sequential(*blocks))
        self.down = nn.Sequential(*levels)
        self.mid = Middle(cin, g, cfg.mid_attention, pad)
        self.norm_out = _norm(cin, g)
        self.conv_out = _conv3(cin, cfg.z_channels, pad)

    def forward(self, x):
        h = self.mid(self.down(self.conv_in(x)))
        return self.conv_out(swish(self.norm_out(h)))


class Decoder(nn.Module):
    def __init__(self, cfg: VQVAEConfig):
        super().__init__()
        g, pad = cfg.norm_groups, cfg.padding
        cin = cfg.ch * cfg.ch_mult[-1]
        self.conv_in = _conv3(cfg.z_channels, cin, pad)
        self.mid = Middle(cin, g, cfg.mid_attention, pad)
        levels = []
        for i in reversed(range(len(cfg.ch_mult))):
            cout = cfg.ch * cfg.ch_mult[i]
            blocks = []
            for _ in range(cfg.num_res_blocks + 1):
                blocks.append(ResnetBlock(cin, cout, g, pad))
                cin = cout
            if i != 0:
                blocks.append(Upsample(cin, pad))
            levels.append(nn.Sequential(*blocks))
        self.up = nn.Sequential(*levels)
        self.norm_out = _norm(cin, g)
        self.conv_out = _conv3(cin, cfg.in_channels, pad)

    def forward(self, z):
        h = self.up(self.mid(self.conv_in(z)))
        return self.conv_out(swish(self.norm_out(h)))


class VectorQuantizer(nn.Module):
    """Nearest-neighbour codebook with the VQ-VAE losses (van den Oord et al. 2017, eq. 3):

        L_vq = ‖sg[z_e] − e‖²  (codebook)  +  β ‖z_e − sg[e]‖²  (commitment)

    and the straight-through estimator z_q = z_e + sg[e − z_e], so the decoder's gradient reaches
    the encoder unchanged.
    """

    def __init__(self, n_embed: int, dim: int, beta: float):
        super().__init__()
        self.n_embed, self.dim, self.beta = n_embed, dim, beta
        self.embedding = nn.Embedding(n_embed, dim)
        nn.init.uniform_(self.embedding.weight, -1.0 / n_embed, 1.0 / n_embed)

    def codes(self, z: torch.Tensor) -> torch.Tensor:
        """z: (B, C, *S) → code indices (B, *S) int64 of the nearest codebook vectors."""
        flat = z.movedim(1, -1).reshape(-1, self.dim)
        e = self.embedding.weight
        d = (flat.pow(2).sum(1, keepdim=True) - 2 * flat @ e.t() + e.pow(2).sum(1)[None])
        return d.argmin(1).reshape(z.shape[0], *z.shape[2:])

    def lookup(self, codes: torch.Tensor) -> torch.Tensor:
        """Code indices (B, *S) → quantised latent (B, C, *S)."""
        return self.embedding(codes).movedim(-1, 1)

    def forward(self, z: torch.Tensor):
        codes = self.codes(z)
        zq = self.lookup(codes)
        codebook = F.mse_loss(zq, z.detach())
        commitment = F.mse_loss(z, zq.detach())
        zq = z + (zq - z).detach()  # straight-through
        return zq, codes, codebook, commitment

    @torch.no_grad()
    def restart(self, dead: torch.Tensor, z: torch.Tensor, generator: torch.Generator | None = None) -> int:
        """Re-initialise the codes where ``dead`` (n_embed,) bool is set from random encoder outputs z."""
        idx = torch.nonzero(dead.to(self.embedding.weight.device)).flatten()
        if not len(idx):
            return 0
        flat = z.detach().movedim(1, -1).reshape(-1, self.dim)
        pick = torch.randint(0, flat.shape[0], (len(idx),), generator=generator, device="cpu").to(flat.device)
        self.embedding.weight[idx] = flat[pick].to(self.embedding.weight.dtype)
        return int(len(idx))


class VQVAE(nn.Module):
    """encode → quantise → decode. ``forward(x)`` returns a dict with ``rec``, ``codes`` and the losses."""

    def __init__(self, config: VQVAEConfig):
        super().__init__()
        config.validate()
        self.config = config
        self.encoder = Encoder(config)
        self.quant_conv = nn.Conv3d(config.z_channels, config.z_channels, 1)
        self.quantize = VectorQuantizer(config.n_embed, config.z_channels, config.beta)
        self.post_quant_conv = nn.Conv3d(config.z_channels, config.z_channels, 1)
        self.decoder = Decoder(config)
        if config.norm_groups == 0:
            self._init_unnormalised()

    @torch.no_grad()
    def _init_unnormalised(self) -> None:
        """Without normalisation layers: variance-preserving convs (std 1/√fan_in, zero bias) and residual
        branches that start at zero (their second conv), so the network starts as a linear path of
        unit gain instead of one that shrinks the signal at every conv (PyTorch's default init)."""
        for mod in self.modules():
            if isinstance(mod, nn.Conv3d):
                nn.init.kaiming_normal_(mod.weight, nonlinearity="linear")
                nn.init.zeros_(mod.bias)
        for mod in self.modules():
            if isinstance(mod, ResnetBlock):
                nn.init.zeros_(mod.conv2.weight)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """T-SDF (B, 1, R, R, R) → un-quantised latent (B, z_channels, r, r, r)."""
        return self.quant_conv(self.encoder(x * self.config.input_scale))

    def decode(self, z: torch.Tensor, quantize: bool = True) -> torch.Tensor:
        """Latent (B, z_channels, r, r, r) → T-SDF (B, 1, R, R, R); quantised first unless told not to."""
        if quantize:
            z = self.quantize.lookup(self.quantize.codes(z))
        return self.decoder(self.post_quant_conv(z)) / self.config.input_scale

    def decode_codes(self, codes: torch.Tensor) -> torch.Tensor:
        return self.decode(self.quantize.lookup(codes), quantize=False)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        z = self.encode(x)
        zq, codes, codebook, commitment = self.quantize(z)
        rec = self.decoder(self.post_quant_conv(zq)) / self.config.input_scale
        rec_loss = F.l1_loss(rec, x)
        loss = rec_loss + codebook + self.config.beta * commitment
        return {"rec": rec, "z": z, "codes": codes, "loss": loss, "rec_loss": rec_loss,
                "codebook_loss": codebook, "commitment_loss": commitment}


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
