"""Touch-chart geometry, without torch: the 5×5 template, its faces, and moving a chart by a sensor pose.

Frames and units (docs/conventions.md, "Touch"; docs/models.md, "TouchCNN"):

- **sensor frame, metres** (sim units): origin at the gel centre, x/y in the gel plane, z out of the
  gel towards the object. The template lives here: 5×5 vertices at z = 0, spacing
  ``SPACING_M`` = 4.358 mm (a 17.43 mm square), vertex 12 (the centre) at the origin.
- **canonical frame** (the store's T-SDF frame): ``p_canonical = pos + scale · R · p_sensor`` with
  ``pos`` = `touch/<mode>/sensor_pos`, ``R`` = `sensor_rot` (columns = sensor axes) and
  ``scale = norm_scale / sim_scale`` (canonical units per sim metre, per object).

Vertex order: row-major over (y, x), vertex ``5·r + c`` at ``((c − 2)·s, (r − 2)·s, 0)``. Faces are
counter-clockwise seen from +z (normals +z, towards the object), two per grid cell: 32 in all.
The cached-chart layout of the store (``charts*`` arrays, docs/stores.md) is also defined here.
Every function is pure: numpy in, numpy out. The differentiable parts (sampling, Chamfer, fitting)
are in ``t2s_train.charts``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

GRID = 5
N_VERTS = GRID * GRID  # 25 (PROTOCOLS.md: M = 25)
SPACING_M = 4.358e-3  # PROTOCOLS.md: 4.358 mm spacing, 17.4 mm square
CENTRE_VERTEX = N_VERTS // 2  # 12


def template(spacing: float = SPACING_M, grid: int = GRID) -> np.ndarray:
    """Flat chart (grid², 3) float64 in the sensor frame (metres), centre vertex at the origin."""
    h = (grid - 1) / 2
    r, c = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    return np.stack([(c.ravel() - h) * spacing, (r.ravel() - h) * spacing, np.zeros(grid * grid)], axis=1)


def faces(grid: int = GRID) -> np.ndarray:
    """Triangles (2·(grid−1)², 3) int64 of the chart grid, counter-clockwise seen from +z."""
    out = []
    for r in range(grid - 1):
        for c in range(grid - 1):
            a, b, d, e = r * grid + c, r * grid + c + 1, (r + 1) * grid + c, (r + 1) * grid + c + 1
            out += [(a, b, e), (a, e, d)]
    return np.asarray(out, np.int64)


def edges(grid: int = GRID) -> np.ndarray:
    """Unique undirected edges (E, 2) int64 of the triangles (56 for a 5×5 chart)."""
    f = faces(grid)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def chart_to_world(offsets: np.ndarray, pos: np.ndarray, rot: np.ndarray, scale: Any) -> np.ndarray:
    """Charts in the canonical frame: ``pos + scale · R · (template + offsets)``.

    offsets : (..., 25, 3) sensor frame, metres (0 = the flat template)
    pos : (..., 3) canonical gel centres; rot : (..., 3, 3) columns = sensor axes;
    scale : (...) or scalar, canonical units per sim metre (norm_scale / sim_scale).
    Returns (..., 25, 3) float64, canonical.
    """
    local = template() + np.asarray(offsets, np.float64)
    return sensor_to_world(local, pos, rot, scale)


def sensor_to_world(local: np.ndarray, pos: np.ndarray, rot: np.ndarray, scale: Any) -> np.ndarray:
    """Points (..., K, 3) of the sensor frame (metres) → canonical (float64)."""
    s = np.asarray(scale, np.float64)[..., None, None]
    rot = np.asarray(rot, np.float64)
    return np.asarray(pos, np.float64)[..., None, :] + s * np.einsum("...ij,...kj->...ki", rot, np.asarray(local, np.float64))


def world_to_sensor(points: np.ndarray, pos: np.ndarray, rot: np.ndarray, scale: Any) -> np.ndarray:
    """Inverse of ``sensor_to_world``: canonical points (..., K, 3) → sensor frame, metres (float64)."""
    s = np.asarray(scale, np.float64)[..., None, None]
    d = np.asarray(points, np.float64) - np.asarray(pos, np.float64)[..., None, :]
    return np.einsum("...ji,...kj->...ki", np.asarray(rot, np.float64), d) / s


def chart_info() -> dict[str, Any]:
    """What a TouchCNN checkpoint records about the chart it predicts (checked by `t2s-data charts`)."""
    return {"grid": GRID, "n_verts": N_VERTS, "spacing_m": SPACING_M}


# --- the store's chart caches ----------------------------------------------------------------------

SOURCES = ("checkpoint", "ground-truth", "points")


def array_name(mode: str, source: str) -> str:
    """`charts` (grasp, TouchCNN), `charts_gt`, `charts_points`; `charts_poke…` for pokes."""
    return "charts" + ("" if mode == "grasp" else f"_{mode}") + {"checkpoint": "", "ground-truth": "_gt",
                                                                 "points": "_points"}[source]


def stage_name(mode: str, source: str) -> str:
    """The store's stage name of a chart cache: the array name with dashes (`charts-gt`, …)."""
    return array_name(mode, source).replace("_", "-")


def assemble(status: np.ndarray, pos: np.ndarray, valid_charts: np.ndarray) -> np.ndarray:
    """The (A, F, 25, 4) float32 chunk of an object from its touch status (A, F), sensor positions
    (A, F, 3) and the canonical charts (n_valid, 25, 3) of its status-2 touches (in (a, f) order)."""
    A, F = status.shape
    out = np.zeros((A, F, 25, 4), np.float32)
    none = status == 1
    out[none, :, :3] = np.asarray(pos, np.float32)[none][:, None, :]
    out[status == 2, :, :3] = valid_charts
    out[..., 3] = status[..., None]
    return out


# --- points on the charts (the touch input a robot has at test time) -------------------------------

CHART_POINTS = 256
"""Points drawn per chart by ``chart_points`` (the count of a ground-truth patch, `render-touch --patch-points`)."""


def sample_triangles(verts: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points (n, 3) float64 uniform by area on the triangles ``faces()`` of one chart ``verts`` (25, 3).

    A chart of zero area (all vertices at one place) gives its vertex position ``n`` times.
    """
    v = np.asarray(verts, np.float64)
    tri = v[faces()]  # (32, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    p = area / total if total > 0 else np.full(len(tri), 1.0 / len(tri))
    k = rng.choice(len(tri), size=n, p=p)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)  # uniform barycentric coordinates (Osada et al. 2002)
    t = tri[k]
    return (1 - r1)[:, None] * t[:, 0] + (r1 * (1 - r2))[:, None] * t[:, 1] + (r1 * r2)[:, None] * t[:, 2]


def chart_points(charts: np.ndarray, actions, per_chart: int = CHART_POINTS, seed: int = 0) -> np.ndarray:
    """Points (P, 3) float32 sampled on the valid charts (status 2) of ``actions`` of one object.

    charts : (A, F, 25, 4) one object's chunk of a `charts*` array (canonical x, y, z, status).
    The chart of (action a, finger f) draws ``per_chart`` points from its own generator, seeded
    ``[seed, a, f]``: the same chart always gives the same points, whatever other actions are asked.
    P = per_chart × the number of status-2 charts among ``actions`` (0 without any).
    """
    ch = np.asarray(charts)
    acts = [int(a) for a in actions]
    out = [sample_triangles(ch[a, f, :, :3], per_chart, np.random.default_rng([int(seed), a, f]))
           for a in acts for f in range(ch.shape[1]) if round(float(ch[a, f, 0, 3])) == 2]
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, 3), np.float32)
