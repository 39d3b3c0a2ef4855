"""The `render-touch` stage: simulated grasps (ActiveVT protocol) or pokes (TouchSDF) per object.

For every object with a T-SDF, the cleaned mesh is reloaded (its input hash must match the one
the T-SDF was computed from), put in the simulator frame stored by the `sdf` stage and simulated
in pybullet (``t2s_data.sim``); every sensor renders a depth image (``t2s_data.sensor``). Poses
and patch points are written in the canonical frame of the T-SDF, depth in sensor metres.
Arrays live under ``touch/<mode>/`` (docs/stores.md); one object per chunk; the object's status
is written last, so an interrupted run resumes exactly.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..choices import TOUCH_MODES
from ..errors import ConfigError, MeshError, StoreError
from ..hand import FINGERS, HandConfig
from ..locking import holds_store_lock
from ..runner import ExecConfig, kernel_threads_for
from ..sensor import SensorConfig, quantise_depth
from ..sim import GraspConfig
from ..sphere import N_ACTIONS
from ..store import OK, as_location, begin_stage, check_workers, open_group, open_store, stage_summary
from ._common import objects_to_do, record_failure, run_objects
from .sdf import StageResult

log = logging.getLogger(__name__)

MODES = TOUCH_MODES
NO_INTERSECTION, NO_TOUCH, TOUCH = 0, 1, 2
TOUCH_CODES = {str(NO_INTERSECTION): "no_intersection", str(NO_TOUCH): "no_touch", str(TOUCH): "touch"}
_KERNEL_LOCK = threading.Lock()


def stage_name(mode: str) -> str:
    return f"touch-{mode}"


@dataclass(frozen=True)
class TouchConfig:
    store: Path  # or an fsspec URL (str)
    mode: str = "grasp"
    pokes: int = 20  # poke mode: touches per object
    poke_radius: float = 0.55  # poke start distance, × bbox diagonal
    patch_points: int = 256  # K points kept per touch (resampled from the contact pixels)
    min_contact_pixels: int | None = None  # None: 1 for grasps (ActiveVT), 50 for pokes
    seed: int = 0
    max_faces: int = 5_000_000
    sensor: SensorConfig = field(default_factory=SensorConfig)
    hand: HandConfig = field(default_factory=HandConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not 1 <= self.pokes <= 10_000:
            raise ConfigError(f"--pokes must be in [1, 10000], got {self.pokes}")
        if not 1 <= self.patch_points <= self.sensor.size ** 2:
            raise ConfigError(f"--patch-points must be in [1, {self.sensor.size ** 2}], got {self.patch_points}")
        if self.min_contact_pixels is not None and self.min_contact_pixels < 1:
            raise ConfigError(f"--min-contact-pixels must be >= 1, got {self.min_contact_pixels}")
        if self.poke_radius <= 0.5:
            raise ConfigError(f"--poke-radius must exceed 0.5 bbox diagonals (start outside the object), got {self.poke_radius}")

    @property
    def contact_pixels(self) -> int:
        if self.min_contact_pixels is not None:
            return self.min_contact_pixels
        return 1 if self.mode == "grasp" else 50

    @property
    def shape(self) -> tuple[int, int]:
        """(actions, fingers) per object."""
        return (N_ACTIONS, len(FINGERS)) if self.mode == "grasp" else (self.pokes, 1)

    def identity(self) -> dict[str, Any]:
        d = {"mode": self.mode, "patch_points": self.patch_points, "min_contact_pixels": self.contact_pixels,
             "seed": self.seed, "max_faces": self.max_faces, "sensor": self.sensor.as_dict()}
        if self.mode == "grasp":
            d.update(hand=self.hand.as_dict(), grasp=self.grasp.as_dict())
        else:
            d.update(pokes=self.pokes, poke_radius=self.poke_radius,
                     pad=[self.hand.pad_width, self.hand.pad_length, self.hand.gel_indent])
        return json.loads(json.dumps(d))  # as stored in the attrs (tuples become lists)


@dataclass(frozen=True)
class ObjectTouches:
    """One object's touches, every array with leading (A, F); frames as in docs/stores.md."""

    status: np.ndarray  # uint8
    sensor_pos: np.ndarray  # (A, F, 3) canonical
    sensor_rot: np.ndarray  # (A, F, 3, 3)
    depth: np.ndarray  # (A, F, S, S) metres, 0 = nothing within max_depth
    points: np.ndarray  # (A, F, K, 3) canonical
    points_count: np.ndarray  # (A, F) int
    extra: dict[str, np.ndarray]


