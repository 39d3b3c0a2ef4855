"""Built-in demo data set: analytic procedural shapes plus the meshes shipped in the pybullet_data wheel."""

from __future__ import annotations

import copy
import dataclasses
import logging
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DatasetError
from .base import DatasetConfig, MeshRecord, apply_limit, read_split_json

log = logging.getLogger(__name__)

#: Analytic parameters of each procedural shape (units of order 1, all centred on the origin,
#: axis of symmetry along z). ``capsule.height`` is the distance between the two hemisphere
#: centres (total length height + 2 * radius); ``cone`` has its base disc at ``z = base_z`` and
#: its apex at ``z = base_z + height``; ``torus`` has its ring in the xy plane.
PROCEDURAL_SHAPES: dict[str, dict] = {
    "sphere": {"kind": "sphere", "radius": 0.5, "subdivisions": 4},
    "box": {"kind": "box", "extents": [0.9, 0.6, 0.4]},
    "torus": {"kind": "torus", "major": 0.35, "minor": 0.15, "major_sections": 64, "minor_sections": 32},
    "capsule": {"kind": "capsule", "radius": 0.25, "height": 0.5, "count": [32, 32]},
    "cylinder": {"kind": "cylinder", "radius": 0.3, "height": 0.8, "sections": 64},
    "cone": {"kind": "cone", "radius": 0.4, "height": 0.8, "base_z": -0.4, "sections": 64},
}

#: object-like meshes of pybullet_data (relative paths; any missing in an installed version are skipped)
PYBULLET_MESHES: tuple[str, ...] = (
    "bunny.obj",
    "domino/domino.obj",
    "duck.obj",
    "jenga/jenga.obj",
    "lego/lego.obj",
    "objects/mug.obj",
    "soccerball.obj",
    "sphere_smooth.obj",
    "teddy2_VHACD_CHs.obj",
    "torus/torus_textured.obj",
    "toys/shape_sorter.obj",
    "tray/tray_textured.obj",
)

CATEGORIES = ("procedural", "pybullet", "random_urdfs")


