"""`t2s-data show`: read one object from a store and render its PNG preview."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .errors import StoreError
from .store import OK, find_object, is_reconstruction, open_store, reconstruction_status

log = logging.getLogger(__name__)


def show_object(store: Path, object_id: str | None, out: Path) -> Path:
    from .preview import render_sdf_preview

    g = open_store(store, "r")
    if is_reconstruction(g):
        return _show_reconstruction(g, store, object_id, out)
    if "status/sdf" not in g:
        raise StoreError(f"store {store} has no T-SDFs yet; run `t2s-data sdf --store {store} ...` first")
    status = g["status/sdf"][:]
    if object_id is None:
        done = np.flatnonzero(status == OK)
        if not len(done):
            raise StoreError(f"no object of {store} has a T-SDF yet (see `t2s-data info {store}`)")
        index = int(done[0])
    else:
        index = find_object(g, object_id)
    oid = str(g["ids"][index])
    if status[index] != OK:
        err = str(g["errors/sdf"][index])
        raise StoreError(f"object {oid!r} has no T-SDF (status {int(status[index])}{': ' + err if err else ''})")
    from .integrity import read_object

    arr = g["sdf"]
    sdf = np.asarray(read_object(g, "sdf", index), dtype=np.float32)
    mesh = _normalised_input(g, index)
    return render_sdf_preview(sdf, np.asarray(arr.attrs["grid_origin"]), float(arr.attrs["voxel_size"]),
                              float(arr.attrs["truncation"]), Path(out), title=oid, mesh=mesh)


def _show_reconstruction(g, store, object_id: str | None, out: Path) -> Path:
    """Preview of a reconstruction store's object: its T-SDF (canonical frame) and, in the fourth panel, the
    ground truth's marching-cubes mesh when the store's `gt_store` still opens and holds the object."""
    from .integrity import read_object
    from .preview import render_sdf_preview

    status, errors = reconstruction_status(g)
    if object_id is None:
        done = np.flatnonzero(status == OK)
        if not len(done):
            raise StoreError(f"no object of the reconstruction store {store} was reconstructed (see `t2s-data info "
                             f"{store}`)")
        index = int(done[0])
    else:
        index = find_object(g, object_id)
    oid = str(g["ids"][index])
    sdf = np.asarray(read_object(g, "sdf", index), dtype=np.float32)
    origin, voxel = grid_of(g["sdf"])
    title = f"{oid}: {g.attrs.get('method', 'reconstruction')}"
    if status[index] != OK:
        title += f" (status {int(status[index])}{': ' + errors[index] if errors[index] else ''})"
    return render_sdf_preview(sdf, origin, voxel, float(g["sdf"].attrs.get("truncation", 0.2)), Path(out),
                              title=title + " (4th panel: ground truth)", mesh=_ground_truth_mesh(g, oid))


def grid_of(arr) -> tuple[np.ndarray, float]:
    """(grid_origin, voxel_size) of a T-SDF array, with the reconstruction store's defaults."""
    r = int(arr.shape[1])
    return (np.asarray(arr.attrs.get("grid_origin", [-1.0, -1.0, -1.0]), np.float64),
            float(arr.attrs.get("voxel_size", 2.0 / (r - 1))))


def _ground_truth_mesh(g, oid: str):
    """The marching-cubes mesh of ``oid`` in the reconstruction store's `gt_store` (None when unavailable)."""
    from .preview import marching_cubes_mesh

    gt_path = g.attrs.get("gt_store")
    if not gt_path:
        return None
    try:
        gt = open_store(gt_path, "r")
        i = find_object(gt, oid)
        if "status/sdf" in gt and gt["status/sdf"][i] != OK:
            return None
        return marching_cubes_mesh(np.asarray(gt["sdf"][i], np.float32), *grid_of(gt["sdf"]))
    except (StoreError, ValueError, KeyError) as exc:
        log.warning("ground truth not shown: %s", exc)
        return None


