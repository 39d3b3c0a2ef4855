"""Reader for any folder tree of mesh files (suffixes in MESH_SUFFIXES, any case), searched recursively."""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

from ..errors import ConfigError, DatasetError
from ..meshio import MESH_SUFFIXES
from ..store import safe_text
from .base import DatasetConfig, MeshRecord, apply_limit, deterministic_split, read_split_json, require_root

log = logging.getLogger(__name__)

_HOLDS = f"your mesh files ({' '.join(MESH_SUFFIXES)}), in subfolders or not"


def _mesh_files(root: Path) -> list[Path]:
    """Relative paths of the mesh files under ``root``; hidden files and folders are skipped.

    Symbolic links are followed (to files and to folders); a link back into a folder already being
    walked (a loop), a folder seen before through another link, and a broken link are skipped with
    a warning that names them."""
    import os

    suffixes = {s.lower() for s in MESH_SUFFIXES}
    out = []
    seen: set[tuple[int, int]] = set()
    skipped: list[str] = []

    def walk(folder: Path, rel: Path) -> None:
        try:
            st = folder.stat()
        except OSError as exc:
            skipped.append(f"{rel.as_posix() or '.'} ({exc.strerror or exc})")
            return
        key = (st.st_dev, st.st_ino)
        if key in seen:
            skipped.append(f"{safe_text(rel.as_posix())} (a link to a folder already listed: a loop or a duplicate)")
            return
        seen.add(key)
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError as exc:
            skipped.append(f"{safe_text(rel.as_posix() or '.')} (unreadable: {exc.strerror or exc})")
            return
        for e in entries:
            if e.name.startswith("."):
                continue
            p, r = folder / e.name, rel / e.name
            try:
                is_dir = e.is_dir(follow_symlinks=True)
                is_file = e.is_file(follow_symlinks=True)
            except OSError:
                is_dir = is_file = False
            if is_dir:
                walk(p, r)
            elif is_file:
                if p.suffix.lower() in suffixes:
                    out.append(r)
            elif e.is_symlink():
                skipped.append(f"{safe_text(r.as_posix())} (a broken symbolic link)")

    walk(root, Path())
    for s in skipped:
        log.warning("folder: skipped %s", s)
    return out


def assign_ids(rels: list[Path]) -> dict[Path, str]:
    """Id of each relative path: POSIX path without the suffix, or with it where that collides.

    Files that differ only by suffix (``a/x.obj``, ``a/x.stl``) all keep their suffix, as
    does anything that would then still collide, so ids are unique.
    """
    ids = {rel: safe_text(rel.with_suffix("").as_posix()) for rel in rels}
    while True:
        counts = Counter(ids.values())
        clashing = [rel for rel, oid in ids.items() if counts[oid] > 1 and oid != safe_text(rel.as_posix())]
        if not clashing:
            return ids
        for rel in clashing:  # full relative paths are unique, so this terminates
            ids[rel] = safe_text(rel.as_posix())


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
        categories = {rel: (safe_text(rel.parts[0]) if len(rel.parts) > 1 else "") for rel in rels}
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
