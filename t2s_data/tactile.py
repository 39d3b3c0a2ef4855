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


def tactile_images(g, mode: str, i: int, mask: np.ndarray | None = None) -> np.ndarray:
    """Tactile RGB (n, 3, S, S) uint8 of object i's touches (those of ``mask`` (A, F), else all).

    Derived from the stored depth (``t2s_data.sensor.tactile_rgb``), or the stored `rgb` of imported
    ActiveVT grasps.
    """
    from .sensor import dequantise_depth, tactile_rgb

    grp = g[f"touch/{mode}"]
    if "depth" in grp:
        d = np.asarray(grp["depth"][i])
        d = d[mask] if mask is not None else d.reshape(-1, *d.shape[-2:])
        rgb = tactile_rgb(dequantise_depth(d)) if len(d) else np.zeros((0, *d.shape[-2:], 3), np.uint8)
    elif "rgb" in grp:
        r = np.asarray(grp["rgb"][i])
        rgb = r[mask] if mask is not None else r.reshape(-1, *r.shape[-3:])
    else:
        raise StoreError(f"`touch/{mode}` has neither `depth` nor `rgb`: re-run `t2s-data render-touch`")
    return np.ascontiguousarray(np.moveaxis(rgb, -1, 1))
