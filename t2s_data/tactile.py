"""Reading a store's touches without torch: tactile images of an object's touches, its sensor scale."""

from __future__ import annotations

import numpy as np

from .errors import StoreError


def require_touches(g, store, mode: str) -> None:
    """StoreError naming `t2s-data render-touch` when the store has no touches of ``mode``."""
    if f"touch/{mode}/status" not in g or f"touch/{mode}/sensor_pos" not in g:
        raise StoreError(f"store {store} has no `touch/{mode}` arrays; run "
                         f"`t2s-data render-touch --store {store} --mode {mode}` first")


def object_scale(g, i: int) -> float:
    """Canonical units per sim metre of object i: norm_scale / sim_scale."""
    return float(g["norm_scale"][i]) / float(g["sim_scale"][i])


def stored_touches(g, mode: str, i: int, mask: np.ndarray | None = None) -> tuple[str, np.ndarray]:
    """What object i's touches (those of ``mask`` (A, F), else all) store: ("depth", (n, S, S) uint16
    micrometres) or, for an imported ActiveVT grasp, ("rgb", (n, S, S, 3) uint8). ``render_touches`` turns
    any rows of it into tactile images, so a reader can hold the small stored form and render on demand."""
    grp = g[f"touch/{mode}"]
    if "depth" in grp:
        d = np.asarray(grp["depth"][i])
        return "depth", (d[mask] if mask is not None else d.reshape(-1, *d.shape[-2:]))
    if "rgb" in grp:
        r = np.asarray(grp["rgb"][i])
        return "rgb", (r[mask] if mask is not None else r.reshape(-1, *r.shape[-3:]))
    raise StoreError(f"`touch/{mode}` has neither `depth` nor `rgb`: re-run `t2s-data render-touch`")


def render_touches(kind: str, raw: np.ndarray) -> np.ndarray:
    """Tactile RGB (n, 3, S, S) uint8 of rows of ``stored_touches``' array. Each image depends on its own
    depth only, so rendering a subset gives the same images as rendering all and picking."""
    from .sensor import dequantise_depth, tactile_rgb

    if kind == "depth":
        rgb = tactile_rgb(dequantise_depth(raw)) if len(raw) else np.zeros((0, *raw.shape[-2:], 3), np.uint8)
    else:
        rgb = raw
    return np.ascontiguousarray(np.moveaxis(rgb, -1, 1))


def tactile_images(g, mode: str, i: int, mask: np.ndarray | None = None) -> np.ndarray:
    """Tactile RGB (n, 3, S, S) uint8 of object i's touches (those of ``mask`` (A, F), else all).

    Derived from the stored depth (``t2s_data.sensor.tactile_rgb``), or the stored `rgb` of imported
    ActiveVT grasps.
    """
    return render_touches(*stored_touches(g, mode, i, mask))
