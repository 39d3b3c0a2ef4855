"""Mesh loading and cleaning: any supported file -> one clean triangle soup, or a MeshError."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .errors import MeshError

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")


def load_mesh(path: Path, max_faces: int = 5_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Load a mesh file, merge all its geometries and clean it.

    Returns ``vertices : (n, 3) float64`` and ``faces : (m, 3) int64``.
    Raises MeshError with a one-line reason for anything that is not a usable mesh.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"file not found: {path}")
    if path.stat().st_size == 0:
        raise MeshError("empty file (0 bytes)")
    try:
        try:
            str(path).encode("utf-8")
            loaded = trimesh.load(path, force="mesh", process=False, skip_materials=True)
        except UnicodeEncodeError:  # a file name that is not UTF-8: read it through an open file
            import io  # (bytes, not the file object: trimesh names the geometry after the file and hashes the name)

            loaded = trimesh.load(io.BytesIO(path.read_bytes()), file_type=path.suffix.lstrip(".").lower(),
                                  force="mesh", process=False, skip_materials=True)
    except Exception as exc:  # trimesh raises many types for unreadable files
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise MeshError(f"not a readable mesh ({type(exc).__name__}: {msg[:200]})") from exc
    if isinstance(loaded, trimesh.Scene):  # force='mesh' on an empty scene
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise MeshError("file holds no triangle geometry")
        loaded = trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"file holds no triangle geometry (got {type(loaded).__name__})")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    return clean_mesh(vertices, faces, max_faces=max_faces)


def clean_mesh(
    vertices: np.ndarray, faces: np.ndarray, max_faces: int = 5_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """Validate and clean a triangle soup.

    Merges vertices with identical coordinates, drops faces with repeated vertices or
    (numerically) zero area and vertices no face references, and flips every face of a mesh
    whose signed volume is negative (triangles facing inwards). Raises MeshError if nothing
    usable is left or the input has non-finite coordinates.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise MeshError("mesh has no faces")
    if len(faces) > max_faces:
        raise MeshError(f"mesh has {len(faces):,} faces, more than max_faces={max_faces:,}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError("faces reference vertices that do not exist")
    used = np.unique(faces)
    bad = ~np.isfinite(vertices[used]).all(axis=1)
    if bad.any():
        raise MeshError(f"{int(bad.sum())} of {len(used)} used vertices have NaN or infinite coordinates")
    span = float(np.ptp(vertices[used], axis=0).max())
    if not 1e-100 <= span <= 1e100:  # areas and volumes of such a mesh under- or overflow float64
        raise MeshError(f"mesh extent {span:.3g} (file units) is outside [1e-100, 1e100]; rescale the file")
    # merge exactly coincident vertices so that shared edges are shared by index
    uniq, inverse = np.unique(vertices[used], axis=0, return_inverse=True)
    remap = np.empty(len(vertices), dtype=np.int64)
    remap[used] = inverse.reshape(-1)
    faces = remap[faces]
    vertices = uniq
    # drop faces with a repeated vertex or zero area
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    tri = vertices[faces]
    extent = float(np.ptp(vertices, axis=0).max()) if len(vertices) else 0.0
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    tiny = area2 <= 1e-14 * extent**2
    keep = ~(repeated | tiny)
    if not keep.any():
        raise MeshError(f"all {len(faces)} faces are degenerate (zero area)")
    faces = faces[keep]
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    vertices = vertices[used]
    faces = remap[faces]
    # orient outward: a mesh whose triangles all face inwards has winding number -1 inside,
    # which the winding-number sign (>= 1/2 inside) would call outside everywhere
    tri = vertices[faces] - vertices.mean(axis=0)
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if volume < 0:
        log.debug("mesh faces inward (signed volume %.3g): flipped", volume)
        faces = faces[:, ::-1].copy()
    ext = np.ptp(vertices, axis=0)
    if ext.max() <= 0:
        raise MeshError("degenerate mesh: all vertices coincide")
    if ext.min() <= 1e-9 * ext.max():
        axis = "xyz"[int(np.argmin(ext))]
        raise MeshError(f"degenerate mesh: flat, zero thickness along {axis} (no inside to sign)")
    return vertices, faces


def load_record(record, max_faces: int = 5_000_000) -> tuple[np.ndarray, np.ndarray, str]:
    """Load a data set record: (vertices, faces, sha256 of the input file or generated arrays)."""
    from .datasets.base import array_sha256, file_sha256

    if record.procedural:
        from .datasets.demo import procedural_mesh

        v, f = procedural_mesh(record.procedural)
        sha = array_sha256(v, f)
        v, f = clean_mesh(v, f, max_faces=max_faces)
        return v, f, sha
    if record.path is None:
        raise MeshError("record has neither a file nor a procedural shape")
    path = Path(record.path)
    v, f = load_mesh(path, max_faces=max_faces)
    return v, f, file_sha256(path)
