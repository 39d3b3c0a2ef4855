"""TouchCNN: a tactile image → 25 × 3 offsets to the flat chart template (PROTOCOLS.md).

Architecture (sizes from ``TouchCNNConfig``): image (B, 3, S, S) in [0, 1] → ``len(channels)``
conv blocks (k × k conv, stride 2, BatchNorm, ReLU; PROTOCOLS: six 5 × 5 blocks) → global average
pool → linear to ``features`` (512) → MLP ``hidden`` (256, 128) with ReLU → 75 = 25 × 3 offsets in
the **sensor frame**, in units of ``offset_unit_m`` metres (1 mm): ``offsets_m = out × offset_unit_m``.
The last layer starts at zero, so an untrained model predicts the flat template. Charts are moved
to the canonical frame with ``t2s_train.charts.chart_to_world``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from t2s_data.charts import chart_info
from torch import nn

from ..errors import CheckpointError, ConfigError

MODEL_NAME = "touchcnn"

ARCHITECTURE = "touchcnn"


@dataclass(frozen=True)
class TouchCNNConfig:
    image_size: int = 121
    in_channels: int = 3
    channels: tuple[int, ...] = (32, 64, 128, 256, 512, 512)
    kernel: int = 5
    features: int = 512
    hidden: tuple[int, ...] = (256, 128)
    n_verts: int = 25  # chart vertices (5 × 5)
    offset_unit_m: float = 1e-3
    convs_per_block: int = 1  # 5×5 convs per block (the first of stride 2), BN + ReLU after each; ActiveVT: 3
    pool: str = "avg"  # "avg": global average pool → Linear(channels[-1], features) → ReLU; "flatten": the last
    # feature map flattened (ActiveVT: 128 × 2 × 2 = 512 at 121²), no Linear before the MLP
    last_activation: bool = True  # False: the last block's last conv has no BN + ReLU (ActiveVT's last=True)

    def validate(self) -> None:
        if not self.channels or any(c < 1 for c in self.channels):
            raise ConfigError(f"channels must be ≥ 1 each and not empty, got {list(self.channels)}")
        if self.kernel < 1 or self.kernel % 2 == 0:
            raise ConfigError(f"kernel must be odd and ≥ 1, got {self.kernel}")
        if self.features < 1 or any(h < 1 for h in self.hidden) or self.n_verts < 1 or self.image_size < 8:
            raise ConfigError(f"features, hidden sizes, n_verts ≥ 1 and image_size ≥ 8 expected, got {self}")
        if self.convs_per_block < 1 or self.pool not in POOLS:
            raise ConfigError(f"convs_per_block ≥ 1 and pool in {POOLS} expected, got {self.convs_per_block}, "
                              f"{self.pool!r}")

    def encoder_size(self) -> int:
        """The encoder's output features: ``features`` (avg pool) or channels × s² of the last map (flatten)."""
        if self.pool == "avg":
            return self.features
        s = self.image_size
        for _ in self.channels:
            s = (s + 1) // 2  # stride 2, padding kernel // 2
        return self.channels[-1] * s * s

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"], d["hidden"] = list(self.channels), list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TouchCNNConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown TouchCNN config keys {sorted(unknown)}; known: {sorted(known)}")
        kw = dict(d)
        for k in ("channels", "hidden"):
            if k in kw:
                kw[k] = tuple(int(c) for c in kw[k])
        return cls(**kw)


POOLS = ("avg", "flatten")

PRESETS: dict[str, TouchCNNConfig] = {
    # paper: ActiveVT's touch-chart CNN (pterotactyl/reconstruction/touch/model.py, which Touch2Shape reuses):
    # six blocks of three 5×5 convs (16, 32, 32, 64, 128, 128 channels), the 128 × 2 × 2 map flattened to 512,
    # MLP 512 → 256 → 128 → 75
    "paper": TouchCNNConfig(channels=(16, 32, 32, 64, 128, 128), convs_per_block=3, pool="flatten",
                            last_activation=False),
    # tiny: the same six blocks with 8–64 channels, trains in minutes on 2 CPU cores; outputs in cm so
    # that Adam's per-step change of the last layer (≈ lr × unit) moves a chart by 0.1 mm, not 1 µm
    "tiny": TouchCNNConfig(channels=(8, 16, 32, 32, 64, 64), features=64, hidden=(64, 32), offset_unit_m=1e-2),
}


def get_preset(name: str, **overrides) -> TouchCNNConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown TouchCNN config {name!r}; available: {', '.join(sorted(PRESETS))}")
    d = {**PRESETS[name].to_dict(), **overrides}
    return TouchCNNConfig.from_dict(d)


class TouchCNN(nn.Module):
    """forward(image (B, 3, S, S) in [0, 1]) → offsets (B, n_verts, 3) in metres, sensor frame."""

    def __init__(self, config: TouchCNNConfig = TouchCNNConfig()):
        super().__init__()
        config.validate()
        self.config = config
        blocks, c_in = [], config.in_channels
        for b, c in enumerate(config.channels):
            for k in range(config.convs_per_block):
                bare = not config.last_activation and b == len(config.channels) - 1 and k == config.convs_per_block - 1
                blocks.append(nn.Conv2d(c_in if k == 0 else c, c, config.kernel, stride=2 if k == 0 else 1,
                                        padding=config.kernel // 2, bias=bare))
                if not bare:
                    blocks += [nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
            c_in = c
        if config.pool == "avg":
            tail = [nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(c_in, config.features), nn.ReLU(inplace=True)]
        else:
            tail = [nn.Flatten()]
        self.encoder = nn.Sequential(*blocks, *tail)
        mlp, h_in = [], config.encoder_size()
        for h in config.hidden:
            mlp += [nn.Linear(h_in, h), nn.ReLU(inplace=True)]
            h_in = h
        self.head = nn.Sequential(*mlp)
        self.out = nn.Linear(h_in, config.n_verts * 3)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        s = self.config.image_size
        if image.ndim != 4 or image.shape[1] != self.config.in_channels or image.shape[-2:] != (s, s):
            raise ConfigError(f"TouchCNN expects images (B, {self.config.in_channels}, {s}, {s}), "
                              f"got {tuple(image.shape)}")
        y = self.out(self.head(self.encoder(image)))
        return y.view(-1, self.config.n_verts, 3) * self.config.offset_unit_m


def check_payload(payload: dict[str, Any], path) -> None:
    """CheckpointError unless ``payload`` is a TouchCNN predicting this version's chart (``chart_info``)."""
    name = payload.get("model_name", "vqvae")
    if name != MODEL_NAME:
        raise CheckpointError(f"checkpoint {path} holds a {name!r} model, not TouchCNN; train one with "
                              "`t2s-train touch-cnn --store S --out runs/touchcnn`")
    if payload.get("chart") != chart_info() or int(payload["model_config"].get("n_verts", -1)) != chart_info()["n_verts"]:
        raise CheckpointError(f"checkpoint {path} predicts charts {payload.get('chart')} "
                              f"(n_verts {payload['model_config'].get('n_verts')}), this version uses {chart_info()}; "
                              "retrain TouchCNN")
