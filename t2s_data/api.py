"""A small Python API over t2s stores and the touch simulator, for notebooks (docs/api.md).

numpy in, numpy out; no torch (the torch Datasets are ``t2s_train.datasets``). Everything returned is
a small frozen dataclass holding arrays plus the frame and units they are in:

    store = open_store("demo.zarr")          # a folder or an fsspec URL (docs/stores.md)
    store.ids                                # ['procedural/sphere', ...]
    t = store.sdf("pybullet/duck")           # TSDF: values (R, R, R), grid_origin, voxel_size, ...
    touches = store.touches("pybullet/duck") # Touches of touch/grasp: status, sensor poses, depth, points
    store.charts(id), store.latents(id), store.view(id), store.frames(id)

    touches = simulate_grasp("my_mesh.obj", actions=[0, 7])   # one call: mesh -> simulated grasps

Every reader goes through the store layer (``t2s_data.store.open_store``: typed StoreError for a
missing store, stage or object) and checks the object's stage status: reading an object whose stage
did not finish is a StoreError naming the stage, never the fill value. Frames are those of
docs/conventions.md: positions of touches, charts and T-SDF grids are in the object's **canonical**
frame; ``Frames`` maps them to the simulator frame (metres) and to the mesh file's own units.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import numpy as np

from .errors import ConfigError, StoreError
from .status_codes import OK

log = logging.getLogger(__name__)

__all__ = [
    "NO_INTERSECTION",
    "NO_TOUCH",
    "TOUCH",
    "TSDF",
    "Charts",
    "Frames",
    "Latents",
    "SimulatedGrasps",
    "Store",
    "Touches",
    "View",
    "open_store",
    "simulate_grasp",
]

NO_INTERSECTION, NO_TOUCH, TOUCH = 0, 1, 2
"""Touch status codes of `touch/<mode>/status` and of a chart's status channel."""


# --- frames --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Frames:
    """One object's frame transforms (docs/conventions.md, "Frames").

    canonical = (source − norm_center) × norm_scale;  sim = (source − sim_center) × sim_scale,
    where *source* is the mesh file's own frame and units, canonical the T-SDF grid's frame
    ([−1, 1]³) and sim the simulator's (metres, bounding-box centre at the origin)."""

    norm_center: np.ndarray  # (3,) float64, source units
    norm_scale: float  # canonical units per source unit
    sim_center: np.ndarray  # (3,) float64, source units
    sim_scale: float  # metres per source unit

    @property
    def canonical_per_metre(self) -> float:
        """Canonical units per simulator metre (norm_scale / sim_scale): the scale of sensor-frame offsets."""
        return self.norm_scale / self.sim_scale

    def source_to_canonical(self, p) -> np.ndarray:
        return (np.asarray(p, np.float64) - self.norm_center) * self.norm_scale

    def canonical_to_source(self, p) -> np.ndarray:
        return np.asarray(p, np.float64) / self.norm_scale + self.norm_center

    def source_to_sim(self, p) -> np.ndarray:
        return (np.asarray(p, np.float64) - self.sim_center) * self.sim_scale

    def sim_to_source(self, p) -> np.ndarray:
        return np.asarray(p, np.float64) / self.sim_scale + self.sim_center

    def canonical_to_sim(self, p) -> np.ndarray:
        return self.source_to_sim(self.canonical_to_source(p))

    def sim_to_canonical(self, p) -> np.ndarray:
        return self.source_to_canonical(self.sim_to_source(p))


# --- what the readers return ---------------------------------------------------------------------

