"""The `import-activevt` stage: ActiveVT's pre-rendered grasps, images and point clouds into a store.

ActiveVT (facebookresearch/Active-3D-Vision-and-Touch, ``pterotactyl/utility/data_making.py``,
``save_simulation`` / ``save_point_info``) ships, per object ``<id>`` under its data folder:

- ``grasp_info/<id>/<action>/<finger>_ref_frame.npy`` — ``np.save`` of a dict ``{"pos": (3,),
  "rot": (3, 3)}`` (float32): the world pose of the finger's touch-camera link, written for every
  finger whose grasp reached the object (status ≠ ``no_intersection``);
- ``grasp_info/<id>/<action>/<finger>_touch.npy`` — the tactile RGB image, (121, 121, 3) uint8,
  and ``<finger>_points.npy`` — the contact points, (n, 3) float, object (= simulator) frame;
  both written only when that finger touched (status ``touch``);
- ``images_colourful/<id>.npy`` — the initial 256×256×3 uint8 view; ``point_cloud_info/<id>.npy``
  — 30,000 surface points (float32, simulator frame).

The stage turns them into the arrays of ``t2s-data render-touch --mode grasp`` (docs/stores.md,
"Imported ActiveVT grasps"): poses and points move from ActiveVT's simulator frame to the
canonical frame of the T-SDF with the ``sim_*``/``norm_*`` transforms of the ``sdf`` stage,
which must therefore have run on the same objects. One object per task and per chunk; the
object's status is written last, so an interrupted import resumes exactly.
"""

from __future__ import annotations

import logging
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DatasetError, MeshError, StoreError
from ..layout import create_object_array, put, put_object
from ..locking import holds_store_lock
from ..runner import ExecConfig
from ..sensor import SensorConfig
from ..store import OK, begin_stage, check_workers, has_store, open_group, open_store, stage_summary, store_location
from ._common import objects_to_do, record_failure, run_objects
from .sdf import StageResult
from .touch import NO_INTERSECTION, NO_TOUCH, TOUCH, TouchConfig, _arrays, _resample, sim_to_canonical

log = logging.getLogger(__name__)

STAGE = "import-activevt"
MODE = "grasp"
SOURCE = "activevt"  # the `source` attribute of every array this stage writes
N_ACTIONS, N_FINGERS = 50, 4
TOUCH_SIZE = 121
VIEW_SIZE = 256
GT_POINTS = 30_000
FORMAT = "pterotactyl data_making.save_simulation (grasp_info/<id>/<action>/<finger>_{ref_frame,touch,points}.npy)"

#: ActiveVT touch-camera link axes -> t2s sensor axes (columns): sensor x = link z (image columns),
#: sensor y = −link y (image rows, downwards), sensor z = link x (the camera's viewing direction).
#: Symmetric and its own inverse: sensor_rot = rot @ LINK_TO_SENSOR, rot = sensor_rot @ LINK_TO_SENSOR.
LINK_TO_SENSOR = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


class ActiveVTDataError(MeshError):
    """One object's ActiveVT files are missing, unreadable or inconsistent; fails that object only."""


@dataclass(frozen=True)
class ImportConfig:
    """Everything that determines the imported arrays (stored as the stage's config)."""

    root: Path
    store: Path  # or an fsspec URL (str)
    patch_points: int = 256  # K points kept per touch, as render-touch --patch-points
    seed: int = 0  # seed of the resampling to K points (and to 30,000 GT points when a file holds another count)
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def validate(self) -> None:
        root = Path(self.root)
        if not root.is_dir():
            raise DatasetError(f"--root {root} is not a folder; pass the ActiveVT data folder that holds grasp_info/")
        if not (root / "grasp_info").is_dir():
            raise DatasetError(
                f"--root {root} has no grasp_info/ folder; pass the ActiveVT data folder that holds "
                "grasp_info/, images_colourful/ and point_cloud_info/ (pterotactyl/object_data/)"
            )
        if not 1 <= self.patch_points <= self.sensor.size ** 2:
            raise ConfigError(f"--patch-points must be in [1, {self.sensor.size ** 2}], got {self.patch_points}")

    def identity(self) -> dict[str, Any]:
        return {"root": str(Path(self.root)), "patch_points": self.patch_points, "seed": self.seed,
                "sensor": self.sensor.as_dict(), "format": FORMAT}