def sim_to_canonical(points: np.ndarray, norm_center, norm_scale: float, sim_center, sim_scale: float) -> np.ndarray:
    """sim → canonical: canonical = sim × (norm_scale / sim_scale) + (sim_center − norm_center) × norm_scale."""
    nc, sc = np.asarray(norm_center, np.float64), np.asarray(sim_center, np.float64)
    return np.asarray(points, np.float64) * (norm_scale / sim_scale) + (sc - nc) * norm_scale


def _resample(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly k of the points: a random subset, or all of them plus random repeats."""
    n = len(points)
    if n == 0:
        return np.zeros((k, 3))
    if n >= k:
        idx = rng.choice(n, size=k, replace=False)
    else:
        idx = np.concatenate([np.arange(n), rng.choice(n, size=k - n, replace=True)])
    return points[np.sort(idx)]


def simulate_object(V_sim: np.ndarray, F: np.ndarray, cfg: TouchConfig, object_id: str,
                    actions: Sequence[int] | None = None) -> ObjectTouches:
    """Simulate every touch of one object (simulator frame in, simulator frame out).

    ``actions`` (grasp mode only): simulate just these actions of the 50-action sphere, in this order
    (the arrays' leading axis is then ``len(actions)``); each gives what the full set gives for that
    action (the patch resampling is seeded by the action's own index)."""
    from ..sensor import DepthRenderer, backproject, contact_mask
    from ..sim import Hand, ObjectWorld, hand_pose, hull_planes, poke_contact, ray_hull
    from ..sphere import action_directions, poke_directions, tangent_frame

    A, Fn = cfg.shape
    acts = list(range(A))
    if actions is not None:
        if cfg.mode != "grasp":
            raise ConfigError("a subset of actions is for grasps; pokes are drawn per object (--pokes)")
        acts = [int(a) for a in actions]
        bad = [a for a in acts if not 0 <= a < A]
        if bad or not acts:
            raise ConfigError(f"grasp actions must be in [0, {A - 1}], got {list(actions)}")
        A = len(acts)
    S, K = cfg.sensor.size, cfg.patch_points
    status = np.full((A, Fn), NO_INTERSECTION, np.uint8)
    pos = np.zeros((A, Fn, 3))
    rot = np.zeros((A, Fn, 3, 3))
    posed = np.zeros((A, Fn), bool)
    extra: dict[str, np.ndarray] = {}
    planes = hull_planes(V_sim)
    with ObjectWorld(V_sim, F) as world:
        if cfg.mode == "grasp":
            hand = Hand(world, cfg.hand, cfg.grasp)
            hp, hr = np.zeros((A, 3)), np.zeros((A, 3, 3))
            joints = np.zeros((A, Fn))
            directions = action_directions()
            for a, p in enumerate(directions[acts]):
                hit = ray_hull(cfg.grasp.ray_distance * p, -p, planes)
                if hit is None:
                    continue  # no intersection: status 0, poses zero
                hp[a], hr[a] = hand_pose(hit[0], hit[1], cfg.grasp.offset)
                hand.place(hp[a], hr[a])
                g = hand.close_fingers()
                pos[a], rot[a], joints[a], posed[a] = g.sensor_pos, g.sensor_rot, g.joint_angles, True
            extra = {"hand_pos": hp, "hand_rot": hr, "joint_angles": joints}
        else:
            rng = np.random.default_rng([cfg.seed, zlib.crc32(object_id.encode())])
            dirs = poke_directions(A, rng)
            rolls = rng.uniform(0.0, 2.0 * np.pi, A)
            lo, hi = V_sim.min(axis=0), V_sim.max(axis=0)
            centre, diag = (lo + hi) / 2.0, float(np.linalg.norm(hi - lo))
            travel = np.zeros(A)
            for a in range(A):
                d = -dirs[a]
                R = tangent_frame(d, rolls[a])
                start = centre + cfg.poke_radius * diag * dirs[a]
                t = poke_contact(world, start, d, R, (cfg.hand.pad_width / 2, cfg.hand.pad_length / 2),
                                 cfg.poke_radius * diag)
                if t is None:
                    continue
                t += cfg.hand.gel_indent  # the pad's collision face is recessed: the gel yields that much
                pos[a, 0], rot[a, 0], posed[a, 0], travel[a] = start + t * d, R, True, t
            extra = {"direction": dirs, "travel": travel}
    renderer = DepthRenderer(V_sim, F, cfg.sensor)
    depth = np.zeros((A, Fn, S, S))
    idx = np.argwhere(posed)
    if len(idx):
        with _KERNEL_LOCK:
            depth[posed] = renderer.render(pos[posed], rot[posed])
    points = np.zeros((A, Fn, K, 3))
    count = np.zeros((A, Fn), np.int32)
    for a, f in idx:
        n = int(contact_mask(depth[a, f], cfg.sensor).sum())
        count[a, f] = n
        status[a, f] = TOUCH if n >= cfg.contact_pixels else NO_TOUCH
        if n:
            rng = np.random.default_rng([cfg.seed, zlib.crc32(object_id.encode()), acts[int(a)], int(f)])
            points[a, f] = _resample(backproject(depth[a, f], pos[a, f], rot[a, f], cfg.sensor), K, rng)
    return ObjectTouches(status, pos, rot, depth, points, count, extra)


def _record(g, i: int):
    from ..datasets.base import MeshRecord

    src = str(g["source"][i])
    rid = str(g["ids"][i])
    if src.startswith("procedural:"):
        return MeshRecord(id=rid, path=None, procedural=src.split(":", 1)[1])
    from ..store import decode_source

    return MeshRecord(id=rid, path=decode_source(src))


def _arrays(cfg: TouchConfig, n: int) -> dict[str, tuple]:
    A, Fn = cfg.shape
    S, K = cfg.sensor.size, cfg.patch_points
    lead, dims = (n, A, Fn), ["object", "action" if cfg.mode == "grasp" else "poke", "finger"]
    specs = {
        "status": (lead, "uint8", dims, {"codes": TOUCH_CODES}),
        "sensor_pos": (lead + (3,), "float32", dims + ["xyz"], {"frame": "canonical", "units": "canonical"}),
        "sensor_rot": (lead + (3, 3), "float32", dims + ["xyz", "axis"],
                       {"frame": "canonical", "columns": "sensor x, y, z axes (z out of the gel)"}),
        "depth": (lead + (S, S), "uint16", dims + ["v", "u"],
                  {"units": "micrometres (sensor camera z)", "fill": "0 = no surface within max_depth"}),
        "points": (lead + (K, 3), "float32", dims + ["point", "xyz"], {"frame": "canonical", "units": "canonical"}),
        "points_count": (lead, "int32", dims, {"meaning": "contact pixels before resampling to K points"}),
    }
    if cfg.mode == "grasp":
        specs.update({
            "hand_pos": ((n, A, 3), "float32", ["object", "action", "xyz"], {"frame": "canonical"}),
            "hand_rot": ((n, A, 3, 3), "float32", ["object", "action", "xyz", "axis"], {"frame": "canonical"}),
            "joint_angles": (lead, "float32", dims, {"units": "rad"}),
        })
    else:
        specs.update({
            "direction": ((n, A, 3), "float32", ["object", "poke", "xyz"],
                          {"meaning": "unit start direction from the bbox centre (the pad moves along -direction)"}),
            "travel": ((n, A), "float32", ["object", "poke"], {"units": "sim metres"}),
        })
    return specs


def _ensure_arrays(g, cfg: TouchConfig, n: int, force: bool) -> None:
    from zarr.codecs import BloscCodec, Crc32cCodec

    base = f"touch/{cfg.mode}"
    if base in g and g[base].attrs.get("source") == "activevt" and not force:
        raise StoreError(f"the {cfg.mode} touches of this store were imported from ActiveVT (import-activevt); "
                         "simulating would overwrite them: use another --store, or --force to replace them")
    for name, (shape, dtype, dims, attrs) in _arrays(cfg, n).items():
        path = f"{base}/{name}"
        if path in g and (tuple(g[path].shape) != shape or str(g[path].dtype) != dtype):
            del g[path]  # only reached under --force (begin_stage refuses another config otherwise)
        if path not in g:
            g.create_array(path, shape=shape, dtype=dtype, chunks=(1,) + shape[1:], fill_value=0, dimension_names=dims,
                           compressors=[BloscCodec(cname="zstd", clevel=5,
                                                   shuffle="bitshuffle" if dtype == "uint16" else "shuffle"), Crc32cCodec()])
        g[path].attrs.update(attrs)
    g[base].attrs.update({"source": "render-touch", "mode": cfg.mode, "sensor": cfg.sensor.as_dict(), "frame": "canonical",
                          "depth_frame": "sensor camera, metres x 1e6 stored as uint16",
                          "sim_to_canonical": "canonical = sim * norm_scale/sim_scale + (sim_center - norm_center) * norm_scale",
                          "tactile_rgb": "derived from depth on read: t2s_data.sensor.tactile_rgb"})


def process_object(store_path: str, index: int, cfg: TouchConfig, threads: int) -> dict[str, Any]:
    """Simulate and write one object (runs on a worker). Returns {index, status, error, seconds}."""
    from ..meshio import load_record

    t0 = time.perf_counter()
    stage = stage_name(cfg.mode)
    g = open_group(store_path, "r+")
    base = f"touch/{cfg.mode}"
    try:
        rec = _record(g, index)
        V, F, sha = load_record(rec, max_faces=cfg.max_faces)
        if sha != str(g["source_sha256"][index]):
            raise MeshError("the mesh changed since its T-SDF was computed (SHA-256 differs); rerun `t2s-data sdf --force`")
        nc, ns = g["norm_center"][index], float(g["norm_scale"][index])
        sc, ss = g["sim_center"][index], float(g["sim_scale"][index])
        V_sim = (V - sc) * ss
        with _KERNEL_LOCK:
            import numba

            numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        res = simulate_object(V_sim, F, cfg, rec.id)

        def canon(x):
            return sim_to_canonical(x, nc, ns, sc, ss)

        valid = res.status > 0
        pos = np.where(valid[..., None], canon(res.sensor_pos), 0.0)
        pts = np.where((res.points_count > 0)[..., None, None], canon(res.points), 0.0)
        for name, value in (("sensor_pos", pos), ("sensor_rot", res.sensor_rot), ("depth", quantise_depth(res.depth)),
                            ("points", pts), ("points_count", res.points_count)):
            g[f"{base}/{name}"][index] = value
        if cfg.mode == "grasp":
            hit = np.abs(res.extra["hand_rot"]).sum(axis=(1, 2)) > 0
            g[f"{base}/hand_pos"][index] = np.where(hit[:, None], canon(res.extra["hand_pos"]), 0.0)
            g[f"{base}/hand_rot"][index] = res.extra["hand_rot"]
            g[f"{base}/joint_angles"][index] = res.extra["joint_angles"]
        else:
            g[f"{base}/direction"][index] = res.extra["direction"]
            g[f"{base}/travel"][index] = res.extra["travel"]
        g[f"{base}/status"][index] = res.status
        g[f"errors/{stage}"][index] = ""
        g[f"status/{stage}"][index] = OK  # last: the object is done only once its data is written
        return {"index": index, "status": OK, "error": "", "seconds": time.perf_counter() - t0,
                "touches": int((res.status == TOUCH).sum())}
    except Exception as exc:  # one object's failure must not stop the others: record it
        return {**record_failure(g, stage, index, exc, t0, log), "touches": 0}


def require_sdf(g, store) -> np.ndarray:
    """The `sdf` stage's status array, or a StoreError naming the stage to run first."""
    if "status/sdf" not in g or "sim_center" not in g:
        raise StoreError(f"store {store} has no T-SDF stage; run `t2s-data sdf --store {store} --dataset ...` first")
    n = int(g.attrs["objects"])
    return g["status/sdf"][:] if n else np.zeros(0, np.uint8)


@holds_store_lock(lambda cfg: stage_name(cfg.mode))
def run(cfg: TouchConfig, execution: ExecConfig = ExecConfig(), progress=None) -> StageResult:
    """Run the stage on every object with an ok T-SDF; objects without one fail with the reason."""
    cfg.validate()
    t0 = time.perf_counter()
    store = as_location(cfg.store)
    execution = check_workers(store, execution)
    g = open_store(store, "r+")
    sdf_status = require_sdf(g, store)
    n = int(g.attrs["objects"])
    stage = stage_name(cfg.mode)
    begin_stage(g, stage, cfg.identity(), execution.force)
    _ensure_arrays(g, cfg, n, execution.force)
    todo = objects_to_do(g, stage, sdf_status)
    # done before: ok already (objects without a T-SDF were just recorded failed; they are no skip)
    done_before = int((g[f"status/{stage}"][:] == OK).sum()) if n else 0
    skipped = done_before
    threads = kernel_threads_for(execution)
    log.info("%s: %d objects, %d to simulate", stage, n, len(todo))
    ok = run_objects(process_object, [(str(store), i, cfg, threads) for i in todo], execution, progress)
    summary = stage_summary(g, stage)
    return StageResult(stage, n, ok, summary["failed"], skipped, time.perf_counter() - t0,
                       summary["failures"], store)


def touch_summary(g, mode: str) -> dict[str, Any]:
    """Rates over the objects done: touches per status, grasps with >= 1 valid touch."""
    base = f"touch/{mode}"
    if f"{base}/status" not in g:
        return {}
    ok = np.flatnonzero(g[f"status/{stage_name(mode)}"][:] == OK)
    if not len(ok):
        return {"objects": 0}
    st = np.stack([g[f"{base}/status"][int(i)] for i in ok])
    return {"objects": int(len(ok)),
            "touch": int((st == TOUCH).sum()), "no_touch": int((st == NO_TOUCH).sum()),
            "no_intersection": int((st == NO_INTERSECTION).sum()),
            "actions_with_touch": float((st == TOUCH).any(axis=2).mean())}
