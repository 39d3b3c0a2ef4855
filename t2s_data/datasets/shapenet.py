"""Reader for ShapeNetCore v1 (<synset>/<model>/model.obj) and v2 (.../models/model_normalized.obj)."""

from __future__ import annotations

import csv
import logging
import re
from pathlib import Path

from ..errors import ConfigError, DatasetError
from .base import DatasetConfig, MeshRecord, apply_limit, deterministic_split, read_split_json, require_root

log = logging.getLogger(__name__)

#: canonical category name -> WordNet synset id (the 55 ShapeNetCore v2 classes plus v1's bicycle)
SYNSETS: dict[str, str] = {
    "airplane": "02691156",
    "ashcan": "02747177",
    "bag": "02773838",
    "basket": "02801938",
    "bathtub": "02808440",
    "bed": "02818832",
    "bench": "02828884",
    "bicycle": "02834778",
    "birdhouse": "02843684",
    "bookshelf": "02871439",
    "bottle": "02876657",
    "bowl": "02880940",
    "bus": "02924116",
    "cabinet": "02933112",
    "camera": "02942699",
    "can": "02946921",
    "cap": "02954340",
    "car": "02958343",
    "cellphone": "02992529",
    "chair": "03001627",
    "clock": "03046257",
    "keyboard": "03085013",
    "dishwasher": "03207941",
    "display": "03211117",
    "earphone": "03261776",
    "faucet": "03325088",
    "file": "03337140",
    "guitar": "03467517",
    "helmet": "03513137",
    "jar": "03593526",
    "knife": "03624134",
    "lamp": "03636649",
    "laptop": "03642806",
    "loudspeaker": "03691459",
    "mailbox": "03710193",
    "microphone": "03759954",
    "microwave": "03761084",
    "motorcycle": "03790512",
    "mug": "03797390",
    "piano": "03928116",
    "pillow": "03938244",
    "pistol": "03948459",
    "pot": "03991062",
    "printer": "04004475",
    "remote": "04074963",
    "rifle": "04090263",
    "rocket": "04099429",
    "skateboard": "04225987",
    "sofa": "04256520",
    "stove": "04330267",
    "table": "04379243",
    "telephone": "04401088",
    "tower": "04460130",
    "train": "04468005",
    "watercraft": "04530566",
    "washer": "04554684",
}

#: other names in use for the same synsets -> canonical name
ALIASES: dict[str, str] = {
    "aeroplane": "airplane",
    "plane": "airplane",
    "trash_bin": "ashcan",
    "trashcan": "ashcan",
    "bookcase": "bookshelf",
    "tin_can": "can",
    "cellular_telephone": "cellphone",
    "mobile_phone": "cellphone",
    "computer_keyboard": "keyboard",
    "monitor": "display",
    "tv_monitor": "display",
    "file_cabinet": "file",
    "speaker": "loudspeaker",
    "motorbike": "motorcycle",
    "flowerpot": "pot",
    "remote_control": "remote",
    "vessel": "watercraft",
    "ship": "watercraft",
    "washing_machine": "washer",
}

_NAME_OF = {sid: name for name, sid in SYNSETS.items()}
_SYNSET_RE = re.compile(r"^\d{8}$")
_HOLDS = "the ShapeNetCore synset folders (e.g. 02876657/ for bottle)"


def synset_of(category: str) -> str:
    """Category name (case-insensitive, aliases allowed) or raw 8-digit id -> synset id.

    Raises ConfigError listing the known names for anything else.
    """
    c = category.strip()
    if _SYNSET_RE.match(c):
        return c
    key = re.sub(r"[\s\-]+", "_", c.lower())
    key = ALIASES.get(key, key)
    if key in SYNSETS:
        return SYNSETS[key]
    raise ConfigError(
        f"unknown ShapeNet category {category!r}; known names: {', '.join(sorted(SYNSETS))} "
        "(or pass a raw 8-digit synset id)"
    )


def category_name(synset: str) -> str:
    """Canonical category name of a synset id, or the id itself when it has none."""
    return _NAME_OF.get(synset, synset)


def _model_mesh(model_dir: Path) -> tuple[Path, str] | None:
    """The mesh of one model folder and its layout ('v2' preferred, then 'v1'), or None."""
    v2 = model_dir / "models" / "model_normalized.obj"
    if v2.is_file():
        return v2, "v2"
    v1 = model_dir / "model.obj"
    if v1.is_file():
        return v1, "v1"
    return None