# --- frames ----------------------------------------------------------------------------------------

def ref_frame_to_sensor(pos: np.ndarray, rot: np.ndarray, sensor: SensorConfig = SensorConfig()):
    """ActiveVT touch-camera pose → t2s sensor pose, both in the simulator frame.

    pos : (..., 3) camera position; rot : (..., 3, 3) link rotation (ActiveVT's ``rot``).
    Returns gel_pos (..., 3) = pos + camera_offset · sensor z, sensor_rot (..., 3, 3) = rot @
    LINK_TO_SENSOR: our renderer's camera then sits exactly at ActiveVT's camera and sees pixel
    (row v, column u) where theirs does.
    """
    srot = np.asarray(rot, np.float64) @ LINK_TO_SENSOR
    return np.asarray(pos, np.float64) + sensor.camera_offset * srot[..., :, 2], srot


def sensor_to_ref_frame(gel_pos: np.ndarray, sensor_rot: np.ndarray, sensor: SensorConfig = SensorConfig()):
    """Inverse of ``ref_frame_to_sensor`` (simulator frame): ActiveVT's (pos, rot)."""
    srot = np.asarray(sensor_rot, np.float64)
    return np.asarray(gel_pos, np.float64) - sensor.camera_offset * srot[..., :, 2], srot @ LINK_TO_SENSOR


def canonical_to_sim(points: np.ndarray, norm_center, norm_scale: float, sim_center, sim_scale: float) -> np.ndarray:
    """canonical → sim: sim = canonical × (sim_scale / norm_scale) + (norm_center − sim_center) × sim_scale."""
    nc, sc = np.asarray(norm_center, np.float64), np.asarray(sim_center, np.float64)
    return np.asarray(points, np.float64) * (sim_scale / norm_scale) + (nc - sc) * sim_scale


# --- reading one object ----------------------------------------------------------------------------

@dataclass(frozen=True)
class ActiveVTObject:
    """One object's ActiveVT data as shipped (simulator frame)."""

    status: np.ndarray  # (50, 4) uint8: 2 touch, 1 no touch, 0 no intersection
    ref_pos: np.ndarray  # (50, 4, 3) float64, zero where status 0
    ref_rot: np.ndarray  # (50, 4, 3, 3) float64, zero where status 0
    rgb: np.ndarray  # (50, 4, 121, 121, 3) uint8, zero where status != 2
    points: dict[tuple[int, int], np.ndarray]  # (a, f) -> (n, 3) float64 for status 2
    view: np.ndarray  # (256, 256, 3) uint8
    gt_points: np.ndarray  # (P, 3) float64


def _load(path: Path, root: Path, pickled: bool = False):
    from ..safeload import UnsafePickleError, load_npy

    rel = path.relative_to(root)
    try:
        data = load_npy(path) if pickled else np.load(path, allow_pickle=False)
    except UnsafePickleError as exc:
        raise ActiveVTDataError(f"{rel} was not loaded: its pickle could run code ({exc})") from None
    except Exception as exc:  # numpy raises ValueError, OSError, EOFError, UnpicklingError ...
        raise ActiveVTDataError(f"{rel} is not a readable .npy ({type(exc).__name__}: {exc})") from exc
    if pickled:
        if not (isinstance(data, np.ndarray) and data.shape == () and data.dtype == object):
            raise ActiveVTDataError(f"{rel} holds a {getattr(data, 'dtype', type(data).__name__)} array, "
                                    "not a pickled dict {'pos', 'rot'}")
        return data.item()
    if not isinstance(data, np.ndarray) or data.dtype == object:
        raise ActiveVTDataError(f"{rel} holds no numeric array")
    return data


def _uint8_image(a: np.ndarray, shape: tuple[int, ...], rel) -> np.ndarray:
    if a.shape != shape:
        raise ActiveVTDataError(f"{rel} has shape {a.shape}, expected {shape}")
    if a.dtype == np.uint8:
        return a
    f = a.astype(np.float64)
    if not np.isfinite(f).all() or f.min() < 0 or f.max() > 255:
        raise ActiveVTDataError(f"{rel} ({a.dtype}) has values outside [0, 255]")
    return np.rint(f).astype(np.uint8)


