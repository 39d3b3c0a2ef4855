"""torch Datasets over a t2s store, for notebooks and custom training loops (item layouts in docs/api.md).

Map-style, one object per item, split by the store's `split` array (train / val / test / all):

- ``TSDFDataset``: T-SDFs (wraps ``t2s_train.data.SdfDataset``, the VQ-VAE's reader);
- ``ChartDataset``: cached touch charts (`charts`, `charts_gt`, `charts_points`, poke variants);
- ``LatentDataset``: VQ-VAE latents, optionally with the diffusion's raw conditions (wraps
  ``t2s_train.data.LatentDataset``, the diffusion's reader);
- ``ViewDataset``: initial RGB views.

Streaming: ``TouchDataset`` is an ``IterableDataset`` over (object, action) pairs that reads one
object's chunks at a time (one Zarr chunk per array and object), so a store of any size streams
with the memory of one object. Across DataLoader workers (and torch.distributed ranks) the objects
are dealt out round-robin: every (object, action) is yielded exactly once per pass.

Every item is a dict with ``"index"`` (the object's index in the store) and ``"id"``; arrays are
tensors whose dtype is the stored one (float32, uint8, int32), in the frames of docs/stores.md.
The Zarr group is opened lazily, also in each worker. ``SdfDataset``, ``LatentDataset`` & co. of
``t2s_train.data`` keep their own (training) layouts unchanged.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from t2s_data.splits import split_mask
from t2s_data.store import OK, open_store

from . import data as _data
from .errors import ConfigError, StoreError

__all__ = ["ChartDataset", "LatentDataset", "TSDFDataset", "TouchDataset", "ViewDataset"]


def _ids(g) -> list[str]:
    return [str(x) for x in g["ids"][:]] if int(g["ids"].shape[0]) else []


def _ok_indices(g, split: str, stages: Sequence[str]) -> np.ndarray:
    """Objects of ``split`` whose every stage of ``stages`` is ok (ascending indices)."""
    n = int(g["ids"].shape[0])
    if not n:
        return np.zeros(0, np.int64)
    ok = split_mask(g["split"][:], split)
    for s in stages:
        ok &= np.asarray(g[f"status/{s}"][:]) == OK
    return np.flatnonzero(ok).astype(np.int64)


class TSDFDataset(_data.SdfDataset):
    """Item = {"sdf": (1, R, R, R) float32 canonical units (negative inside, index order x, y, z),
    "index": int, "id": str}; objects of ``split`` with an ok `status/sdf`. ``grid_origin``,
    ``voxel_size``, ``truncation``: the grid (canonical frame)."""

    def __init__(self, store: Path | str, split: str = "all", indices: Sequence[int] | None = None):
        super().__init__(Path(store), split, indices)
        self.ids = _ids(open_store(self.store, "r"))
        a = self.attrs
        self.grid_origin = np.asarray(a.get("grid_origin", [-1.0, -1.0, -1.0]), np.float64)
        self.voxel_size = float(a.get("voxel_size", 2.0 / (self.resolution - 1)))
        self.truncation = float(a["truncation"]) if "truncation" in a else None

    def __getitem__(self, i: int) -> dict[str, Any]:
        sdf, index = super().__getitem__(i)
        return {"sdf": sdf, "index": index, "id": self.ids[index]}


class ChartDataset(_data.StoreDataset):
    """Item = {"charts": (A, F, 25, 4) float32 (x, y, z canonical; status), "status": (A, F) uint8,
    "index", "id"} for ``source`` checkpoint (`charts`), ground-truth (`charts_gt`) or points
    (`charts_points`) of touch ``mode`` grasp or poke; objects of ``split`` with that stage ok."""

    def __init__(self, store: Path | str, split: str = "all", source: str = "checkpoint", mode: str = "grasp"):
        from t2s_data.charts import SOURCES, array_name, stage_name

        if source not in SOURCES:
            raise ConfigError(f"source must be one of {', '.join(SOURCES)}, got {source!r}")
        self.store, self.source, self.mode = Path(store), source, mode
        self.array, stage = array_name(mode, source), stage_name(mode, source)
        g = open_store(self.store, "r")
        if self.array not in g or f"status/{stage}" not in g:
            raise StoreError(f"store {store} has no `{self.array}`; run `t2s-data charts --store {store}` "
                             f"({source}, mode {mode}) first")
        self.indices, self.ids = _ok_indices(g, split, (stage,)), _ids(g)
        self.shape = tuple(g[self.array].shape[1:])
        self._g = None

    def __getitem__(self, i: int) -> dict[str, Any]:
        j = int(self.indices[i])
        ch = np.asarray(self.group()[self.array][j], np.float32)
        return {"charts": torch.from_numpy(ch), "status": torch.from_numpy(np.rint(ch[..., 0, 3]).astype(np.uint8)),
                "index": j, "id": self.ids[j]}


class LatentDataset(_data.LatentDataset):
    """Item = {"latent": (C, r, r, r) float32, "codes": (r, r, r) int32 (when stored), "index", "id"}
    plus each of ``sources`` ("touch": the charts (A, F, 25, 4) float32; "view": (H, W, 3) uint8) —
    the raw conditions the diffusion's tokenizers take; objects of ``split`` with an ok `status/encode`
    (and ok sources)."""

    def __init__(self, store: Path | str, split: str = "all", sources: Sequence[str] = ()):
        super().__init__(Path(store), split, sources)
        g = open_store(self.store, "r")
        self.ids, self.has_codes = _ids(g), "latent_codes" in g

    def __getitem__(self, i: int) -> dict[str, Any]:
        item = super().__getitem__(i)
        j = item["index"]
        if self.has_codes:
            item["codes"] = torch.from_numpy(np.asarray(self.group()["latent_codes"][j], np.int32))
        item["id"] = self.ids[j]
        return item


class ViewDataset(_data.StoreDataset):
    """Item = {"rgb": (H, W, 3) uint8 (rows v, columns u), "index", "id"}; objects of ``split`` with an
    ok view (`status/view`, or `status/import-activevt` for an ActiveVT import)."""

    def __init__(self, store: Path | str, split: str = "all"):
        self.store = Path(store)
        g = open_store(self.store, "r")
        if "view/rgb" not in g:
            raise StoreError(f"store {store} has no views (`view/rgb`); run `t2s-data render-view --store {store}` first")
        stage = "import-activevt" if g["view/rgb"].attrs.get("source") == "activevt" else "view"
        self.indices, self.ids = _ok_indices(g, split, (stage,)), _ids(g)
        self.camera = dict(g["view/rgb"].attrs)
        self._g = None

    def __getitem__(self, i: int) -> dict[str, Any]:
        j = int(self.indices[i])
        return {"rgb": torch.from_numpy(np.asarray(self.group()["view/rgb"][j], np.uint8)), "index": j,
                "id": self.ids[j]}


TOUCH_ARRAYS = ("status", "sensor_pos", "sensor_rot", "points", "points_count")


class TouchDataset(torch.utils.data.IterableDataset):
    """Streams the touches of ``mode`` ("grasp" or "poke") one (object, action) pair at a time.

    Item = {"index", "id", "action": int, "status": (F,) uint8, "sensor_pos": (F, 3) float32 canonical,
    "sensor_rot": (F, 3, 3) float32, "points": (F, K, 3) float32 canonical, "points_count": (F,) int32,
    "depth": (F, S, S) float32 metres (absent for an ActiveVT import), "tactile": (F, S, S, 3) uint8
    (with ``tactile=True``: derived from depth, or the import's stored RGB)}.

    Objects of ``split`` with an ok touch stage; ``actions`` (default all) picks the actions of each;
    ``valid_only`` keeps the pairs where at least one finger touched (status 2). Reading is lazy:
    an object's chunks are read when its first pair is due, then its pairs are yielded. Objects are
    dealt round-robin over DataLoader workers × distributed ranks, so each pair comes exactly once per
    pass. ``shuffle``: the object order and each object's action order are permuted by
    ``seed`` + the epoch (``set_epoch``), the same in every worker."""

    def __init__(self, store: Path | str, mode: str = "grasp", split: str = "all", actions: Sequence[int] | None = None,
                 tactile: bool = False, valid_only: bool = False, shuffle: bool = False, seed: int = 0):
        if mode not in ("grasp", "poke"):
            raise ConfigError(f"mode must be grasp or poke, got {mode!r}")
        self.store, self.mode, self.tactile, self.valid_only = Path(store), mode, tactile, valid_only
        self.shuffle, self.seed, self.epoch = shuffle, int(seed), 0
        g = open_store(self.store, "r")
        from t2s_data.tactile import require_touches

        require_touches(g, self.store, mode)
        grp = g[f"touch/{mode}"]
        stage = "import-activevt" if grp.attrs.get("source") == "activevt" else f"touch-{mode}"
        self.indices, self.ids = _ok_indices(g, split, (stage,)), _ids(g)
        A = int(grp["status"].shape[1])
        self.actions = np.arange(A, dtype=np.int64) if actions is None else np.asarray(list(actions), np.int64)
        if len(self.actions) and not (0 <= self.actions.min() and self.actions.max() < A):
            raise ConfigError(f"actions must be in [0, {A - 1}], got {self.actions.tolist()}")
        self.has_depth = "depth" in grp
        self._g = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        """Pairs per pass (without ``valid_only``; with it, an upper bound)."""
        return len(self.indices) * len(self.actions)

    def group(self):
        if self._g is None:
            self._g = open_store(self.store, "r")
        return self._g

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_g"] = None
        return d

    def _shard(self) -> np.ndarray:
        """This worker's objects: every (ranks × workers)-th one of the (shuffled) order."""
        order = self.indices
        if self.shuffle:
            order = order[np.random.default_rng([self.seed, self.epoch]).permutation(len(order))]
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        rank, world = 0, 1
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        return order[rank * nw + wid::world * nw]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        from t2s_data.sensor import dequantise_depth, tactile_rgb

        grp = self.group()[f"touch/{self.mode}"]
        for j in self._shard():
            j = int(j)
            chunk = {name: np.asarray(grp[name][j]) for name in TOUCH_ARRAYS}  # one chunk per array
            depth = dequantise_depth(np.asarray(grp["depth"][j])) if self.has_depth else None
            rgb = np.asarray(grp["rgb"][j]) if self.tactile and not self.has_depth and "rgb" in grp else None
            acts = self.actions
            if self.shuffle:
                acts = acts[np.random.default_rng([self.seed, self.epoch, zlib.crc32(self.ids[j].encode())])
                            .permutation(len(acts))]
            for a in acts:
                a = int(a)
                st = chunk["status"][a].astype(np.uint8)
                if self.valid_only and not (st == 2).any():
                    continue
                item = {"index": j, "id": self.ids[j], "action": a, "status": torch.from_numpy(st),
                        "sensor_pos": torch.from_numpy(chunk["sensor_pos"][a].astype(np.float32)),
                        "sensor_rot": torch.from_numpy(chunk["sensor_rot"][a].astype(np.float32)),
                        "points": torch.from_numpy(chunk["points"][a].astype(np.float32)),
                        "points_count": torch.from_numpy(chunk["points_count"][a].astype(np.int32))}
                if depth is not None:
                    item["depth"] = torch.from_numpy(depth[a].astype(np.float32))
                if self.tactile:
                    img = tactile_rgb(depth[a]) if depth is not None else rgb[a]
                    item["tactile"] = torch.from_numpy(np.ascontiguousarray(img, np.uint8))
                yield item
