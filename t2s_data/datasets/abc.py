"""Reader for the ActiveVT ABC data set: object_info/<id>.obj (or raw initial_objects/) plus its split."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DatasetError
from .base import DatasetConfig, MeshRecord, apply_limit, read_split_json, require_root, split_map

log = logging.getLogger(__name__)

#: the split names of ActiveVT's ``objects/data_split.npy`` (kept as they are in MeshRecord.split)
ACTIVEVT_SPLITS = ("recon_train", "auto_train", "RL_train", "valid", "test")

_HOLDS = "object_info/ (ActiveVT's processed ABC objects) or initial_objects/"


def load_split_npy(path: Path, error: type[Exception] = ConfigError) -> dict[str, str]:
    """Read an ActiveVT ``data_split.npy`` and return ``{object_id: split_name}``.

    The file is a pickled dict saved with ``np.save`` (ActiveVT's
    ``pterotactyl/utility/data_making.py:make_data_split``), loaded as
    ``np.load(path, allow_pickle=True).item()``: keys ``recon_train``, ``auto_train``,
    ``RL_train``, ``valid``, ``test``, each a list of object ids (mesh file stems). It is read
    with a restricted unpickler (``t2s_data.safeload``): plain containers only, no code runs.
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"split file {path} does not exist; pass ActiveVT's objects/data_split.npy or a JSON file")
    from ..safeload import UnsafePickleError, load_npy

    try:
        arr = load_npy(path)
    except UnsafePickleError as exc:
        raise error(f"split file {path} was not loaded: its pickle could run code ({exc}); "
                    "expected a pickled dict {split_name: [ids]} as ActiveVT saves it") from None
    except Exception as exc:  # numpy raises ValueError, OSError, UnpicklingError, EOFError ...
        raise error(
            f"split file {path} is not a readable .npy ({type(exc).__name__}: {exc}); "
            "expected a pickled dict {split_name: [ids]} as ActiveVT saves it"
        ) from exc
    data = arr
    if isinstance(arr, np.ndarray):
        if arr.shape != () or arr.dtype != object:
            raise error(
                f"split file {path} holds a {arr.dtype} array of shape {arr.shape}, not a pickled dict "
                "{split_name: [ids]} (save one with np.save(path, {'test': [...], ...}))"
            )
        data = arr.item()
    if not isinstance(data, dict):
        raise error(f"split file {path} holds a {type(data).__name__}, expected a dict {{split_name: [ids]}}")
    return split_map(data, str(path), error)


def _load_split_file(path: Path) -> dict[str, str]:
    """``config.split_file``: ActiveVT .npy or JSON ``{split_name: [ids]}`` (by suffix, else by content)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"split file {path} does not exist; pass a data_split.npy or a JSON file {{split: [ids]}}")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return load_split_npy(path, ConfigError)
    if suffix == ".json":
        return read_split_json(path, ConfigError)
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic == b"\x93NUMPY":
        return load_split_npy(path, ConfigError)
    return read_split_json(path, ConfigError)


class ABCReader:
    """ActiveVT's ABC objects.

    Layout: ``<root>/object_info/<id>.obj`` (processed, already in ActiveVT's sim frame) or,
    when ``object_info/`` is absent, raw ``<root>/initial_objects/<id>.obj``. Split from
    ``<root>/objects/data_split.npy`` unless ``config.split_file`` overrides it; objects in
    no split get ``split=""``. ``category`` is always ``""``.
    """

    name = "abc"

    def list(self, config: DatasetConfig) -> list[MeshRecord]:
        """Return records sorted by id (first ``config.limit``)."""
        if config.categories:
            raise ConfigError(
                "the abc data set has no categories; drop --categories "
                f"(got {', '.join(config.categories)})"
            )
        root = require_root(config, _HOLDS)
        mesh_dir = root / "object_info"
        layout = "object_info"
        if not mesh_dir.is_dir():
            raw = root / "initial_objects"
            if raw.is_dir() and any(_obj_files(raw)):
                mesh_dir, layout = raw, "initial_objects"
            else:
                raise DatasetError(
                    f"--root {root} has no object_info/ folder (nor initial_objects/*.obj); "
                    f"pass the folder that holds {_HOLDS}"
                )
        meshes = {p.stem: p for p in _obj_files(mesh_dir)}
        if not meshes:
            raise DatasetError(
                f"{mesh_dir} holds no .obj meshes; pass the ActiveVT data folder whose "
                f"{layout}/ holds <id>.obj files"
            )

        if config.split_file is not None:
            splits = _load_split_file(Path(config.split_file))
            source = str(config.split_file)
        elif (root / "objects" / "data_split.npy").is_file():
            source = str(root / "objects" / "data_split.npy")
            splits = load_split_npy(root / "objects" / "data_split.npy", DatasetError)
        else:
            splits, source = {}, ""
            log.info("abc: no objects/data_split.npy under %s and no --split-file; all splits are ''", root)

        if splits:
            missing = sorted(set(splits) - set(meshes))
            if missing:
                log.warning(
                    "abc: %d of %d ids listed in %s have no mesh in %s and are ignored (first: %s)",
                    len(missing), len(splits), source, mesh_dir, ", ".join(missing[:5]),
                )
            unlisted = len(set(meshes) - set(splits))
            if unlisted:
                log.info("abc: %d meshes are in no split of %s (split '')", unlisted, source)

        points_dir = root / "point_cloud_info"
        points = {p.stem for p in points_dir.glob("*.npy")} if points_dir.is_dir() else set()
        records = []
        for oid in sorted(meshes):
            extra = {"layout": layout}
            if oid in points:
                extra["points"] = points_dir / f"{oid}.npy"
            records.append(MeshRecord(id=oid, path=meshes[oid], split=splits.get(oid, ""), extra=extra))
        log.debug("abc: %d objects under %s", len(records), mesh_dir)
        return apply_limit(records, config.limit)


def _obj_files(folder: Path):
    """The ``*.obj`` files (any case of the suffix) directly in ``folder``."""
    return (p for p in folder.iterdir() if p.suffix.lower() == ".obj" and p.is_file())