def _points(a: np.ndarray, rel, min_points: int = 1) -> np.ndarray:
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < min_points:
        raise ActiveVTDataError(f"{rel} has shape {a.shape}, expected (n >= {min_points}, 3) points")
    p = a.astype(np.float64)
    if not np.isfinite(p).all():
        raise ActiveVTDataError(f"{rel} has NaN or infinite coordinates")
    return p


def _ref_frame(d, rel) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(d, dict) or "pos" not in d or "rot" not in d:
        raise ActiveVTDataError(f"{rel} holds {type(d).__name__}, expected a dict with keys 'pos' and 'rot'")
    try:
        pos = np.asarray(d["pos"], np.float64).reshape(3)
        rot = np.asarray(d["rot"], np.float64).reshape(3, 3)
    except (TypeError, ValueError) as exc:
        raise ActiveVTDataError(f"{rel}: 'pos' must hold 3 and 'rot' 3x3 numbers ({exc})") from exc
    if not (np.isfinite(pos).all() and np.isfinite(rot).all()):
        raise ActiveVTDataError(f"{rel} has NaN or infinite values")
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-4 or np.linalg.det(rot) <= 0:
        raise ActiveVTDataError(f"{rel}: 'rot' is not a rotation matrix")
    return pos, rot


def read_object(root: Path, object_id: str) -> ActiveVTObject:
    """Read and check one object's ActiveVT files; ActiveVTDataError names the first bad file.

    Per finger: no file → no intersection (0); ``_ref_frame`` only → no touch (1); ``_ref_frame``
    + ``_touch`` + ``_points`` → touch (2); any other combination is inconsistent and fails the
    object. A missing ``<action>/`` folder counts as 4 × no intersection (ActiveVT writes only empty
    sub-folders for such actions, which some copies drop). The ``_ref_frame.npy`` files are
    pickles: import only downloads you trust.
    """
    root = Path(root)
    gdir = root / "grasp_info" / object_id
    if not gdir.is_dir():
        raise ActiveVTDataError(f"no grasp_info/{object_id}/ folder under {root}")
    status = np.full((N_ACTIONS, N_FINGERS), NO_INTERSECTION, np.uint8)
    ref_pos = np.zeros((N_ACTIONS, N_FINGERS, 3))
    ref_rot = np.zeros((N_ACTIONS, N_FINGERS, 3, 3))
    rgb = np.zeros((N_ACTIONS, N_FINGERS, TOUCH_SIZE, TOUCH_SIZE, 3), np.uint8)
    points: dict[tuple[int, int], np.ndarray] = {}
    for a in range(N_ACTIONS):
        adir = gdir / str(a)
        if not adir.is_dir():
            continue
        for f in range(N_FINGERS):
            ref, touch, pts = (adir / f"{f}_{kind}.npy" for kind in ("ref_frame", "touch", "points"))
            has = (ref.is_file(), touch.is_file(), pts.is_file())
            if has == (False, False, False):
                continue
            if has == (True, False, False):
                status[a, f] = NO_TOUCH
            elif has == (True, True, True):
                status[a, f] = TOUCH
                rgb[a, f] = _uint8_image(_load(touch, root), (TOUCH_SIZE, TOUCH_SIZE, 3), touch.relative_to(root))
                points[(a, f)] = _points(_load(pts, root), pts.relative_to(root))
            else:
                present = ", ".join(p.name for p, h in zip((ref, touch, pts), has) if h)
                missing = ", ".join(p.name for p, h in zip((ref, touch, pts), has) if not h)
                raise ActiveVTDataError(
                    f"grasp_info/{object_id}/{a}/ has {present} but not {missing} (incomplete download?)")
            ref_pos[a, f], ref_rot[a, f] = _ref_frame(_load(ref, root, pickled=True), ref.relative_to(root))
    view_path = root / "images_colourful" / f"{object_id}.npy"
    if not view_path.is_file():
        raise ActiveVTDataError(f"no images_colourful/{object_id}.npy under {root}")
    view = _uint8_image(_load(view_path, root), (VIEW_SIZE, VIEW_SIZE, 3), view_path.relative_to(root))
    gt_path = root / "point_cloud_info" / f"{object_id}.npy"
    if not gt_path.is_file():
        raise ActiveVTDataError(
            f"no point_cloud_info/{object_id}.npy under {root} (ActiveVT's loaders skip such objects)")
    gt = _points(_load(gt_path, root), gt_path.relative_to(root))
    return ActiveVTObject(status, ref_pos, ref_rot, rgb, points, view, gt)