def procedural_mesh(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Tessellate a procedural shape of ``PROCEDURAL_SHAPES``.

    Returns ``vertices : (n, 3) float64`` and ``faces : (m, 3) int64`` of a watertight mesh
    with outward-facing (counter-clockwise seen from outside) triangles. Raises ConfigError for
    an unknown name.
    """
    import trimesh

    if name not in PROCEDURAL_SHAPES:
        raise ConfigError(
            f"unknown procedural shape {name!r}; known: {', '.join(PROCEDURAL_SHAPES)}"
        )
    p = PROCEDURAL_SHAPES[name]
    kind = p["kind"]
    if kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=p["subdivisions"], radius=p["radius"])
    elif kind == "box":
        mesh = trimesh.creation.box(extents=p["extents"])
    elif kind == "torus":
        mesh = trimesh.creation.torus(
            major_radius=p["major"], minor_radius=p["minor"],
            major_sections=p["major_sections"], minor_sections=p["minor_sections"],
        )
    elif kind == "capsule":
        mesh = trimesh.creation.capsule(height=p["height"], radius=p["radius"], count=list(p["count"]))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=p["radius"], height=p["height"], sections=p["sections"])
    elif kind == "cone":
        mesh = trimesh.creation.cone(radius=p["radius"], height=p["height"], sections=p["sections"])
        mesh.apply_translation([0.0, 0.0, p["base_z"]])  # trimesh puts the base at z = 0
    else:  # pragma: no cover - PROCEDURAL_SHAPES and this function are edited together
        raise ConfigError(f"procedural shape {name!r} has unknown kind {kind!r}")
    if mesh.volume < 0:
        mesh.invert()
    vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    return vertices, faces


def _pybullet_root() -> Path:
    try:
        import pybullet_data
    except ImportError as exc:
        raise DatasetError(
            "the demo data set needs the pybullet wheel's data folder; install pybullet "
            "(pip install pybullet) or use another data set"
        ) from exc
    return Path(pybullet_data.getDataPath())


def _random_urdf_key(folder: Path) -> tuple[int, int | str]:
    return (0, int(folder.name)) if folder.name.isdigit() else (1, folder.name)


class DemoReader:
    """The demo data set, in this order: procedural shapes (``path=None``), named pybullet_data
    meshes, then every ``random_urdfs/<n>/<n>.obj`` sorted numerically by folder.

    ids ``procedural/<name>``, ``pybullet/<relative path without suffix>``,
    ``pybullet/random_urdfs/<n>``; categories ``procedural``, ``pybullet``, ``random_urdfs``
    (``config.categories`` keeps only those); split by position (``position_split``: 80/10/10 for
    any ``--limit``) or from a JSON ``config.split_file``. ``config.root`` is not used. ``random_urdfs/168/168.obj`` is an empty
    mesh and is kept: the loader fails that one object with a reason.
    """

    name = "demo"

    def list(self, config: DatasetConfig) -> list[MeshRecord]:
        """Return records in the fixed order above (first ``config.limit``)."""
        if config.root is not None:
            log.info("demo: --root %s is not used (the demo data set is built in)", config.root)
        unknown = [c for c in config.categories if c not in CATEGORIES]
        if unknown:
            raise ConfigError(
                f"unknown demo categor{'y' if len(unknown) == 1 else 'ies'} {', '.join(map(repr, unknown))}; "
                f"known: {', '.join(CATEGORIES)}"
            )
        wanted = set(config.categories or CATEGORIES)
        splits = read_split_json(Path(config.split_file)) if config.split_file is not None else None

        def split_of(oid: str) -> str:  # by position below unless a split file is given
            return "" if splits is None else splits.get(oid, "")

        records: list[MeshRecord] = []
        if "procedural" in wanted:
            for shape in PROCEDURAL_SHAPES:
                oid = f"procedural/{shape}"
                records.append(
                    MeshRecord(
                        id=oid, path=None, split=split_of(oid), category="procedural", procedural=shape,
                        extra={"params": copy.deepcopy(PROCEDURAL_SHAPES[shape])},
                    )
                )
        if wanted & {"pybullet", "random_urdfs"}:
            data = _pybullet_root()
            if "pybullet" in wanted:
                for rel in PYBULLET_MESHES:
                    path = data / rel
                    if not path.is_file():
                        log.debug("demo: %s is not in this pybullet_data; skipped", rel)
                        continue
                    oid = "pybullet/" + Path(rel).with_suffix("").as_posix()
                    records.append(MeshRecord(id=oid, path=path, split=split_of(oid), category="pybullet"))
            if "random_urdfs" in wanted:
                folder = data / "random_urdfs"
                if not folder.is_dir():
                    raise DatasetError(
                        f"{folder} does not exist: this pybullet wheel lacks random_urdfs; "
                        "reinstall pybullet or pass --categories procedural,pybullet"
                    )
                for sub in sorted((p for p in folder.iterdir() if p.is_dir()), key=_random_urdf_key):
                    path = sub / f"{sub.name}.obj"
                    if not path.is_file():
                        objs = sorted(sub.glob("*.obj"))
                        if not objs:
                            continue
                        path = objs[0]
                    oid = f"pybullet/random_urdfs/{sub.name}"
                    records.append(
                        MeshRecord(id=oid, path=path, split=split_of(oid), category="random_urdfs")
                    )
        if not records:
            raise DatasetError("the demo data set found no meshes in the pybullet_data folder")
        if splits is None:
            records = [dataclasses.replace(r, split=position_split(i)) for i, r in enumerate(records)]
        return apply_limit(records, config.limit)


def position_split(index: int) -> str:
    """Demo split by position in the listed order: every 10th from the 5th is val, from the 10th test.

    Any ``--limit`` then holds 80/10/10 (to within one object), so a small demo store always
    has held-out objects; the order is fixed by the installed pybullet_data.
    """
    return {4: "val", 9: "test"}.get(index % 10, "train")