def _normalised_input(g, index: int):
    """The input mesh in the canonical frame, if its source is still readable (else None)."""
    from .datasets.base import MeshRecord
    from .errors import MeshError
    from .meshio import load_record
    from .store import decode_source

    source = str(g["source"][index])
    rec = (MeshRecord(id="", path=None, procedural=source.split(":", 1)[1]) if source.startswith("procedural:")
           else MeshRecord(id="", path=decode_source(source)))
    try:
        v, f, _ = load_record(rec)
    except MeshError as exc:
        log.warning("input mesh not shown: %s", exc)
        return None
    v = (v - np.asarray(g["norm_center"][index])) * float(g["norm_scale"][index])
    return v, f


def show_touch(store: Path, object_id: str | None, out: Path, mode: str | None = None) -> Path:
    """Contact sheet of an object's tactile images and its patches drawn on the object."""
    from .sensor import SensorConfig, dequantise_depth, tactile_rgb
    from .stages.touch import MODES, TOUCH, stage_name
    from .touch_preview import render_touch_preview

    if mode is not None and mode not in MODES:
        from .errors import ConfigError

        raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    g = open_store(store, "r")
    if is_reconstruction(g):
        raise StoreError(f"{store} is a reconstruction store: it holds T-SDFs only; show its touches from its "
                         f"ground-truth store ({g.attrs.get('gt_store', 'see `t2s-data info`')})")
    modes = [m for m in MODES if f"touch/{m}/status" in g]
    if mode is None:
        if not modes:
            raise StoreError(f"store {store} has no touches; run `t2s-data render-touch --store {store}` first")
        mode = modes[0]
    elif mode not in modes:
        raise StoreError(f"store {store} has no {mode} touches (has: {', '.join(modes) or 'none'}); "
                         f"run `t2s-data render-touch --store {store} --mode {mode}` first")
    st = g[f"status/{stage_name(mode)}"][:]
    if object_id is None:
        done = np.flatnonzero(st == OK)
        if not len(done):
            raise StoreError(f"no object of {store} has {mode} touches yet (see `t2s-data info {store}`)")
        index = int(done[0])
    else:
        index = find_object(g, object_id)
    oid = str(g["ids"][index])
    if st[index] != OK:
        err = str(g[f"errors/{stage_name(mode)}"][index])
        raise StoreError(f"object {oid!r} has no {mode} touches{': ' + err if err else ''}")
    from .integrity import read_object

    base = f"touch/{mode}"
    for name in ("status", "points", "points_count", "sensor_pos", "sensor_rot", "rgb" if f"{base}/rgb" in g else "depth"):
        read_object(g, f"{base}/{name}", index)  # a clear error for a missing or damaged chunk
    status = g[f"{base}/status"][index]
    valid = np.argwhere(status == TOUCH)
    sensor = SensorConfig(**{k: v for k, v in g[base].attrs["sensor"].items()
                             if k in ("size", "fov_deg", "near", "max_depth", "camera_offset")})
    if f"{base}/rgb" in g:  # imported stores ship tactile RGB instead of depth
        rgb_all = g[f"{base}/rgb"][index]
        rgb = np.stack([rgb_all[a, f] for a, f in valid]) if len(valid) else np.zeros((0, sensor.size, sensor.size, 3), np.uint8)
    else:
        depth = g[f"{base}/depth"][index]
        rgb = tactile_rgb(dequantise_depth(np.stack([depth[a, f] for a, f in valid])), sensor) if len(valid) else \
            np.zeros((0, sensor.size, sensor.size, 3), np.uint8)
    pts, cnt = g[f"{base}/points"][index], g[f"{base}/points_count"][index]
    pos, rot = g[f"{base}/sensor_pos"][index], g[f"{base}/sensor_rot"][index]
    patches = [pts[a, f][: max(0, min(int(cnt[a, f]), pts.shape[2]))] for a, f in valid]
    word = "action" if mode == "grasp" else "poke"
    labels = [f"{word} {a}" + (f", finger {f}" if mode == "grasp" else "") for a, f in valid]
    mesh = None
    if "sdf" in g and g["status/sdf"][index] == OK:
        from .preview import marching_cubes_mesh

        try:
            arr = g["sdf"]
            mesh = marching_cubes_mesh(np.asarray(read_object(g, "sdf", index), np.float32), arr.attrs["grid_origin"],
                                       float(arr.attrs["voxel_size"]))
        except ValueError as exc:
            log.warning("object surface not shown: %s", exc)
    return render_touch_preview(rgb, labels, patches, np.stack([pos[a, f] for a, f in valid]) if len(valid) else
                                np.zeros((0, 3)), np.stack([rot[a, f][:, 2] for a, f in valid]) if len(valid) else
                                np.zeros((0, 3)), out, title=f"{oid} ({mode})", mesh=mesh)


