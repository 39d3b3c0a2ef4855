"""Torch access to a t2s store, split by the store's `split` array; every dataset reads one Zarr chunk per item.

``SdfDataset`` (the VQ-VAE's T-SDFs), ``LatentDataset`` (the diffusion's latents + conditions),
``ChartLatentDataset`` (the contrastive encoder's latent + query pairs), ``FusionDataset`` (the
fusion decoder's latent, T-SDF and touches), and the store readers of the grasps' touch points
(``touch_points``: sampled on the predicted charts, or the ground-truth patches as an oracle; ``grid_of``). Groups are opened lazily (also in DataLoader workers).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from t2s_data.splits import SPLITS, require_sdf, split_indices, split_mask  # noqa: F401  (torch-free store readers)
from t2s_data.store import OK, open_store

from . import choices as _choices
from .errors import ConfigError, StoreError
from .models.latent_diffusion import CONDITIONS, TOUCH_MODES, condition_source  # noqa: F401


class LazyStore:
    """The Zarr group of the store at ``self.store``, opened lazily (``group()``), also after pickling
    into a DataLoader worker (the open group is not pickled)."""

    store: Path
    _g: Any = None

    def group(self):
        if self._g is None:
            self._g = open_store(self.store, "r")
        return self._g

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_g"] = None
        return d


class StoreDataset(LazyStore, torch.utils.data.Dataset):
    """A torch Dataset over ``self.indices`` (object indices) of the store at ``self.store``
    (``LazyStore``)."""

    indices: np.ndarray

    def __len__(self) -> int:
        return len(self.indices)


class SdfDataset(StoreDataset):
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

    def __getitem__(self, i: int):
        index = int(self.indices[i])
        sdf = np.asarray(self.group()["sdf"][index], dtype=np.float32)
        return torch.from_numpy(sdf)[None], index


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


class LatentDataset(StoreDataset):
    """Item i = {"latent": (C, r, r, r) float32, <source>: raw condition, "index": int}; lazy Zarr reads.

    ``sources``: condition names of ``t2s_train.models.latent_diffusion.CONDITIONS`` (touch: `charts`
    (A, F, 25, 4), or `charts_poke` (P, 1, 25, 4) with ``touch_mode`` "poke"; view: `view/rgb`
    (H, W, 3) uint8); an object is used when its latent and every source are ok.
    """

    def __init__(self, store: Path, split: str, sources: Sequence[str], touch_mode: str = "grasp"):
        self.store, self.sources, self.touch_mode = Path(store), tuple(sources), touch_mode
        self._conds = {s: condition_source(s, touch_mode) for s in self.sources}
        g = open_store(self.store, "r")
        if "latent" not in g or "status/encode" not in g:
            raise StoreError(f"store {store} has no latents (array `latent`); run `t2s-data encode --store {store} "
                             "--checkpoint RUN` first (RUN = a `t2s-train vqvae` run folder)")
        for s in self.sources:
            self._conds[s].check(g, self.store)
        ok = g["status/encode"][:] == OK
        for s in self.sources:
            m = self._conds[s].ok(g)
            ok = ok if m is None else ok & m
        names = np.asarray([str(x) for x in g["split"][:]])
        ok &= np.isin(names, SPLITS[split]) if split != "all" else True
        self.indices = np.flatnonzero(ok).astype(np.int64)
        self.latent_shape = tuple(g["latent"].shape[1:])
        self.latent_attrs = dict(g["latent"].attrs)
        charts = condition_source("touch", touch_mode).array
        self.info = {"fingers": int(g[charts].shape[2]) if charts in g else 0,
                     "actions": int(g[charts].shape[1]) if charts in g else 0,
                     "resolution": int(g["sdf"].shape[1]) if "sdf" in g else 0}
        self._g = None

    def __getitem__(self, i: int) -> dict[str, Any]:
        index = int(self.indices[i])
        g = self.group()
        item = {"latent": torch.from_numpy(np.asarray(g["latent"][index], np.float32)), "index": index}
        for s in self.sources:
            item[s] = torch.from_numpy(np.ascontiguousarray(self._conds[s].load(g, index)))
        return item


    def latent_std(self, limit: int = 256) -> float:
        g = self.group()
        z = np.stack([np.asarray(g["latent"][int(j)], np.float32) for j in self.indices[:limit]])
        return float(z.std())


QUERY_MODALITIES = ("touch", "view")
"""Query inputs of the contrastive encoder: touch charts (`charts`) or the initial view (`view/rgb`)."""


class ChartLatentDataset(torch.utils.data.Dataset):
    """Item i = {"latent": (C, r, r, r), <modality>: raw query input, "index": int} of one split.

    The query input is "touch" (A, F, 25, 4) charts (``touch_mode`` "poke": `charts_poke`, (P, 1, 25, 4))
    or "view" (H, W, 3) uint8 (`view/rgb`); an object is used when its latent and that input are ok
    (status/encode, status/charts (status/charts-poke) or status/view).
    """

    def __init__(self, store: Path, split: str, modality: str = "touch", touch_mode: str = "grasp"):
        if modality not in QUERY_MODALITIES:
            raise ConfigError(f"modality must be one of {', '.join(QUERY_MODALITIES)}, got {modality!r}")
        self.modality, self.touch_mode = modality, touch_mode
        try:
            self._ds = LatentDataset(store, split, (modality,), touch_mode=touch_mode)
        except StoreError as exc:  # names the missing array's stage (t2s-data encode / charts / render-view)
            raise StoreError(f"t2s-train contrastive --modality {modality}: {exc}") from None
        self.indices, self.latent_shape, self.latent_attrs, self.info = (
            self._ds.indices, self._ds.latent_shape, self._ds.latent_attrs, self._ds.info)

    def __len__(self) -> int:
        return len(self._ds)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self._ds[i]

    def latent_std(self) -> float:
        return self._ds.latent_std()


TOUCH_MODE = "grasp"
"""The default touch mode of the fusion decoder's touches (`charts` / `touch/grasp/...`; its
``touch_mode`` option "poke" reads `charts_poke` / `touch/poke/...`)."""

TOUCH_POINTS = _choices.TOUCH_POINTS
"""Where the touch points of the fusion decoder and of the refinement come from (docs/models.md,
"Touch-shape fusion"):

