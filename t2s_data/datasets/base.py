"""Data set reader interface: a reader lists mesh records; loading is shared."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class DatasetConfig:
    """What a reader is asked for (built by the CLI, passed down; never mutated)."""

    root: Path | None = None
    categories: tuple[str, ...] = ()
    split_file: Path | None = None
    limit: int | None = None


@dataclass(frozen=True)
class MeshRecord:
    """One object of a data set.

    id : unique, deterministic, may contain '/'
    path : the mesh file, or None for a procedural shape (see ``procedural``)
    split : one of the data set's split names ('' when the data set has none)
    category : class name ('' when none)
    procedural : name of a built-in procedural shape (demo only), else ''
    """

    id: str
    path: Path | None
    split: str = ""
    category: str = ""
    procedural: str = ""
    extra: dict = field(default_factory=dict, compare=False, hash=False)


class DatasetReader(Protocol):
    """A reader turns a root folder into an ordered, deterministic list of records."""

    name: str

    def list(self, config: DatasetConfig) -> list[MeshRecord]:
        """Return records sorted deterministically. Raise DatasetError on a bad root."""
        ...


def deterministic_split(object_id: str, fractions=(0.8, 0.1, 0.1)) -> str:
    """Split by a hash of the id: stable across runs, machines and data set order."""
    h = int.from_bytes(hashlib.sha256(object_id.encode()).digest()[:8], "little") / 2**64
    acc = 0.0
    for name, frac in zip(SPLITS, fractions):
        acc += frac
        if h < acc:
            return name
    return SPLITS[-1]


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def array_sha256(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


# --- shared helpers for the readers (root checks, limit, split files) -----------------


def require_root(config: DatasetConfig, holds: str) -> Path:
    """Return ``config.root`` as a Path, or raise DatasetError naming the fix.

    ``holds`` says what the right folder holds, e.g. ``"object_info/"``.
    """
    from ..errors import DatasetError

    if config.root is None:
        raise DatasetError(f"no --root given; pass the folder that holds {holds}")
    root = Path(config.root).expanduser()
    if not root.exists():
        raise DatasetError(f"--root {root} does not exist; pass the folder that holds {holds}")
    if not root.is_dir():
        raise DatasetError(f"--root {root} is not a folder; pass the folder that holds {holds}")
    return root


def apply_limit(records: list[MeshRecord], limit: int | None) -> list[MeshRecord]:
    """First ``limit`` records (all when None). Raises ConfigError for a negative limit."""
    from ..errors import ConfigError

    if limit is None:
        return records
    if isinstance(limit, bool) or not isinstance(limit, (int, np.integer)) or limit < 0:
        raise ConfigError(f"--limit must be a non-negative integer, got {limit!r}")
    return records[: int(limit)]


def split_map(splits: dict, source: str, error: type[Exception] | None = None) -> dict[str, str]:
    """Invert ``{split_name: [ids]}`` into ``{id: split_name}``.

    Ids may be str or int (stored as str); the lists may be any iterable (list, tuple, set,
    numpy array). An id listed under two different splits raises ``error`` (ConfigError by
    default) naming ``source``.
    """
    from ..errors import ConfigError

    error = error or ConfigError
    if not isinstance(splits, dict) or not splits:
        raise error(f"split file {source} must hold a non-empty mapping {{split_name: [ids]}}")
    out: dict[str, str] = {}
    for name, ids in splits.items():
        if not isinstance(name, str) or not name:
            raise error(f"split file {source}: split names must be non-empty strings, got {name!r}")
        if isinstance(ids, (str, bytes)) or not hasattr(ids, "__iter__"):
            raise error(f"split file {source}: split {name!r} must be a list of ids, got {type(ids).__name__}")
        for oid in ids:
            if isinstance(oid, np.generic):
                oid = oid.item()
            if isinstance(oid, bytes):
                oid = oid.decode()
            if not isinstance(oid, (str, int)) or isinstance(oid, bool):
                raise error(f"split file {source}: split {name!r} holds a non-id entry {oid!r}")
            oid = str(oid)
            prev = out.get(oid)
            if prev is not None and prev != name:
                raise error(
                    f"split file {source}: id {oid!r} is in both {prev!r} and {name!r}; "
                    "each object must be in one split"
                )
            out[oid] = name
    return out


def read_split_json(path: Path, error: type[Exception] | None = None) -> dict[str, str]:
    """Read a JSON split file ``{split_name: [ids]}`` and return ``{id: split_name}``."""
    import json

    from ..errors import ConfigError

    error = error or ConfigError
    path = Path(path)
    if not path.is_file():
        raise error(f"split file {path} does not exist; pass a JSON file {{split_name: [ids]}}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise error(f"split file {path} is not valid JSON ({exc}); expected {{split_name: [ids]}}") from exc
    return split_map(data, str(path), error)