def charts_figure(store: Path, object_id: str | None, out: Path, array: str = "charts") -> Path:
    """PNG of an object's cached charts (status-2 touches) over its GT patch points and its surface (the
    translucent marching-cubes mesh of its T-SDF), canonical frame, equal axes (`t2s-data show --charts`;
    the charts come from `t2s-data charts`)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 7), dpi=100)
    FigureCanvasAgg(fig)
    charts_axes(fig, store, object_id, array)
    fig.savefig(out, format="png")
    return Path(out)


def charts_axes(fig, store: Path, object_id: str | None, array: str = "charts"):
    """Draw the charts view of ``charts_figure`` on a new 3D axes of ``fig``; returns the axes."""
    from .charts import faces
    from .integrity import read_object
    from .preview import marching_cubes_mesh, render_mesh

    g = open_store(store, "r")
    if array not in g and is_reconstruction(g):
        raise StoreError(f"{store} is a reconstruction store: it holds T-SDFs only; show the charts of its "
                         f"ground-truth store ({g.attrs.get('gt_store', 'see `t2s-data info`')})")
    if array not in g:
        raise StoreError(f"store {store} has no `{array}`; run `t2s-data charts --store {store} ...` first")
    i = find_object(g, object_id) if object_id is not None else 0
    ch = np.asarray(g[array][i])
    valid = ch[..., 0, 3] == 2
    ax = fig.add_subplot(projection="3d")
    mesh = None
    if "sdf" in g and "status/sdf" in g and g["status/sdf"][i] == OK:
        try:
            mesh = marching_cubes_mesh(np.asarray(read_object(g, "sdf", i), np.float32), *grid_of(g["sdf"]))
        except ValueError as exc:
            log.warning("object surface not shown: %s", exc)
    # render_mesh sets the canonical cube [-1, 1]^3 with equal axes; the surface is drawn first, translucent
    coll = render_mesh(ax, *(mesh if mesh is not None else (np.zeros((0, 3)), np.zeros((0, 3), np.int64))),
                       color=(0.8, 0.8, 0.8))
    if coll is not None:
        coll.set_alpha(0.15)
        coll.set_linewidth(0)
        coll.set_zorder(0)
    ax.computed_zorder = False  # charts and points over the surface (mplot3d sorts whole collections, not faces)
    mode = g[array].attrs.get("mode", "grasp")
    if f"touch/{mode}/points" in g:
        p = np.asarray(g[f"touch/{mode}/points"][i])[np.asarray(g[f"touch/{mode}/status"][i]) == 2].reshape(-1, 3)
        ax.scatter(*p[::4].T, s=0.3, c="k", alpha=0.3, zorder=1)
    F = faces()
    for v in ch[valid][..., :3]:
        ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=F, color=(0.95, 0.6, 0.3), alpha=0.7, linewidth=0,
                        zorder=2)
    ax.set_title(f"{g['ids'][i]}: {int(valid.sum())} charts ({array}, {g[array].attrs.get('source')}), "
                 "canonical frame", fontsize=9)
    lo = min(-1.0, float(ch[valid][..., :3].min()) if valid.any() else -1.0)
    hi = max(1.0, float(ch[valid][..., :3].max()) if valid.any() else 1.0)
    for setter in (ax.set_xlim, ax.set_ylim, ax.set_zlim):  # equal axes even if a chart leaves the grid
        setter(lo, hi)
    ax.set_box_aspect((1, 1, 1))
    return ax