@dataclass(frozen=True)
class TSDF:
    """A T-SDF on its grid: ``values[i, j, k]`` is the truncated signed distance (canonical units,
    negative inside) at ``grid_origin + (i, j, k) * voxel_size`` in the canonical frame."""

    id: str
    values: np.ndarray  # (R, R, R) float32, index order [x, y, z]
    grid_origin: np.ndarray  # (3,) float64, canonical
    voxel_size: float  # canonical units
    truncation: float | None  # |values| <= truncation (None: not recorded, e.g. a reconstruction)
    frame: str = "canonical"
    units: str = "canonical"
    sign: str = "negative_inside"
    index_order: str = "xyz"

    @property
    def resolution(self) -> int:
        return int(self.values.shape[0])

    def coordinates(self) -> np.ndarray:
        """(R, R, R, 3) float64: the canonical position of every grid point."""
        r = np.arange(self.resolution)
        ijk = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1)
        return self.grid_origin + ijk * self.voxel_size

    def inside(self) -> np.ndarray:
        """(n, 3) float64: canonical positions of the grid points inside (value < 0)."""
        return self.coordinates()[self.values < 0]

    def mesh(self, level: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Marching cubes at ``level``: vertices (n, 3) float64 canonical, faces (m, 3) int64 outward."""
        from .preview import marching_cubes_mesh

        return marching_cubes_mesh(self.values, self.grid_origin, self.voxel_size, level)


@dataclass(frozen=True)
class Touches:
    """The touches of one object, leading axes (A, F): actions × fingers (grasp: 50 × 4, fingers index,
    middle, ring, thumb) or pokes × 1. Positions in the **canonical** frame; rotations are the same in
    the canonical and simulator frames (the map between them is a shift and a uniform scale)."""

    id: str
    mode: str  # "grasp" or "poke"
    actions: np.ndarray  # (A,) int64: the action (or poke) index of each row
    status: np.ndarray  # (A, F) uint8: 2 touch, 1 no touch, 0 no intersection
    sensor_pos: np.ndarray  # (A, F, 3) float32 canonical: gel centre (0 where status 0)
    sensor_rot: np.ndarray  # (A, F, 3, 3) float32: columns = sensor x, y, z axes; z out of the gel
    depth: np.ndarray | None  # (A, F, S, S) float64 metres (stored as whole micrometres), sensor camera z, 0 = nothing within 25 mm; None: not stored (ActiveVT import)
    points: np.ndarray  # (A, F, K, 3) float32 canonical: the ground-truth contact patch, K resampled points
    points_count: np.ndarray  # (A, F) int32: contact pixels before resampling (0: the patch is all zeros)
    hand_pos: np.ndarray | None = None  # grasp: (A, 3) float32 canonical, palm centre
    hand_rot: np.ndarray | None = None  # grasp: (A, 3, 3) float32, hand axes as columns, z = approach
    joint_angles: np.ndarray | None = None  # grasp: (A, F) float32 rad where each finger stopped
    rgb: np.ndarray | None = field(default=None, repr=False)  # (A, F, S, S, 3) uint8 when stored (ActiveVT import)
    direction: np.ndarray | None = None  # poke: (P, 3) float32 unit start direction from the bbox centre (sim frame)
    travel: np.ndarray | None = None  # poke: (P,) float32 sim metres the pad travelled
    frame: str = "canonical"
    units: str = "canonical (depth: metres)"

    def tactile(self) -> np.ndarray:
        """(A, F, S, S, 3) uint8 tactile images, rows v, columns u: the gel model on ``depth``
        (``t2s_data.sensor.tactile_rgb``), or the stored RGB of an ActiveVT import."""
        if self.rgb is not None:
            return self.rgb
        from .sensor import tactile_rgb

        return tactile_rgb(self.depth)

    def contact_points(self, actions: Sequence[int] | None = None) -> np.ndarray:
        """(P, 3) float32 canonical: the contact points of every touch (status 2) of ``actions``
        (action indices as in ``self.actions``; default all)."""
        rows = np.arange(len(self.actions)) if actions is None else self._rows(actions)
        st = self.status[rows]
        return self.points[rows][st == TOUCH].reshape(-1, 3)

    def _rows(self, actions: Sequence[int]) -> np.ndarray:
        where = {int(a): k for k, a in enumerate(self.actions)}
        missing = [a for a in actions if int(a) not in where]
        if missing:
            raise ConfigError(f"actions {missing} are not among these touches' actions {self.actions.tolist()}")
        return np.asarray([where[int(a)] for a in actions], np.int64)


@dataclass(frozen=True)
class Charts:
    """One object's touch charts, one 5 × 5 chart (25 vertices, ``faces`` 32 triangles) per touch,
    in the **canonical** frame. ``raw`` is the stored chunk (A, F, 25, 4): x, y, z, status — the
    layout the diffusion's touch condition takes (``t2s_train.inference.Touch2ShapePipeline``)."""

    id: str
    mode: str
    source: str  # "checkpoint" (TouchCNN), "ground-truth" (fitted), "points" (raw contact points)
    raw: np.ndarray  # (A, F, 25, 4) float32
    frame: str = "canonical"
    units: str = "canonical"

    @property
    def vertices(self) -> np.ndarray:
        """(A, F, 25, 3) float32 canonical (status 1: all at the sensor position; status 0: zeros)."""
        return self.raw[..., :3]

    @property
    def status(self) -> np.ndarray:
        """(A, F) uint8: 2 touch, 1 no touch, 0 no intersection."""
        return np.rint(self.raw[..., 0, 3]).astype(np.uint8)

    @property
    def faces(self) -> np.ndarray:
        """(32, 3) int64 triangles of a chart's vertices (counter-clockwise seen from the object side)."""
        from .charts import faces

        return faces()


@dataclass(frozen=True)
class Latents:
    """One object's VQ-VAE latent (``t2s-data encode``): latent voxel (i, j, k) lies over T-SDF voxels
    near 4·(i, j, k) (same axis order, canonical frame; a receptive field, not a crop)."""

    id: str
    latent: np.ndarray  # (C, r, r, r) float32, un-quantised encoder output
    codes: np.ndarray | None  # (r, r, r) int32 codebook indices (None: not stored)
    checkpoint_sha256: str | None
    model_config: dict[str, Any] = field(default_factory=dict, repr=False)
    index_order: str = "xyz"
    frame: str = "canonical"


@dataclass(frozen=True)
class View:
    """The initial RGB view (``t2s-data render-view``), rows v, columns u, rendered in the simulator
    frame (metres) from ``camera`` (eye, target, up, fov_deg, …)."""

    id: str
    rgb: np.ndarray  # (H, W, 3) uint8
    camera: dict[str, Any] = field(default_factory=dict)
    frame: str = "sim"


# --- the store -----------------------------------------------------------------------------------

class Store:
    """Read access to one t2s store (``open_store``). Objects are named by id (``ids``) or index."""

    def __init__(self, location, group):
        self.location = location
        self._g = group

    def __repr__(self) -> str:
        return f"Store({str(self.location)!r}, {len(self.ids)} objects, stages {self.stages})"

    @property
    def group(self):
        """The underlying ``zarr.Group`` (for arrays this API does not wrap)."""
        return self._g

    @property
    def kind(self) -> str:
        """"data" (written by t2s-data stages) or "reconstruction" (t2s-reconstruct, docs/stores.md)."""
        from .store import is_reconstruction

        return "reconstruction" if is_reconstruction(self._g) else "data"

    @property
    def ids(self) -> list[str]:
        if not hasattr(self, "_ids"):
            n = int(self._g["ids"].shape[0])
            self._ids = [str(x) for x in self._g["ids"][:]] if n else []
        return list(self._ids)

    def __len__(self) -> int:
        return len(self.ids)

    def __contains__(self, object_id: str) -> bool:
        return object_id in self.ids

    @property
    def splits(self) -> dict[str, str]:
        """id → the data set's split name (train / val / test, or ActiveVT's)."""
        if "split" not in self._g:
            return {}
        return dict(zip(self.ids, (str(x) for x in self._g["split"][:])))

    @property
    def stages(self) -> list[str]:
        """Names of the stages with a status array (sdf, touch-grasp, view, charts, encode, …)."""
        return sorted(self._g["status"].array_keys()) if "status" in self._g else []

    def status(self, stage: str) -> dict[str, str]:
        """id → "pending" / "ok" / "failed" of one stage."""
        from .status_codes import STATUS_NAMES

        if f"status/{stage}" not in self._g:
            raise StoreError(f"store {self.location} has no stage {stage!r}; stages: {', '.join(self.stages) or 'none'}")
        return {i: STATUS_NAMES.get(int(s), str(int(s))) for i, s in zip(self.ids, self._g[f"status/{stage}"][:])}

    def ok_ids(self, stage: str = "sdf") -> list[str]:
        """Ids of the objects whose ``stage`` finished ok."""
        return [i for i, s in self.status(stage).items() if s == "ok"]

    def index(self, object_id: str | int) -> int:
        """The object index of an id (an int is taken as an index and range-checked)."""
        if isinstance(object_id, (int, np.integer)):
            n = len(self.ids)
            if not 0 <= int(object_id) < n:
                raise StoreError(f"object index {object_id} out of range: the store has {n} objects")
            return int(object_id)
        from .store import find_object

        return find_object(self._g, str(object_id))

    def _ok(self, stage: str, i: int, run: str) -> None:
        if f"status/{stage}" not in self._g:
            raise StoreError(f"store {self.location} has no `{stage}` stage; run `{run}` first")
        st = int(self._g[f"status/{stage}"][i])
        if st != OK:
            why = str(self._g[f"errors/{stage}"][i]) if f"errors/{stage}" in self._g else ""
            state = {0: "pending", 2: "failed"}.get(st, str(st))
            raise StoreError(f"object {self.ids[i]!r}: stage {stage} is {state}" + (f" ({why})" if why else "")
                             + f"; run `{run}`")

    def frames(self, object_id: str | int) -> Frames:
        """The object's frame transforms (written by `t2s-data sdf`)."""
        i = self.index(object_id)
        if "norm_center" not in self._g:
            raise StoreError(f"store {self.location} holds no frames (a reconstruction store: read them from its "
                             f"gt_store {self._g.attrs.get('gt_store')!r})")
        self._ok("sdf", i, f"t2s-data sdf --store {self.location}")
        g = self._g
        return Frames(np.asarray(g["norm_center"][i], np.float64), float(g["norm_scale"][i]),
                      np.asarray(g["sim_center"][i], np.float64), float(g["sim_scale"][i]))

    def sdf(self, object_id: str | int) -> TSDF:
        """The object's T-SDF and its grid (a data store's `sdf`, or a reconstruction store's)."""
        i = self.index(object_id)
        if "sdf" not in self._g:
            raise StoreError(f"store {self.location} has no T-SDFs; run `t2s-data sdf --store {self.location}` first")
        if self.kind == "reconstruction":
            from .store import reconstruction_status

            st, errs = reconstruction_status(self._g)
            if int(st[i]) != OK:
                raise StoreError(f"object {self.ids[i]!r}: its reconstruction failed ({errs[i]})")
        else:
            self._ok("sdf", i, f"t2s-data sdf --store {self.location}")
        arr = self._g["sdf"]
        a, R = arr.attrs, int(arr.shape[1])
        return TSDF(self.ids[i], np.asarray(arr[i], np.float32),
                    np.asarray(a.get("grid_origin", [-1.0, -1.0, -1.0]), np.float64),
                    float(a.get("voxel_size", 2.0 / (R - 1))),
                    float(a["truncation"]) if "truncation" in a else None)

    def touches(self, object_id: str | int, mode: str = "grasp") -> Touches:
        """The object's simulated (or imported) touches of ``mode`` ("grasp" or "poke")."""
        from .sensor import dequantise_depth

        if mode not in ("grasp", "poke"):
            raise ConfigError(f"mode must be grasp or poke, got {mode!r}")
        i = self.index(object_id)
        stage = "import-activevt" if (f"touch/{mode}" in self._g and mode == "grasp"
                                      and self._g[f"touch/{mode}"].attrs.get("source") == "activevt") else f"touch-{mode}"
        self._ok(stage, i, f"t2s-data render-touch --store {self.location} --mode {mode}")
        g = self._g[f"touch/{mode}"]

        def read(name, dtype=None):
            if name not in g:
                return None
            x = np.asarray(g[name][i])
            return x.astype(dtype) if dtype is not None else x

        status = read("status", np.uint8)
        depth = read("depth")
        return Touches(
            id=self.ids[i], mode=mode, actions=np.arange(status.shape[0], dtype=np.int64), status=status,
            sensor_pos=read("sensor_pos", np.float32), sensor_rot=read("sensor_rot", np.float32),
            depth=None if depth is None else dequantise_depth(depth),
            points=read("points", np.float32), points_count=read("points_count", np.int32),
            hand_pos=read("hand_pos"), hand_rot=read("hand_rot"), joint_angles=read("joint_angles"), rgb=read("rgb"),
            direction=read("direction"), travel=read("travel"))

    def charts(self, object_id: str | int, source: str = "checkpoint", mode: str = "grasp") -> Charts:
        """The object's cached touch charts (``t2s-data charts``): ``source`` checkpoint (TouchCNN's,
        array `charts`), ground-truth (`charts_gt`) or points (`charts_points`); ``mode`` grasp or poke."""
        from .charts import SOURCES, array_name, stage_name

        if source not in SOURCES:
            raise ConfigError(f"source must be one of {', '.join(SOURCES)}, got {source!r}")
        i = self.index(object_id)
        name = array_name(mode, source)
        flag = {"checkpoint": "--checkpoint RUN", "ground-truth": "--ground-truth", "points": "--points"}[source]
        self._ok(stage_name(mode, source), i, f"t2s-data charts --store {self.location} {flag} --mode {mode}")
        return Charts(self.ids[i], mode, source, np.asarray(self._g[name][i], np.float32))

    def latents(self, object_id: str | int) -> Latents:
        """The object's VQ-VAE latent and codes (``t2s-data encode``)."""
        i = self.index(object_id)
        self._ok("encode", i, f"t2s-data encode --store {self.location} --checkpoint RUN")
        a = self._g["latent"].attrs
        codes = np.asarray(self._g["latent_codes"][i], np.int32) if "latent_codes" in self._g else None
        return Latents(self.ids[i], np.asarray(self._g["latent"][i], np.float32), codes,
                       a.get("checkpoint_sha256"), dict(a.get("model_config", {})))

    def view(self, object_id: str | int) -> View:
        """The object's initial RGB view (``t2s-data render-view``, or an ActiveVT import's)."""
        i = self.index(object_id)
        arr = self._g["view/rgb"] if "view/rgb" in self._g else None
        stage = "import-activevt" if arr is not None and arr.attrs.get("source") == "activevt" else "view"
        self._ok(stage, i, f"t2s-data render-view --store {self.location}")
        cam = {k: v for k, v in arr.attrs.items() if k in ("size", "fov_deg", "eye", "target", "up", "near", "far")}
        return View(self.ids[i], np.asarray(arr[i], np.uint8), cam)


def open_store(location: str | Path) -> Store:
    """Open a t2s store for reading: a folder (``str`` or ``Path``) or an fsspec URL (``str`` with ``://``).

    StoreError when it is not a t2s store (or is damaged: run `t2s-data verify`)."""
    from .store import open_store as _open
    from .store import store_location

    loc = store_location(location)
    return Store(loc, _open(loc, "r"))


# --- simulating grasps on a mesh -----------------------------------------------------------------

@dataclass(frozen=True)
class SimulatedGrasps:
    """``simulate_grasp``'s result: the touches (canonical frame of the mesh, as ``Store.touches``) and
    the frames that relate them to the mesh file (``frames``) and the simulator."""

    touches: Touches
    frames: Frames
    vertices: np.ndarray = field(repr=False)  # (n, 3) float64: the cleaned mesh, canonical frame
    faces: np.ndarray = field(repr=False)  # (m, 3) int64


MeshLike = Union[str, Path, Any]  # a mesh file, a trimesh.Trimesh, or a (vertices, faces) pair


def _mesh_arrays(mesh: MeshLike, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    from .meshio import clean_mesh, load_mesh

    if isinstance(mesh, (str, Path)):
        return load_mesh(Path(mesh), max_faces=max_faces)
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):  # trimesh.Trimesh and alike
        return clean_mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), max_faces=max_faces)
    if isinstance(mesh, tuple) and len(mesh) == 2:
        return clean_mesh(np.asarray(mesh[0]), np.asarray(mesh[1]), max_faces=max_faces)
    raise ConfigError(f"mesh must be a file path, a trimesh.Trimesh or a (vertices, faces) pair, got {type(mesh).__name__}")


