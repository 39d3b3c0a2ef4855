"""Touch-shape fusion (paper Eq. 4): the VQ-VAE decoder with touch-voxel features fused at every level.

The touch points of an object's grasps so far (sampled on the TouchCNN's predicted charts by
default, ``t2s_train.data.TOUCH_POINTS``) are voxelised onto the T-SDF grid (occupancy,
``voxelize_points``). A voxel encoder turns that grid into features at every resolution the decoder
works at (R, R/2, …, r), returned coarse to fine and projected to the decoder's channel count C_ℓ.
At the input of decoder level ℓ (after the middle block for ℓ = 0, after each upsampling otherwise)
the decoder feature D_ℓ = F_ℓᵈ and the touch feature T_ℓ = Fᵉ of the same resolution meet in the
fusion block of the paper's Eq. 4 as written (``Eq4Fusion``)::

    M_ℓ(c, x)  = λ_ℓ · T_ℓ(c, x) · exp(D_ℓ(c, x)) / Σ_c′ exp(D_ℓ(c′, x))     (softmax over channels of D_ℓ)
    D'_ℓ       = D_ℓ + M_ℓ                                                 λ_ℓ learnable, 0 at the start

Where M enters the decoder is in the paper's figure of the module, which its source does not hold:
we add it to the decoder feature (docs/models.md, "Touch-shape fusion", says why). At λ = 0 the
model is exactly the VQ-VAE decoder it is copied from (``FusionDecoder.from_vqvae``:
post_quant_conv, the decoder and the codebook); fine-tuning then trains λ, the voxel encoder and
the decoder together (t2s_train/recipes/fusion.py). Our earlier reading (D + λ · C · softmax_c(W [D; T])
⊙ T) measured worse on the predicted charts and was removed; its checkpoints are refused by name.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import CheckpointError, ConfigError
from .vqvae import Decoder, VectorQuantizer, VQVAEConfig


@dataclass(frozen=True)
class FusionConfig:
    width: int = 8  # voxel-encoder channels (doubled at each stride-2 level)

    def validate(self) -> None:
        if self.width < 1:
            raise ConfigError(f"fusion: width ≥ 1 expected, got {self.width}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FusionConfig":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


def voxelize_points(points, resolution: int, grid_origin=(-1.0, -1.0, -1.0), voxel_size: float | None = None
                    ) -> np.ndarray:
    """points (P, 3) float canonical → occupancy (R, R, R) float32: 1 at the nearest grid node of each point.

    The grid is the T-SDF's (node (i, j, k) at origin + (i, j, k) · voxel_size, default 2 / (R − 1));
    points outside it are dropped.
    """
    R = int(resolution)
    h = 2.0 / (R - 1) if voxel_size is None else float(voxel_size)
    occ = np.zeros((R, R, R), np.float32)
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if not len(p):
        return occ
    ijk = np.rint((p - np.asarray(grid_origin, np.float64)) / h).astype(np.int64)
    ijk = ijk[np.all((ijk >= 0) & (ijk < R), axis=1)]
    occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = 1.0
    return occ


def level_shapes(cfg: VQVAEConfig) -> list[tuple[int, int]]:
    """(channels, resolution) of the decoder feature at the input of each level, coarse to fine."""
    L, r = len(cfg.ch_mult), cfg.resolution // cfg.downsample
    out = [(cfg.ch * cfg.ch_mult[-1], r)]
    for k in range(1, L):
        out.append((cfg.ch * cfg.ch_mult[L - k], r * 2 ** k))
    return out


class VoxelEncoder(nn.Module):
    """Occupancy (B, 1, R, R, R) → features at R, R/2, …, r, returned coarse to fine, projected to the decoder's C_ℓ."""

    def __init__(self, vq: VQVAEConfig, cfg: FusionConfig):
        super().__init__()
        shapes = level_shapes(vq)
        L, w = len(shapes), cfg.width
        self.stem = nn.Sequential(nn.Conv3d(1, w, 3, padding=1), nn.SiLU())
        downs, chans = [], [w]
        c = w
        for _ in range(L - 1):
            downs.append(nn.Sequential(nn.Conv3d(c, 2 * c, 3, stride=2, padding=1), nn.SiLU(),
                                       nn.Conv3d(2 * c, 2 * c, 3, padding=1), nn.SiLU()))
            c *= 2
            chans.append(c)
        self.down = nn.ModuleList(downs)
        # chans[j] is at resolution R / 2^j; level ℓ (coarse to fine) is at R / 2^(L-1-ℓ)
        self.proj = nn.ModuleList(nn.Conv3d(chans[L - 1 - k], shapes[k][0], 1) for k in range(L))

    def forward(self, occ: torch.Tensor) -> list[torch.Tensor]:
        feats = [self.stem(occ)]
        for d in self.down:
            feats.append(d(feats[-1]))
        L = len(feats)
        return [self.proj[k](feats[L - 1 - k]) for k in range(L)]