def _read_split_csv(path: Path) -> dict[str, str]:
    """ShapeNet's official split CSV (id,synsetId,subSynsetId,modelId,split) -> {synset/model: split}.

    The official file writes synset ids without their leading zero (2691156): they are padded
    back to 8 digits.
    """
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            fields = [c.strip() for c in (reader.fieldnames or [])]
            need = ("synsetId", "modelId", "split")
            lacking = [c for c in need if c not in fields]
            if lacking:
                raise ConfigError(
                    f"split file {path} lacks the column(s) {', '.join(lacking)}; expected ShapeNet's "
                    "CSV header id,synsetId,subSynsetId,modelId,split"
                )
            out: dict[str, str] = {}
            for lineno, row in enumerate(reader, start=2):
                row = {(k or "").strip(): (v or "").strip() for k, v in row.items()}
                synset, model, split = row["synsetId"], row["modelId"], row["split"]
                if not (synset and model and split):
                    raise ConfigError(f"split file {path} line {lineno}: empty synsetId, modelId or split")
                if synset.isdigit():
                    synset = synset.zfill(8)
                oid = f"{synset}/{model}"
                if out.get(oid, split) != split:
                    raise ConfigError(
                        f"split file {path}: {oid} is in both {out[oid]!r} and {split!r}; "
                        "each object must be in one split"
                    )
                out[oid] = split
    except UnicodeDecodeError as exc:
        raise ConfigError(f"split file {path} is not a UTF-8 text CSV ({exc})") from exc
    except csv.Error as exc:
        raise ConfigError(f"split file {path} is not a readable CSV ({exc})") from exc
    if not out:
        raise ConfigError(f"split file {path} lists no objects")
    return out


def load_split_file(path: Path) -> dict[str, str]:
    """A JSON ``{split: [ids]}`` (ids ``<synset>/<model_id>`` or bare model ids) or ShapeNet's CSV.

    Returns ``{id: split}`` with the ids as written (CSV ids become ``<synset>/<model_id>``).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(
            f"split file {path} does not exist; pass a JSON file {{\"train\": [...], ...}} "
            "or ShapeNet's split CSV"
        )
    if path.suffix.lower() == ".csv":
        return _read_split_csv(path)
    return read_split_json(path, ConfigError)


class ShapeNetReader:
    """ShapeNetCore v1 or v2 (detected per model).

    id = ``<synset>/<model_id>``, category = canonical name (or the synset id when unnamed).
    Split from ``config.split_file`` (objects not listed get ``""``), else
    ``deterministic_split(id)``.
    """

    name = "shapenet"

    def list(self, config: DatasetConfig) -> list[MeshRecord]:
        """Return records sorted by id (first ``config.limit``)."""
        root = require_root(config, _HOLDS)
        present = sorted(p.name for p in root.iterdir() if p.is_dir() and _SYNSET_RE.match(p.name))
        if config.categories:
            wanted = sorted({synset_of(c) for c in config.categories})
            absent = [s for s in wanted if s not in present]
            if absent:
                log.warning(
                    "shapenet: no folder under %s for %s",
                    root, ", ".join(f"{category_name(s)} ({s})" for s in absent),
                )
            synsets = [s for s in wanted if s in present]
            if not synsets:
                raise DatasetError(
                    f"--root {root} holds none of the requested categories "
                    f"({', '.join(f'{category_name(s)}={s}' for s in wanted)}); "
                    f"synset folders present: {', '.join(present) or 'none'}"
                )
        else:
            synsets = present
            if not synsets:
                raise DatasetError(
                    f"--root {root} has no 8-digit synset folders; pass the folder that holds {_HOLDS}"
                )

        splits = load_split_file(Path(config.split_file)) if config.split_file is not None else None
        records: list[MeshRecord] = []
        skipped: list[str] = []
        for synset in synsets:
            for model_dir in sorted(p for p in (root / synset).iterdir() if p.is_dir()):
                found = _model_mesh(model_dir)
                oid = f"{synset}/{model_dir.name}"
                if found is None:
                    skipped.append(oid)
                    continue
                path, layout = found
                if splits is None:
                    split = deterministic_split(oid)
                else:
                    split = splits.get(oid, splits.get(model_dir.name, ""))
                records.append(
                    MeshRecord(
                        id=oid, path=path, split=split, category=category_name(synset),
                        extra={"layout": layout, "synset": synset, "model_id": model_dir.name},
                    )
                )
        if skipped:
            log.warning(
                "shapenet: %d model folders have neither model.obj nor models/model_normalized.obj "
                "and are skipped (first: %s)", len(skipped), ", ".join(skipped[:5]),
            )
        if not records:
            raise DatasetError(
                f"no ShapeNet meshes under {root} ({', '.join(synsets)}): expected "
                "<synset>/<model_id>/model.obj (v1) or <synset>/<model_id>/models/model_normalized.obj (v2)"
            )
        if splits is not None:
            known = {r.id for r in records} | {r.extra["model_id"] for r in records}
            chosen = set(synsets)
            unknown = [
                k for k in splits
                if k not in known
                # with --categories, ids of other synsets are expected to be absent
                and (not config.categories or ("/" in k and k.split("/", 1)[0] in chosen))
            ]
            if unknown:
                log.warning(
                    "shapenet: %d ids of split file %s match no model here (first: %s)",
                    len(unknown), config.split_file, ", ".join(sorted(unknown)[:5]),
                )
        records.sort(key=lambda r: r.id)
        return apply_limit(records, config.limit)
