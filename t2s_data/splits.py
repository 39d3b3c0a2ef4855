"""Reading a store by split, without torch: split groups, the objects of a split, the T-SDF array.

The store's `split` array holds each object's split name as its data set gives it (demo, folder and
ShapeNet: train / val / test; ActiveVT: recon_train, valid, …); ``SPLITS`` groups them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import StoreError
from .status_codes import OK
from .store import open_store

SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("train", "recon_train"),
    "val": ("val", "valid"),
    "test": ("test",),
}
"""Split groups: our names on the left, the store's names (demo/folder/shapenet and ActiveVT) on the right."""


def split_mask(names, split: str) -> np.ndarray:
    """Objects of ``split`` (a name of SPLITS, "all", or a comma list of them) among the store's split names."""
    names = np.asarray([str(x) for x in names])
    parts = [p.strip() for p in str(split).split(",") if p.strip()]
    bad = [p for p in parts if p not in SPLITS and p != "all"]
    if bad or not parts:
        raise StoreError(f"unknown split {split!r}; available: {', '.join([*SPLITS, 'all'])} (comma-separated)")
    if "all" in parts:
        return np.ones(len(names), bool)
    return np.isin(names, [n for p in parts for n in SPLITS[p]])


def require_sdf(g, store: Path):
    """The store's `sdf` array, or StoreError saying which stage to run."""
    if "sdf" not in g or "status/sdf" not in g:
        raise StoreError(f"store {store} has no T-SDFs (array `sdf`); run `t2s-data sdf --store {store} ...` first")
    return g["sdf"]


def split_indices(store: Path, split: str) -> np.ndarray:
    """Indices (int64, ascending) of the objects of ``split`` whose `status/sdf` is ok."""
    if split not in SPLITS and split != "all":
        raise StoreError(f"unknown split {split!r}; available: {', '.join([*SPLITS, 'all'])}")
    g = open_store(Path(store), "r")
    require_sdf(g, store)
    n = int(g.attrs["objects"])
    if not n:
        return np.zeros(0, np.int64)
    ok = g["status/sdf"][:] == OK
    if split != "all":
        names = np.asarray([str(s) for s in g["split"][:]])
        ok &= np.isin(names, SPLITS[split])
    return np.flatnonzero(ok).astype(np.int64)
