"""T-SDF previews: marching-cubes meshes and PNG sheets of central slices plus shaded 3D renders."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MAX_DRAW_FACES = 60_000
"""Above this many triangles a mesh is subsampled (evenly, every k-th face) before drawing."""
FIGSIZE_IN = (14.0, 9.0)
DPI = 100
"""The preview sheet is FIGSIZE_IN * DPI = 1400 x 900 pixels."""
VIEW_ELEV, VIEW_AZIM = 20.0, -60.0
NO_SURFACE_NOTE = "no surface: the T-SDF has no zero crossing"
COLORBAR_LABEL = "T-SDF (canonical units, negative inside)"


def _origin3(grid_origin) -> np.ndarray:
    """grid_origin as a (3,) float64 vector (a scalar applies to all three axes)."""
    origin = np.asarray(grid_origin, dtype=np.float64)
    if origin.size not in (1, 3):
        raise ValueError(f"grid_origin must be a scalar or a 3-vector, got shape {origin.shape}")
    return np.broadcast_to(origin.reshape(-1), (3,)).copy()


def _check_sdf(sdf: np.ndarray) -> np.ndarray:
    sdf = np.asarray(sdf)
    if sdf.ndim != 3 or min(sdf.shape) < 2:
        raise ValueError(f"sdf must be a 3D grid with at least 2 samples per axis, got shape {sdf.shape}")
    return sdf


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume of a closed triangle mesh (positive when faces are oriented outward)."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def marching_cubes_mesh(
    sdf: np.ndarray, grid_origin, voxel_size: float, level: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Extract the ``level`` iso-surface of an SDF grid (index order [x, y, z], negative inside).

    Voxel (i, j, k) sits at ``grid_origin + (i, j, k) * voxel_size``. Returns ``vertices : (n, 3)
    float64`` in world (canonical) coordinates and ``faces : (m, 3) int64`` oriented outward.
    Raises ValueError if the grid is malformed, not finite, or the level is not crossed.
    """
    from skimage.measure import marching_cubes

    sdf = _check_sdf(sdf)
    origin = _origin3(grid_origin)
    voxel_size = float(voxel_size)
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    if not np.isfinite(sdf).all():
        raise ValueError("sdf contains NaN or infinite values; marching cubes needs a finite grid")
    lo, hi = float(sdf.min()), float(sdf.max())
    if not lo < level < hi:
        raise ValueError(
            f"the SDF does not cross level {level} (values span [{lo:.4g}, {hi:.4g}]): no surface to extract"
        )
    verts, faces, _normals, _values = marching_cubes(
        sdf.astype(np.float64, copy=False), level=level, spacing=(voxel_size,) * 3, allow_degenerate=False
    )
    vertices = verts.astype(np.float64) + origin
    faces = faces.astype(np.int64)
    if len(faces) and signed_volume(vertices, faces) < 0:
        faces = faces[:, ::-1].copy()
    return vertices, faces


def _light_direction(elev: float = VIEW_ELEV, azim: float = VIEW_AZIM) -> np.ndarray:
    """A unit light direction from the camera side, raised and turned a little (headlight-ish)."""
    e, a = np.radians(elev + 25.0), np.radians(azim - 30.0)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def render_mesh(ax, vertices: np.ndarray, faces: np.ndarray, color=(0.6, 0.7, 0.9)):
    """Draw a triangle mesh on a 3D axes with Lambert shading from face normals.

    Faces beyond MAX_DRAW_FACES are subsampled evenly. Sets equal aspect and limits [-1, 1]^3.
    Returns the Poly3DCollection that was added (None for an empty mesh).
    """
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.set_zlim(-1, 1)
    ax.set_box_aspect((1, 1, 1), zoom=0.95)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_ticks([-1.0, -0.5, 0.0, 0.5, 1.0])
    ax.tick_params(labelsize=8)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.view_init(elev=VIEW_ELEV, azim=VIEW_AZIM)
    if len(faces) == 0:
        return None
    if len(faces) > MAX_DRAW_FACES:
        step = int(np.ceil(len(faces) / MAX_DRAW_FACES))
        log.debug("subsampling %d faces by %d for drawing", len(faces), step)
        faces = faces[::step]
    tri = vertices[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)
    lambert = np.clip(normals @ _light_direction(), 0.0, 1.0)
    shade = 0.3 + 0.7 * lambert
    rgb = np.clip(np.asarray(color, dtype=np.float64)[None, :3] * shade[:, None], 0.0, 1.0)
    # edges in the face colour hide the anti-aliasing seams between neighbouring triangles
    coll = Poly3DCollection(tri, facecolors=rgb, edgecolors=rgb, linewidths=0.3)
    ax.add_collection3d(coll)
    return coll


