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

CATEGORIES = ("procedural", "pybullet", "random_urdfs", "parametric")
DEFAULT_CATEGORIES = ("procedural", "pybullet", "random_urdfs")
"""What the demo lists without ``config.categories``; ``parametric`` is asked for by name."""

#: Parametric families (category ``parametric``): object i is family FAMILIES[i % 6], its dimensions
#: and orientation drawn from a generator seeded by (PARAMETRIC_SEED, i), so an id names its mesh.
FAMILIES = ("box", "cylinder", "capsule", "torus", "superquadric", "union")
PARAMETRIC_COUNT = 1200
PARAMETRIC_SEED = 15_2025


def procedural_mesh(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Tessellate a procedural shape of ``PROCEDURAL_SHAPES``.

    Returns ``vertices : (n, 3) float64`` and ``faces : (m, 3) int64`` of a watertight mesh
    with outward-facing (counter-clockwise seen from outside) triangles. Raises ConfigError for
    an unknown name.
    """
    import trimesh

    if name.startswith("parametric/"):
        return parametric_mesh(name)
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


def parametric_name(index: int) -> str:
    """``parametric/<family>-<index:04d>`` of parametric object ``index`` (family FAMILIES[index % 6])."""
    return f"parametric/{FAMILIES[index % len(FAMILIES)]}-{index:04d}"


def parametric_params(name: str) -> dict:
    """The family, dimensions (canonical units of order 1) and rotation (3 × 3) of a parametric object.

    box: extents U(0.2, 1)³; cylinder: radius U(0.1, 0.45), height U(0.2, 1); capsule: radius
    U(0.1, 0.35), height U(0.1, 0.8) between the hemisphere centres; torus: major U(0.25, 0.45),
    minor U(0.06, 0.5·major); superquadric (superellipsoid): semi-axes U(0.2, 0.6)³, exponents
    ε₁, ε₂ U(0.3, 1.8); union: 2–3 boxes / spheres / capsules at offsets U(−0.3, 0.3)³. Rotation:
    uniform (QR of a Gaussian matrix, det +1).
    """
    try:
        family, index = name.split("/", 1)[1].rsplit("-", 1)
        index_i = int(index)
    except (IndexError, ValueError):
        raise ConfigError(f"bad parametric shape name {name!r}; expected parametric/<family>-<index>") from None
    if family not in FAMILIES or FAMILIES[index_i % len(FAMILIES)] != family or index_i < 0:
        raise ConfigError(f"unknown parametric shape {name!r}; object i is {FAMILIES}[i % {len(FAMILIES)}]")
    rng = np.random.default_rng([PARAMETRIC_SEED, index_i])
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.diag(r))
    if np.linalg.det(rot) < 0:
        rot[:, 0] = -rot[:, 0]
    p: dict = {"family": family, "rotation": rot.tolist()}
    if family == "box":
        p["extents"] = rng.uniform(0.2, 1.0, 3).tolist()
    elif family == "cylinder":
        p.update(radius=float(rng.uniform(0.1, 0.45)), height=float(rng.uniform(0.2, 1.0)))
    elif family == "capsule":
        p.update(radius=float(rng.uniform(0.1, 0.35)), height=float(rng.uniform(0.1, 0.8)))
    elif family == "torus":
        major = float(rng.uniform(0.25, 0.45))
        p.update(major=major, minor=float(rng.uniform(0.06, 0.5 * major)))
    elif family == "superquadric":
        p.update(axes=rng.uniform(0.2, 0.6, 3).tolist(), exponents=rng.uniform(0.3, 1.8, 2).tolist())
    else:
        parts = []
        for _ in range(int(rng.integers(2, 4))):
            kind = str(rng.choice(["box", "sphere", "capsule"]))
            parts.append({"kind": kind, "offset": rng.uniform(-0.3, 0.3, 3).tolist(),
                          "size": rng.uniform(0.15, 0.4, 3).tolist()})
        p["parts"] = parts
    return p


def _union_sdf(parts: list[dict], X: np.ndarray) -> np.ndarray:
    """min over the parts of their exact signed distances at points X (…, 3)."""
    d = np.full(X.shape[:-1], np.inf)
    for part in parts:
        q = X - np.asarray(part["offset"])
        s = np.asarray(part["size"])
        if part["kind"] == "sphere":
            di = np.linalg.norm(q, axis=-1) - s[0]
        elif part["kind"] == "box":
            b = np.abs(q) - s
            di = np.linalg.norm(np.maximum(b, 0), axis=-1) + np.minimum(b.max(-1), 0)
        else:  # capsule along z: radius s[0], half-length s[1]
            z = np.clip(q[..., 2], -s[1], s[1])
            di = np.linalg.norm(q - np.stack([np.zeros_like(z), np.zeros_like(z), z], -1), axis=-1) - s[0]
        d = np.minimum(d, di)
    return d


def parametric_mesh(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Watertight, outward-oriented mesh (vertices (n, 3) float64, faces (m, 3) int64) of a parametric object."""
    import trimesh

    p = parametric_params(name)
    fam = p["family"]
    if fam == "box":
        mesh = trimesh.creation.box(extents=p["extents"])
    elif fam == "cylinder":
        mesh = trimesh.creation.cylinder(radius=p["radius"], height=p["height"], sections=64)
    elif fam == "capsule":
        mesh = trimesh.creation.capsule(height=p["height"], radius=p["radius"], count=[32, 32])
    elif fam == "torus":
        mesh = trimesh.creation.torus(major_radius=p["major"], minor_radius=p["minor"], major_sections=64,
                                      minor_sections=32)
    elif fam == "superquadric":  # the unit sphere's directions mapped onto the superellipsoid
        mesh = trimesh.creation.icosphere(subdivisions=4)
        v = np.asarray(mesh.vertices)
        eta = np.arcsin(np.clip(v[:, 2], -1, 1))
        omega = np.arctan2(v[:, 1], v[:, 0])
        e1, e2 = p["exponents"]

        def f(x, e):
            return np.sign(x) * np.abs(x) ** e

        a = p["axes"]
        mesh = trimesh.Trimesh(np.stack([a[0] * f(np.cos(eta), e1) * f(np.cos(omega), e2),
                                         a[1] * f(np.cos(eta), e1) * f(np.sin(omega), e2),
                                         a[2] * f(np.sin(eta), e1)], -1), mesh.faces, process=False)
    else:  # union: marching cubes of the min of the parts' signed distances
        from skimage.measure import marching_cubes

        n = 72
        ax = np.linspace(-1.0, 1.0, n)
        X = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1)
        verts, faces, _, _ = marching_cubes(_union_sdf(p["parts"], X), 0.0, spacing=(ax[1] - ax[0],) * 3)
        mesh = trimesh.Trimesh(verts - 1.0, faces[:, ::-1], process=True)
    mesh.apply_transform(np.block([[np.asarray(p["rotation"]), np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
    if mesh.volume < 0:
        mesh.invert()
    return np.ascontiguousarray(mesh.vertices, dtype=np.float64), np.ascontiguousarray(mesh.faces, dtype=np.int64)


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
    ``pybullet/random_urdfs/<n>``, then (only when ``config.categories`` names it) the
    ``PARAMETRIC_COUNT`` objects ``parametric/<family>-<i>`` of ``parametric_params``; categories
    ``procedural``, ``pybullet``, ``random_urdfs``, ``parametric`` (``config.categories`` keeps only those); split by position (``position_split``: 80/10/10 for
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
        wanted = set(config.categories or DEFAULT_CATEGORIES)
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
        if "parametric" in wanted:
            for i in range(PARAMETRIC_COUNT):
                name = parametric_name(i)
                records.append(MeshRecord(id=name, path=None, split=split_of(name), category="parametric",
                                          procedural=name))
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