# --- store -----------------------------------------------------------------------------------------

_SHARED = ("status", "sensor_pos", "sensor_rot", "points", "points_count")  # as render-touch --mode grasp


def _array_specs(cfg: ImportConfig, n: int) -> dict[str, tuple]:
    touch = _arrays(TouchConfig(store=cfg.store, mode=MODE, patch_points=cfg.patch_points, sensor=cfg.sensor), n)
    specs = {f"touch/{MODE}/{k}": touch[k] for k in _SHARED}
    lead, dims = (n, N_ACTIONS, N_FINGERS), ["object", "action", "finger"]
    specs[f"touch/{MODE}/rgb"] = (lead + (TOUCH_SIZE, TOUCH_SIZE, 3), "uint8", dims + ["v", "u", "colour"],
                                  {"meaning": "ActiveVT's tactile image (their gel model), 0 where status != 2"})
    specs["view/rgb"] = ((n, VIEW_SIZE, VIEW_SIZE, 3), "uint8", ["object", "v", "u", "colour"],
                         {"meaning": "ActiveVT's initial view (images_colourful)"})
    specs["gt_points"] = ((n, GT_POINTS, 3), "float32", ["object", "point", "xyz"],
                          {"frame": "canonical", "units": "canonical",
                           "meaning": "ActiveVT's ground-truth surface points (point_cloud_info)"})
    return specs


def _check_no_other_source(g, store: Path) -> None:
    """Refuse a store whose grasp or view arrays came from somewhere else (render-touch / render-view)."""
    if "touch-grasp" in g.attrs.get("stages", {}):
        raise StoreError(f"store {store} holds simulated grasps (t2s-data render-touch --mode grasp) in touch/grasp/; "
                         "import ActiveVT's grasps into a store of their own (a new --store after t2s-data sdf)")
    for path in (f"touch/{MODE}/status", "view/rgb", "gt_points"):
        if path in g and g[path].attrs.get("source") != SOURCE:
            raise StoreError(f"store {store} already holds {path} written by another stage; "
                             "import ActiveVT's data into a store of their own (a new --store after t2s-data sdf)")


def _ensure_arrays(g, cfg: ImportConfig, n: int) -> None:
    from zarr.codecs import BloscCodec, Crc32cCodec

    for path, (shape, dtype, dims, attrs) in _array_specs(cfg, n).items():
        if path in g and (tuple(g[path].shape) != shape or str(g[path].dtype) != dtype):
            del g[path]  # only reached under --force (begin_stage refuses another config otherwise)
        if path not in g:
            create_object_array(g, path, shape, dtype, fill_value=0, dimension_names=dims,
                                compressors=[BloscCodec(cname="zstd", clevel=5, shuffle="shuffle"), Crc32cCodec()])
        g[path].attrs.update({**attrs, "source": SOURCE})
    g[f"touch/{MODE}"].attrs.update({
        "mode": MODE, "source": SOURCE, "sensor": cfg.sensor.as_dict(), "frame": "canonical",
        "sim_to_canonical": "canonical = sim * norm_scale/sim_scale + (sim_center - norm_center) * norm_scale",
        "tactile_rgb": "stored: touch/grasp/rgb (ActiveVT's own gel model)",
        "depth": "absent: ActiveVT ships tactile RGB, not depth",
        "activevt_ref_frame": "pos = sim(sensor_pos) - camera_offset * sensor_rot[:, 2]; "
                              "rot = sensor_rot @ [[0, 0, 1], [0, -1, 0], [1, 0, 0]]",
    })


def _require_sdf(g, store: Path, root: Path) -> np.ndarray:
    cmd = f"`t2s-data sdf --dataset abc --root {root} --store {store}`"
    if "status/sdf" not in g or "sim_center" not in g:
        raise StoreError(f"store {store} has no T-SDF stage; ActiveVT's poses are moved to the T-SDF's frame with "
                         f"its transforms: run {cmd} first")
    name = g.attrs.get("dataset", {}).get("name")
    if name != "abc":
        raise StoreError(f"store {store} was built from data set {name!r}; ActiveVT's grasps belong to its abc "
                         f"objects: run {cmd} into a new store first")
    n = int(g.attrs["objects"])
    return g["status/sdf"][:] if n else np.zeros(0, np.uint8)


