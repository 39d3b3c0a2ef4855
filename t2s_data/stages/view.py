"""The `render-view` stage: the initial RGB image of every object (ActiveVT's T+V input).

256×256 RGB, vertical FOV 60°, camera at (−0.3, 0, 0.3) in the simulator frame looking at the
origin with +z up (PROTOCOLS.md), rendered on the CPU by pybullet's TinyRenderer in DIRECT mode.
The object is drawn in one clay colour (smooth normals, split at sharp edges) on a white background.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, MeshError
from ..layout import create_object_array, put, put_object
from ..locking import holds_store_lock
from ..runner import ExecConfig
from ..store import OK, as_location, begin_stage, check_workers, open_group, open_store, stage_summary
from ._common import objects_to_do, record_failure, run_objects
from .sdf import StageResult
from .touch import _record, require_sdf

log = logging.getLogger(__name__)

STAGE = "view"


@dataclass(frozen=True)
class ViewConfig:
    store: Path  # or an fsspec URL (str)
    size: int = 256
    fov_deg: float = 60.0
    eye: tuple[float, float, float] = (-0.3, 0.0, 0.3)
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    near: float = 0.01
    far: float = 10.0
    colour: tuple[float, float, float] = (0.78, 0.62, 0.48)
    max_faces: int = 5_000_000

    def validate(self) -> None:
        if not 16 <= self.size <= 2048:
            raise ConfigError(f"--size must be in [16, 2048], got {self.size}")
        if not 1 <= self.fov_deg <= 170:
            raise ConfigError(f"--fov must be in [1, 170] degrees, got {self.fov_deg}")
        if not 0 < self.near < self.far:
            raise ConfigError(f"need 0 < --near < --far, got {self.near}, {self.far}")
        view = np.subtract(self.target, self.eye)
        if np.linalg.norm(view) < 1e-9 or np.linalg.norm(np.cross(view, self.up)) < 1e-9 * np.linalg.norm(view):
            raise ConfigError(f"--eye {self.eye} must differ from --target {self.target}, and --up {self.up} must not "
                              "be parallel to the viewing direction")
        if not all(0.0 <= c <= 1.0 for c in self.colour):
            raise ConfigError(f"--colour components must be in [0, 1], got {self.colour}")
        if self.max_faces < 1:
            raise ConfigError(f"--max-faces must be ≥ 1, got {self.max_faces}")

    def identity(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("store")
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def render_view(V_sim: np.ndarray, F: np.ndarray, cfg: ViewConfig) -> np.ndarray:
    """(size, size, 3) uint8 RGB of a mesh in the simulator frame."""
    import trimesh

    from ..sim import MAX_SHAPE_FACES, import_pybullet

    pb = import_pybullet()

    shaded = trimesh.Trimesh(V_sim, F, process=False).smooth_shaded  # vertices split at sharp edges
    V_sim, F, normals = np.asarray(shaded.vertices), np.asarray(shaded.faces), np.asarray(shaded.vertex_normals)
    cid = pb.connect(pb.DIRECT)
    try:
        F = np.asarray(F)
        chunks = ([(np.arange(len(V_sim)), F)] if len(F) <= MAX_SHAPE_FACES else  # pybullet's index limit:
                  [np.unique(F[k:k + MAX_SHAPE_FACES], return_inverse=True)      # one body per chunk
                   for k in range(0, len(F), MAX_SHAPE_FACES)])
        for used, local in chunks:
            vs = pb.createVisualShape(pb.GEOM_MESH, vertices=V_sim[used].tolist(), indices=local.ravel().tolist(),
                                      normals=np.asarray(normals)[used].tolist(), rgbaColor=[*cfg.colour, 1.0],
                                      physicsClientId=cid)
            if vs < 0:
                raise MeshError("pybullet could not create a visual shape from the mesh")
            pb.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, physicsClientId=cid)
        view = pb.computeViewMatrix(list(cfg.eye), list(cfg.target), list(cfg.up))
        proj = pb.computeProjectionMatrixFOV(cfg.fov_deg, 1.0, cfg.near, cfg.far)
        _, _, rgba, _, _ = pb.getCameraImage(cfg.size, cfg.size, view, proj, renderer=pb.ER_TINY_RENDERER,
                                             physicsClientId=cid)
    except pb.error as exc:
        raise MeshError(f"pybullet cannot render the mesh: {exc}") from None
    finally:
        pb.disconnect(physicsClientId=cid)
    return np.asarray(rgba, np.uint8).reshape(cfg.size, cfg.size, 4)[..., :3].copy()


def process_object(store_path: str, index: int, cfg: ViewConfig) -> dict[str, Any]:
    from ..meshio import load_record

    t0 = time.perf_counter()
    g = open_group(store_path, "r+")
    try:
        V, F, sha = load_record(_record(g, index), max_faces=cfg.max_faces)
        if sha != str(g["source_sha256"][index]):
            raise MeshError("the mesh changed since its T-SDF was computed (SHA-256 differs); rerun `t2s-data sdf --force`")
        V_sim = (V - g["sim_center"][index]) * float(g["sim_scale"][index])
        put_object(g, index, {"view/rgb": render_view(V_sim, F, cfg), f"errors/{STAGE}": ""})
        put(g, f"status/{STAGE}", index, OK)
        return {"index": index, "status": OK, "error": ""}
    except Exception as exc:  # one object's failure must not stop the others: record it
        return record_failure(g, STAGE, index, exc, t0, log)


@holds_store_lock(lambda cfg: STAGE)
def run(cfg: ViewConfig, execution: ExecConfig = ExecConfig(), progress=None) -> StageResult:
    from zarr.codecs import BloscCodec, Crc32cCodec

    cfg.validate()
    t0 = time.perf_counter()
    store = as_location(cfg.store)
    execution = check_workers(store, execution)
    g = open_store(store, "r+")
    sdf_status = require_sdf(g, store)
    n = int(g.attrs["objects"])
    begin_stage(g, STAGE, cfg.identity(), execution.force)
    shape = (n, cfg.size, cfg.size, 3)
    if "view/rgb" in g and g["view/rgb"].attrs.get("source") == "activevt" and not execution.force:
        from ..errors import StoreError

        raise StoreError("the views of this store were imported from ActiveVT (import-activevt); rendering would "
                         "overwrite them: use another --store, or --force to replace them")
    if "view/rgb" in g and tuple(g["view/rgb"].shape) != shape:
        del g["view/rgb"]  # only reached under --force
    if "view/rgb" not in g:
        # the colour dimension is not named "rgb": xarray takes a dimension named like an array for its coordinate
        create_object_array(g, "view/rgb", shape, "uint8", fill_value=0, dimension_names=["object", "v", "u", "colour"],
                            compressors=[BloscCodec(cname="zstd", clevel=5, shuffle="shuffle"), Crc32cCodec()])
    g["view/rgb"].attrs.update({"source": "render-view", "frame": "simulator", **cfg.identity(),
                                "camera": "pybullet computeViewMatrix(eye, target, up) + computeProjectionMatrixFOV"})
    todo = objects_to_do(g, STAGE, sdf_status)
    # done before: ok already (objects without a T-SDF were just recorded failed; they are no skip)
    done_before = int((g[f"status/{STAGE}"][:] == OK).sum()) if n else 0
    ok = run_objects(process_object, [(str(store), i, cfg) for i in todo], execution, progress)
    summary = stage_summary(g, STAGE)
    return StageResult(STAGE, n, ok, summary["failed"], done_before, time.perf_counter() - t0,
                       summary["failures"], store)
