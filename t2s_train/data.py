"""Torch access to a t2s store: T-SDFs one Zarr chunk per item, split by the store's `split` array."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch

from t2s_data.store import OK, open_store

from .errors import StoreError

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


class SdfDataset(torch.utils.data.Dataset):
    """Item i = (T-SDF (1, R, R, R) float32 tensor, object index); reads one chunk per item.

    Nothing is loaded up front: the Zarr group is opened lazily (also in DataLoader workers).
    """

    def __init__(self, store: Path, split: str = "train", indices: Sequence[int] | None = None):
        self.store = Path(store)
        self.indices = np.asarray(split_indices(self.store, split) if indices is None else indices, np.int64)
        g = open_store(self.store, "r")
        arr = require_sdf(g, self.store)
        self.resolution = int(arr.shape[1])
        self.attrs = dict(arr.attrs)
        self._g = None

    def __len__(self) -> int:
        return len(self.indices)

    def _group(self):
        if self._g is None:
            self._g = open_store(self.store, "r")
        return self._g

    def __getitem__(self, i: int):
        index = int(self.indices[i])
        sdf = np.asarray(self._group()["sdf"][index], dtype=np.float32)
        return torch.from_numpy(sdf)[None], index

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_g"] = None
        return d


class StepBatchSampler(torch.utils.data.Sampler):
    """Batches for global steps ``start_step, start_step + 1, …, steps - 1``.

    Epoch e is a permutation drawn from ``torch.Generator().manual_seed(seed + e)``, so the batch
    of a step depends only on (seed, step): a resumed run sees the same batches as an
    uninterrupted one. The last partial batch of an epoch is dropped when the set allows a full one.
    """

    def __init__(self, n: int, batch_size: int, seed: int, steps: int, start_step: int = 0):
        if n < 1:
            raise StoreError("no training objects: the store has no ok T-SDF in the train split")
        self.n, self.bs, self.seed, self.steps, self.start = n, min(batch_size, n), seed, steps, start_step
        self.per_epoch = max(1, n // self.bs)

    def _perm(self, epoch: int) -> torch.Tensor:
        return torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed + epoch))

    def __iter__(self) -> Iterator[list[int]]:
        epoch, perm = None, None
        for step in range(self.start, self.steps):
            e, k = divmod(step, self.per_epoch)
            if e != epoch:
                epoch, perm = e, self._perm(e)
            yield perm[k * self.bs:(k + 1) * self.bs].tolist()

    def __len__(self) -> int:
        return max(0, self.steps - self.start)