- ``"charts"`` (the default): points sampled on the charts the TouchCNN predicted from the tactile
  images (the store's `charts`, ``t2s_data.charts.chart_points``) — what a robot has at test time;
- ``"oracle"``: the ground-truth contact patches (`touch/grasp/points`), known only in simulation.
  Any figure made with it is an oracle figure and says so.
"""


def check_touch_points(source: str, option: str = "--touch-points") -> str:
    """``source`` if it is one of ``TOUCH_POINTS``, else ConfigError naming the choices."""
    if source not in TOUCH_POINTS:
        raise ConfigError(f"{option} must be one of {', '.join(TOUCH_POINTS)}, got {source!r}")
    return source


def check_touch_mode(mode: str, option: str = "--touch-mode") -> str:
    """``mode`` if it is one of the touch modes (grasp, poke), else ConfigError naming the choices."""
    if mode not in TOUCH_MODES:
        raise ConfigError(f"{option} must be one of {', '.join(TOUCH_MODES)}, got {mode!r}")
    return mode


def even_picks(n: int, k: int) -> np.ndarray:
    """``k`` indices into range(n) spread evenly from the first to the last (int64, in order)."""
    return np.linspace(0, n - 1, k).round().astype(np.int64)


def touch_points_label(source: str) -> str:
    """How reports name a touch-point source: the oracle is always called one."""
    return {"charts": "points on the predicted charts",
            "oracle": "ORACLE: ground-truth contact patches"}[check_touch_points(source)]


def require_touch_points(g, store: Path, source: str = "charts", touch_mode: str = TOUCH_MODE) -> None:
    """StoreError naming the stage to run unless the store holds what ``source`` reads: `charts`
    (`t2s-data charts`; `charts_poke` for pokes) or the touches' contact points and status
    (`t2s-data render-touch`)."""
    from t2s_data.charts import array_name

    if check_touch_points(source) == "charts":
        arr = array_name(touch_mode, "checkpoint")
        if arr not in g:
            mode = "" if touch_mode == TOUCH_MODE else f" --mode {touch_mode}"
            raise StoreError(f"store {store} has no `{arr}` (the TouchCNN's predicted touch charts, the fusion "
                             f"decoder's touch input); run `t2s-data charts --store {store}{mode} --checkpoint RUN` "
                             "first, or use the ground-truth contacts with --touch-points oracle")
        return
    for a in (f"touch/{touch_mode}/points", f"touch/{touch_mode}/status"):
        if a not in g:
            raise StoreError(f"store {store} has no `{a}` (--touch-points oracle reads the ground-truth contact "
                             f"patches); run `t2s-data render-touch --store {store} --mode {touch_mode}` first, or "
                             "use the predicted charts (--touch-points charts)")


def points_of(touch: np.ndarray, actions: Sequence[int], source: str = "charts", status: np.ndarray | None = None,
              seed: int = 0) -> np.ndarray:
    """Touch points (P, 3) canonical of the valid touches of ``actions`` of one object.

    ``source`` "charts": ``touch`` is the object's charts (A, F, 25, 4) and the points are sampled on
    its status-2 charts (``t2s_data.charts.chart_points``, seeded by ``seed``, action and finger);
    "oracle": ``touch`` is its contact points (A, F, K, 3) and ``status`` (A, F) the touch status.
    """
    from t2s_data.charts import chart_points

    actions = np.asarray(list(actions), np.int64)
    if not len(actions):
        return np.zeros((0, 3), np.float32)
    if check_touch_points(source) == "charts":
        return chart_points(touch, actions, seed=seed)
    pts = np.asarray(touch)[actions]  # (n, F, K, 3)
    st = np.asarray(status)[actions]  # (n, F)
    return pts[st == 2].reshape(-1, 3)


def touch_points(g, index: int, actions: Sequence[int], source: str = "charts", seed: int = 0,
                 touch_mode: str = TOUCH_MODE) -> np.ndarray:
    """Touch points (P, 3) canonical of the valid touches of ``actions`` of object ``index`` (``points_of``);
    ``touch_mode`` "poke": ``actions`` are pokes (`charts_poke`, `touch/poke/…`)."""
    from t2s_data.charts import array_name

    if not len(list(actions)):
        return np.zeros((0, 3), np.float32)
    if check_touch_points(source) == "charts":
        return points_of(np.asarray(g[array_name(touch_mode, "checkpoint")][index]), actions, source, seed=seed)
    return points_of(np.asarray(g[f"touch/{touch_mode}/points"][index]), actions, source,
                     np.asarray(g[f"touch/{touch_mode}/status"][index]))


def grid_of(g) -> tuple[np.ndarray, float, int]:
    """(grid origin (3,) float64, voxel size, resolution R) of the store's `sdf` T-SDF grid."""
    a, R = g["sdf"].attrs, int(g["sdf"].shape[1])
    return np.asarray(a.get("grid_origin", [-1.0, -1.0, -1.0]), np.float64), float(a.get("voxel_size", 2 / (R - 1))), R


class FusionDataset(StoreDataset):
    """Item i = {"latent", "sdf" (R³), "touch", "status" (A, F), "index"} of one split.

    ``touch_points`` (``TOUCH_POINTS``): "charts" — "touch" is the object's predicted charts
    (A, F, 25, 4) from `charts` (objects with an ok `status/charts`), "status" their status channel;
    "oracle" — "touch" is its ground-truth contact points (A, F, K, 3), "status" `touch/grasp/status`.
    ``touch_mode`` "poke": the pokes' (`charts_poke`, (P, 1, 25, 4); `touch/poke/…`) instead.
    ``points_of(item["touch"], actions, source, item["status"])`` gives the points either way.
    """

    def __init__(self, store: Path, split: str, touch_points: str = "charts", touch_mode: str = TOUCH_MODE):
        from t2s_data.charts import array_name, stage_name

        self.store, self.source, self.touch_mode = Path(store), check_touch_points(touch_points), touch_mode
        self.charts_array = array_name(touch_mode, "checkpoint")
        g = open_store(self.store, "r")
        if "latent" not in g or "status/encode" not in g:
            raise StoreError(f"store {store} has no latents (array `latent`); run `t2s-data encode --store {store} "
                             "--checkpoint RUN` first")
        require_touch_points(g, self.store, self.source, touch_mode)
        ok = (g["status/encode"][:] == OK) & (g["status/sdf"][:] == OK)
        stage = stage_name(touch_mode, "checkpoint") if self.source == "charts" else f"touch-{touch_mode}"
        if f"status/{stage}" in g:
            ok &= g[f"status/{stage}"][:] == OK
        names = np.asarray([str(x) for x in g["split"][:]])
        ok &= np.isin(names, SPLITS[split]) if split != "all" else True
        self.indices = np.flatnonzero(ok).astype(np.int64)
        self.latent_shape, self.latent_attrs = tuple(g["latent"].shape[1:]), dict(g["latent"].attrs)
        self.origin, self.voxel, self.resolution = grid_of(g)
        self.actions = int((g[self.charts_array] if self.source == "charts"
                            else g[f"touch/{touch_mode}/status"]).shape[1])
        self._g = None

    def spread(self, n: int) -> "FusionDataset":
        """A copy holding ``n`` of the objects, spread evenly over this one's (in order; all if n ≥ len)."""
        out = copy.copy(self)
        if 0 < n < len(self.indices):
            out.indices = self.indices[even_picks(len(self.indices), n)]
        out._g = None
        return out

    def __getitem__(self, i: int) -> dict[str, Any]:
        j, g = int(self.indices[i]), self.group()
        if self.source == "charts":
            touch = np.asarray(g[self.charts_array][j], np.float32)
            status = np.rint(touch[..., 0, 3]).astype(np.uint8)
        else:
            touch = np.asarray(g[f"touch/{self.touch_mode}/points"][j], np.float32)
            status = np.asarray(g[f"touch/{self.touch_mode}/status"][j], np.uint8)
        return {"latent": torch.from_numpy(np.asarray(g["latent"][j], np.float32)),
                "sdf": torch.from_numpy(np.asarray(g["sdf"][j], np.float32)),
                "touch": torch.from_numpy(touch), "status": torch.from_numpy(status), "index": j}