def _slice_panel(ax, plane: np.ndarray, coords_u: np.ndarray, coords_v: np.ndarray, truncation: float, names):
    """One mid-plane: plane[u, v] drawn with u horizontal, v vertical, zero contour in black."""
    du = coords_u[1] - coords_u[0]
    dv = coords_v[1] - coords_v[0]
    extent = (coords_u[0] - du / 2, coords_u[-1] + du / 2, coords_v[0] - dv / 2, coords_v[-1] + dv / 2)
    im = ax.imshow(
        plane.T, origin="lower", extent=extent, cmap="RdBu", vmin=-truncation, vmax=truncation,
        interpolation="nearest", aspect="equal",
    )
    if plane.min() < 0 < plane.max():
        ax.contour(coords_u, coords_v, plane.T, levels=[0.0], colors="k", linewidths=1.2)
    ax.set_xlabel(f"{names[0]} (canonical)")
    ax.set_ylabel(f"{names[1]} (canonical)")
    return im


def render_sdf_preview(
    sdf: np.ndarray,
    grid_origin,
    voxel_size: float,
    truncation: float,
    out_path,
    title: str = "",
    mesh: tuple[np.ndarray, np.ndarray] | None = None,
) -> Path:
    """Write a 1400x900 PNG: the x/y/z central slices of the T-SDF and a shaded marching-cubes render.

    ``mesh`` (vertices, faces), if given, is drawn in a fourth panel as the normalised input mesh.
    A grid without a zero crossing is rendered with a note in place of the surface. Returns out_path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t0 = time.perf_counter()
    sdf = _check_sdf(sdf)
    origin = _origin3(grid_origin)
    voxel_size = float(voxel_size)
    truncation = float(truncation)
    if not truncation > 0:
        raise ValueError(f"truncation must be positive, got {truncation}")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)

    coords = [origin[a] + np.arange(sdf.shape[a]) * voxel_size for a in range(3)]
    mid = [n // 2 for n in sdf.shape]

    fig = Figure(figsize=FIGSIZE_IN, dpi=DPI)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(
        2, 6, height_ratios=(1.0, 1.2), left=0.05, right=0.9, bottom=0.05, top=0.92, wspace=0.6, hspace=0.3
    )
    slice_axes = [fig.add_subplot(gs[0, 2 * i : 2 * i + 2]) for i in range(3)]
    panels = (
        (sdf[mid[0], :, :], 1, 2, ("y", "z"), f"x = {coords[0][mid[0]]:+.3f} (slice {mid[0]})"),
        (sdf[:, mid[1], :], 0, 2, ("x", "z"), f"y = {coords[1][mid[1]]:+.3f} (slice {mid[1]})"),
        (sdf[:, :, mid[2]], 0, 1, ("x", "y"), f"z = {coords[2][mid[2]]:+.3f} (slice {mid[2]})"),
    )
    im = None
    for ax, (plane, au, av, names, label) in zip(slice_axes, panels):
        im = _slice_panel(ax, np.asarray(plane, dtype=np.float64), coords[au], coords[av], truncation, names)
        ax.set_title(label)
    top = slice_axes[-1].get_position()
    cax = fig.add_axes((0.925, top.y0, 0.012, top.height))
    fig.colorbar(im, cax=cax, label=COLORBAR_LABEL, extend="both")

    if mesh is None:
        ax3d = fig.add_subplot(gs[1, 1:5], projection="3d")
    else:
        ax3d = fig.add_subplot(gs[1, 0:3], projection="3d")
    try:
        vertices, faces = marching_cubes_mesh(sdf, origin, voxel_size)
    except ValueError as exc:
        log.warning("%s: %s", out_path.name, exc)
        render_mesh(ax3d, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
        ax3d.text2D(0.5, 0.5, NO_SURFACE_NOTE, transform=ax3d.transAxes, ha="center", va="center",
                    fontsize=13, color="crimson", bbox=dict(facecolor="white", edgecolor="crimson", alpha=0.9))
        ax3d.set_title("marching cubes (level 0)")
    else:
        render_mesh(ax3d, vertices, faces)
        ax3d.set_title(f"marching cubes (level 0): {len(vertices)} vertices, {len(faces)} faces")

    if mesh is not None:
        ref_v, ref_f = mesh
        ax_ref = fig.add_subplot(gs[1, 3:6], projection="3d")
        render_mesh(ax_ref, ref_v, ref_f, color=(0.85, 0.75, 0.55))
        ax_ref.set_title(f"normalised input mesh: {len(ref_v)} vertices, {len(ref_f)} faces")

    if title:
        fig.suptitle(title, fontsize=14)
    fig.savefig(out_path, dpi=DPI, format="png")
    log.debug("wrote %s in %.2fs", out_path, time.perf_counter() - t0)
    return out_path
