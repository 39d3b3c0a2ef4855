"""Reader for any folder tree of mesh files (suffixes in MESH_SUFFIXES, any case), searched recursively."""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

from ..errors import ConfigError, DatasetError
from ..meshio import MESH_SUFFIXES
from .base import DatasetConfig, MeshRecord, apply_limit, deterministic_split, read_split_json, require_root

log = logging.getLogger(__name__)

_HOLDS = f"your mesh files ({' '.join(MESH_SUFFIXES)}), in subfolders or not"


def _mesh_files(root: Path) -> list[Path]:
    """Relative paths of the mesh files under ``root``; hidden files and folders are skipped."""
    suffixes = {s.lower() for s in MESH_SUFFIXES}
    out = []
    for p in root.rglob("*"):
        rel = p.relative_to(root)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if p.suffix.lower() in suffixes and p.is_file():
            out.append(rel)
    return out


def assign_ids(rels: list[Path]) -> dict[Path, str]:
    """Id of each relative path: POSIX path without the suffix, or with it where that collides.

    Files that differ only by suffix (``a/x.obj``, ``a/x.stl``) all keep their suffix, as
    does anything that would then still collide, so ids are unique.
    """
    ids = {rel: rel.with_suffix("").as_posix() for rel in rels}
    while True:
        counts = Counter(ids.values())
        clashing = [rel for rel, oid in ids.items() if counts[oid] > 1 and oid != rel.as_posix()]
        if not clashing:
            return ids
        for rel in clashing:  # full relative paths are unique, so this terminates
            ids[rel] = rel.as_posix()


class FolderReader:
    """Every mesh file under ``root``.

    id = POSIX relative path without suffix (see ``assign_ids``); category = first path
    component for files in a subfolder, else ``""``; split from ``config.split_file`` (JSON
    ``{split: [ids]}``, unlisted objects get ``""``), else ``deterministic_split(id)``.
    ``config.categories`` keeps only those top-level folders.
    """

    name = "folder"

    def list(self, config: DatasetConfig) -> list[MeshRecord]:
        """Return records sorted by id (first ``config.limit``)."""
        root = require_root(config, _HOLDS)
        rels = _mesh_files(root)
        if not rels:
            raise DatasetError(
                f"--root {root} holds no mesh files ({', '.join(MESH_SUFFIXES)}, searched recursively); "
                f"pass the folder that holds {_HOLDS}"
            )
        ids = assign_ids(rels)
        categories = {rel: (rel.parts[0] if len(rel.parts) > 1 else "") for rel in rels}
        if config.categories:
            present = sorted({c for c in categories.values() if c})
            unknown = [c for c in config.categories if c not in present]
            if unknown:
                raise ConfigError(
                    f"unknown categor{'y' if len(unknown) == 1 else 'ies'} {', '.join(map(repr, unknown))} "
                    f"for --root {root}; categories are its top-level folders: {', '.join(present) or 'none'}"
                )
            keep = set(config.categories)
            rels = [rel for rel in rels if categories[rel] in keep]

        splits = read_split_json(Path(config.split_file)) if config.split_file is not None else None
        records = []
        for rel in rels:
            oid = ids[rel]
            split = deterministic_split(oid) if splits is None else splits.get(oid, "")
            records.append(MeshRecord(id=oid, path=root / rel, split=split, category=categories[rel]))
        if splits is not None:
            all_ids = set(ids.values())
            unknown_ids = sorted(k for k in splits if k not in all_ids)
            if unknown_ids:
                log.warning(
                    "folder: %d ids of split file %s match no mesh under %s (first: %s)",
                    len(unknown_ids), config.split_file, root, ", ".join(unknown_ids[:5]),
                )
        records.sort(key=lambda r: r.id)
        return apply_limit(records, config.limit)