def process_object(store_path: str, index: int, cfg: ImportConfig) -> dict[str, Any]:
    """Read one object's ActiveVT files and write its arrays (runs on a worker)."""
    t0 = time.perf_counter()
    g = open_group(store_path, "r+")
    try:
        oid = str(g["ids"][index])
        obj = read_object(Path(cfg.root), oid)
        nc, ns = g["norm_center"][index], float(g["norm_scale"][index])
        sc, ss = g["sim_center"][index], float(g["sim_scale"][index])

        def canon(x):
            return sim_to_canonical(x, nc, ns, sc, ss)

        valid = obj.status > 0
        gel, srot = ref_frame_to_sensor(obj.ref_pos, obj.ref_rot, cfg.sensor)
        K = cfg.patch_points
        pts = np.zeros((N_ACTIONS, N_FINGERS, K, 3))
        count = np.zeros((N_ACTIONS, N_FINGERS), np.int32)
        key = zlib.crc32(oid.encode())
        for (a, f), p in obj.points.items():
            rng = np.random.default_rng([cfg.seed, key, a, f])
            pts[a, f] = canon(_resample(p, K, rng))
            count[a, f] = len(p)
        gt = canon(_resample(obj.gt_points, GT_POINTS, np.random.default_rng([cfg.seed, key])))
        base = f"touch/{MODE}"
        put_object(g, index, {  # each under its shard's lock (t2s_data.layout)
            f"{base}/sensor_pos": np.where(valid[..., None], canon(gel), 0.0),
            f"{base}/sensor_rot": np.where(valid[..., None, None], srot, 0.0),
            f"{base}/points": pts, f"{base}/points_count": count, f"{base}/rgb": obj.rgb,
            "view/rgb": obj.view, "gt_points": gt, f"{base}/status": obj.status, f"errors/{STAGE}": ""})
        put(g, f"status/{STAGE}", index, OK)  # last: the object is done only once its data is written
        return {"index": index, "status": OK, "error": "", "seconds": time.perf_counter() - t0,
                "touches": int((obj.status == TOUCH).sum())}
    except Exception as exc:  # one object's failure must not stop the others: record it
        return {**record_failure(g, STAGE, index, exc, t0, log), "touches": 0}


@holds_store_lock(lambda cfg: STAGE)
def run(cfg: ImportConfig, execution: ExecConfig = ExecConfig(), progress=None) -> StageResult:
    """Import every object of the store that has an ok T-SDF; the others fail with the reason."""
    t0 = time.perf_counter()
    cfg = ImportConfig(root=Path(cfg.root).expanduser().absolute(), store=store_location(cfg.store),
                       patch_points=cfg.patch_points, seed=cfg.seed, sensor=cfg.sensor)
    cfg.validate()
    store = cfg.store
    execution = check_workers(store, execution)
    if not has_store(store):
        raise StoreError(f"{store} is not a t2s store yet; run `t2s-data sdf --dataset abc --root {cfg.root} "
                         f"--store {store}` first")
    g = open_store(store, "r+")
    sdf_status = _require_sdf(g, store, cfg.root)
    _check_no_other_source(g, store)
    n = int(g.attrs["objects"])
    begin_stage(g, STAGE, cfg.identity(), execution.force)
    _ensure_arrays(g, cfg, n)
    todo = objects_to_do(g, STAGE, sdf_status)
    # done before: ok already (objects without a T-SDF were just recorded failed; they are no skip)
    done_before = int((g[f"status/{STAGE}"][:] == OK).sum()) if n else 0
    skipped = done_before
    log.info("%s: %d objects, %d to import from %s", STAGE, n, len(todo), cfg.root)
    ok = run_objects(process_object, [(str(store), i, cfg) for i in todo], execution, progress)
    summary = stage_summary(g, STAGE)
    return StageResult(STAGE, n, ok, summary["failed"], skipped, time.perf_counter() - t0,
                       summary["failures"], store)