class Eq4Fusion(nn.Module):
    """Paper Eq. 4: M = λ · T · softmax_c(D) (per voxel, over the C channels of the decoder feature D);
    the block returns D + M. λ a learnable scalar, 0 at the start (the decoder unchanged)."""

    def __init__(self, channels: int, lam: float = 0.0):
        super().__init__()
        self.channels = channels
        self.lam = nn.Parameter(torch.tensor(float(lam)))

    def weights(self, d: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """softmax_c(D) (B, C, …): per voxel a softmax over the C channels of the decoder feature (sums to 1)."""
        return torch.softmax(d, dim=1)

    def fusion_feature(self, d: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """M (B, C, …) of Eq. 4."""
        return self.lam * t * self.weights(d, t)

    def forward(self, d: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return d + self.fusion_feature(d, t)


class FusionDecoder(nn.Module):
    """latent (B, z, r, r, r) + touch occupancy (B, 1, R, R, R) → T-SDF (B, 1, R, R, R) (canonical units)."""

    def __init__(self, vq_config: VQVAEConfig, config: FusionConfig | None = None):
        super().__init__()
        vq_config.validate()
        self.vq_config, self.config = vq_config, config or FusionConfig()
        self.config.validate()
        self.quantize = VectorQuantizer(vq_config.n_embed, vq_config.z_channels, vq_config.beta)
        self.post_quant_conv = nn.Conv3d(vq_config.z_channels, vq_config.z_channels, 1)
        self.decoder = Decoder(vq_config)
        self.voxel_encoder = VoxelEncoder(vq_config, self.config)
        self.fuse = nn.ModuleList(Eq4Fusion(c) for c, _ in level_shapes(vq_config))

    @classmethod
    def from_config(cls, d: dict[str, Any]) -> "FusionDecoder":
        """The decoder of a checkpoint's ``model_config`` (CheckpointError for one of the removed softmax gate)."""
        if d["fusion"].get("block", "softmax-gate") != "eq4":
            raise CheckpointError("this fusion checkpoint holds the earlier softmax-gate block (D + λ·C·softmax(W[D; T])"
                                  "·T), which was replaced by the paper's Eq. 4; retrain it with `t2s-train fusion`")
        return cls(VQVAEConfig.from_dict(d["vqvae"]), FusionConfig.from_dict(d["fusion"]))

    def model_config(self) -> dict[str, Any]:
        return {"vqvae": self.vq_config.to_dict(), "fusion": {**self.config.to_dict(), "block": "eq4"}}

    @classmethod
    def from_vqvae(cls, vqvae, config: FusionConfig | None = None) -> "FusionDecoder":
        """A fusion decoder whose decoder, post_quant_conv and codebook copy ``vqvae``'s (λ = 0: the same output)."""
        m = cls(vqvae.config, config)
        for name in ("quantize", "post_quant_conv", "decoder"):
            getattr(m, name).load_state_dict(getattr(vqvae, name).state_dict())
        return m

    @property
    def lambdas(self) -> list[float]:
        return [float(f.lam.detach()) for f in self.fuse]

    def forward(self, z: torch.Tensor, occupancy: torch.Tensor, quantize: bool = True) -> torch.Tensor:
        cfg = self.vq_config
        R = cfg.resolution
        if occupancy.ndim == 4:
            occupancy = occupancy[:, None]
        if tuple(occupancy.shape[2:]) != (R, R, R):
            raise ValueError(f"touch occupancy must be (B, 1, {R}, {R}, {R}), got {tuple(occupancy.shape)}")
        if tuple(z.shape[1:]) != tuple(cfg.latent_shape):
            raise ValueError(f"latent must be (B, {', '.join(map(str, cfg.latent_shape))}), got {tuple(z.shape)}")
        p = next(self.parameters())
        z, occupancy = z.to(p.device, p.dtype), occupancy.to(p.device, p.dtype)
        if quantize:
            z = self.quantize.lookup(self.quantize.codes(z))
        touch = self.voxel_encoder(occupancy)
        dec = self.decoder
        h = dec.mid(dec.conv_in(self.post_quant_conv(z)))
        for k, level in enumerate(dec.up):
            h = level(self.fuse[k](h, touch[k]))
        return dec.conv_out(F.silu(dec.norm_out(h))) / cfg.input_scale
