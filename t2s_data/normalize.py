"""Normalisation presets: original mesh frame -> canonical frame (T-SDF grid spans [-1, 1]^3).

canonical = (original - center) * scale, for every preset. The simulator frame
(ActiveVT, metres) is kept alongside: sim = (original - sim_center) * sim_scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .choices import NORMALISATIONS
from .errors import ConfigError

UNIT_CUBE_HALF_EXTENT = 0.9
"""unit-cube preset: the longest half-extent of the bounding box maps to this (margin 0.1)."""
SDFUSION_SAMPLES = 16_384
SDFUSION_EXPAND = 1.3
"""sdfusion preset: the unit sphere maps to radius 1/1.3, i.e. the grid box is the shape's
bounding cube expanded 1.3x (PROTOCOLS.md)."""
ACTIVEVT_DIVISOR = 3.1
"""ActiveVT sim frame: longest side = 1/3.1 m, bounding-box centre at the origin."""


@dataclass(frozen=True)
class Normalisation:
    center: np.ndarray  # (3,) float64, original frame
    scale: float  # canonical units per original unit
    sim_center: np.ndarray  # (3,) float64, original frame
    sim_scale: float  # metres per original unit

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.center) * self.scale

    def to_sim(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.sim_center) * self.sim_scale


def bbox_center_extent(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return (lo + hi) / 2.0, hi - lo


def area_weighted_samples(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(n, 3) points uniformly distributed by area on the triangles, from a seeded generator."""
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cdf = np.cumsum(area)
    idx = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right").clip(0, len(faces) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[idx]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def _unit_cube(vertices, faces, seed):
    center, extent = bbox_center_extent(vertices)
    return center, UNIT_CUBE_HALF_EXTENT / (extent.max() / 2.0)


def _sdfusion(vertices, faces, seed):
    pts = area_weighted_samples(vertices, faces, SDFUSION_SAMPLES, seed)
    center = pts.mean(axis=0)
    radius = np.linalg.norm(pts - center, axis=1).max()
    return center, 1.0 / (SDFUSION_EXPAND * radius)


PRESETS = dict(zip(NORMALISATIONS, (_unit_cube, _sdfusion)))  # the choices of --normalisation


def normalise(vertices: np.ndarray, faces: np.ndarray, preset: str = "unit-cube", seed: int = 0) -> Normalisation:
    """Compute the canonical and simulator transforms of a cleaned mesh."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown normalisation {preset!r}; available: {', '.join(sorted(PRESETS))}")
    center, scale = PRESETS[preset](vertices, faces, seed)
    sim_center, extent = bbox_center_extent(vertices)
    sim_scale = 1.0 / (ACTIVEVT_DIVISOR * extent.max())
    return Normalisation(np.asarray(center, float), float(scale), sim_center, float(sim_scale))