def simulate_grasp(mesh: MeshLike, actions: int | Sequence[int] = 0, *, normalisation: str = "unit-cube",
                   object_id: str = "mesh", patch_points: int = 256, min_contact_pixels: int = 1, seed: int = 0,
                   hand=None, grasp=None, sensor=None, max_faces: int = 5_000_000) -> SimulatedGrasps:
    """Grasp one mesh with the four-finger hand in pybullet, exactly as ``t2s-data render-touch --mode grasp``
    does for a store's object: the same cleaning, normalisation (``normalisation``, `t2s-data sdf
    --normalisation`), simulator frame, hand, sensor and seeds (``object_id`` and ``seed`` seed the patch
    resampling, so a store object's id gives that store's touches).

    ``actions``: an action index of the 50-action sphere (docs/conventions.md, "Touch"), or several.
    ``hand`` / ``grasp`` / ``sensor``: ``HandConfig`` / ``GraspConfig`` / ``SensorConfig`` (defaults: the stage's).
    MeshError for a mesh that cannot be used, ConfigError for a bad action. Runs on the CPU in a
    pybullet DIRECT client of its own (about a second per action with the default mesh sizes)."""
    from .hand import HandConfig
    from .normalize import normalise
    from .sensor import SensorConfig, dequantise_depth, quantise_depth
    from .sim import GraspConfig
    from .stages.touch import TouchConfig, sim_to_canonical, simulate_object

    acts = [int(actions)] if isinstance(actions, (int, np.integer)) else [int(a) for a in actions]
    cfg = TouchConfig(store="", mode="grasp", patch_points=patch_points, min_contact_pixels=min_contact_pixels,
                      seed=seed, max_faces=max_faces, sensor=sensor or SensorConfig(), hand=hand or HandConfig(),
                      grasp=grasp or GraspConfig())
    cfg.validate()
    V, F = _mesh_arrays(mesh, max_faces)
    norm = normalise(V, F, normalisation, seed)
    frames = Frames(np.asarray(norm.center, np.float64), float(norm.scale), np.asarray(norm.sim_center, np.float64),
                    float(norm.sim_scale))
    res = simulate_object(norm.to_sim(V), F, cfg, object_id, actions=acts)

    def canon(x):
        return sim_to_canonical(x, frames.norm_center, frames.norm_scale, frames.sim_center, frames.sim_scale)

    valid = res.status > 0
    hit = np.abs(res.extra["hand_rot"]).sum(axis=(1, 2)) > 0
    touches = Touches(
        id=object_id, mode="grasp", actions=np.asarray(acts, np.int64), status=res.status.astype(np.uint8),
        sensor_pos=np.where(valid[..., None], canon(res.sensor_pos), 0.0).astype(np.float32),
        sensor_rot=res.sensor_rot.astype(np.float32),
        depth=dequantise_depth(quantise_depth(res.depth)),  # whole micrometres, as a store holds it
        points=np.where((res.points_count > 0)[..., None, None], canon(res.points), 0.0).astype(np.float32),
        points_count=res.points_count.astype(np.int32),
        hand_pos=np.where(hit[:, None], canon(res.extra["hand_pos"]), 0.0).astype(np.float32),
        hand_rot=res.extra["hand_rot"].astype(np.float32), joint_angles=res.extra["joint_angles"].astype(np.float32))
    return SimulatedGrasps(touches, frames, norm.to_canonical(V), F)
