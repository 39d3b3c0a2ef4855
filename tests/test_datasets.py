"""Tests of the data set readers (abc, shapenet, folder, demo) on small on-the-fly fixtures."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from t2s_data.datasets import DatasetConfig, available, get_reader
from t2s_data.datasets.base import deterministic_split
from t2s_data.errors import ConfigError, DatasetError


def _cube(path: Path, size: float = 1.0) -> Path:
    """Write a small closed cube to ``path`` (format from the suffix)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=[size] * 3).export(path)
    return path


def _ids(records) -> list[str]:
    return [r.id for r in records]


def test_registry_lists_the_four_readers():
    assert {"abc", "shapenet", "folder", "demo"} <= set(available())
    for name in ("abc", "shapenet", "folder", "demo"):
        assert get_reader(name).name == name


# ----------------------------------------------------------------------------- abc


@pytest.fixture
def abc_root(tmp_path: Path) -> Path:
    root = tmp_path / "abc"
    for oid in ("0003", "0001", "0002", "0004"):
        _cube(root / "object_info" / f"{oid}.obj")
    # what ActiveVT also keeps in object_info/: not meshes of their own
    np.save(root / "object_info" / "0001_verts.npy", np.zeros((3, 3)))
    (root / "object_info" / "0001.urdf").write_text("<robot/>")
    (root / "point_cloud_info").mkdir()
    np.save(root / "point_cloud_info" / "0001.npy", np.zeros((10, 3), np.float32))
    (root / "objects").mkdir()
    # exactly how ActiveVT's make_data_split saves it: np.save of a dict of lists
    split = {
        "recon_train": ["0001"],
        "auto_train": ["0002"],
        "RL_train": [],
        "valid": ["0003", "9999"],  # 9999 has no mesh: ignored with a warning
        "test": [],
    }
    np.save(root / "objects" / "data_split.npy", split)
    return root


def test_abc_ids_order_and_activevt_split(abc_root: Path, caplog):
    with caplog.at_level(logging.WARNING, logger="t2s_data.datasets.abc"):
        recs = get_reader("abc").list(DatasetConfig(root=abc_root))
    assert _ids(recs) == ["0001", "0002", "0003", "0004"]
    assert [r.split for r in recs] == ["recon_train", "auto_train", "valid", ""]
    assert all(r.category == "" and r.procedural == "" for r in recs)
    assert recs[0].path == abc_root / "object_info" / "0001.obj"
    assert recs[0].extra["points"] == abc_root / "point_cloud_info" / "0001.npy"
    assert "points" not in recs[1].extra
    assert "9999" in caplog.text


def test_abc_limit(abc_root: Path):
    recs = get_reader("abc").list(DatasetConfig(root=abc_root, limit=2))
    assert _ids(recs) == ["0001", "0002"]
    assert get_reader("abc").list(DatasetConfig(root=abc_root, limit=0)) == []
    with pytest.raises(ConfigError, match="limit"):
        get_reader("abc").list(DatasetConfig(root=abc_root, limit=-1))


def test_abc_split_file_overrides_json_and_npy(abc_root: Path, tmp_path: Path):
    js = tmp_path / "split.json"
    js.write_text(json.dumps({"test": ["0004", "0001"], "RL_train": ["0002"]}))
    recs = get_reader("abc").list(DatasetConfig(root=abc_root, split_file=js))
    assert [r.split for r in recs] == ["test", "RL_train", "", "test"]

    npy = tmp_path / "mine.npy"
    np.save(npy, {"valid": np.array(["0002", "0003"])})
    recs = get_reader("abc").list(DatasetConfig(root=abc_root, split_file=npy))
    assert [r.split for r in recs] == ["", "valid", "valid", ""]


def test_abc_without_split_file_has_empty_splits(abc_root: Path):
    (abc_root / "objects" / "data_split.npy").unlink()
    recs = get_reader("abc").list(DatasetConfig(root=abc_root))
    assert [r.split for r in recs] == ["", "", "", ""]


def test_abc_raw_initial_objects(tmp_path: Path):
    root = tmp_path / "raw"
    for oid in ("b", "a"):
        _cube(root / "initial_objects" / f"{oid}.obj")
    (root / "objects").mkdir()
    np.save(root / "objects" / "data_split.npy", {"test": ["a"], "valid": ["b"]})
    recs = get_reader("abc").list(DatasetConfig(root=root))
    assert _ids(recs) == ["a", "b"]
    assert [r.split for r in recs] == ["test", "valid"]
    assert recs[0].path == root / "initial_objects" / "a.obj"
    assert recs[0].extra["layout"] == "initial_objects"


def test_abc_errors(abc_root: Path, tmp_path: Path):
    reader = get_reader("abc")
    with pytest.raises(DatasetError, match="object_info"):
        reader.list(DatasetConfig(root=None))
    with pytest.raises(DatasetError, match="does not exist.*object_info"):
        reader.list(DatasetConfig(root=tmp_path / "nope"))
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(DatasetError, match="not a folder"):
        reader.list(DatasetConfig(root=afile))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="no object_info"):
        reader.list(DatasetConfig(root=empty))
    (empty / "object_info").mkdir()
    with pytest.raises(DatasetError, match="no .obj meshes"):
        reader.list(DatasetConfig(root=empty))
    with pytest.raises(ConfigError, match="no categories"):
        reader.list(DatasetConfig(root=abc_root, categories=("chair",)))


def test_abc_bad_split_files(abc_root: Path, tmp_path: Path):
    reader = get_reader("abc")
    with pytest.raises(ConfigError, match="does not exist"):
        reader.list(DatasetConfig(root=abc_root, split_file=tmp_path / "missing.npy"))
    plain = tmp_path / "plain.npy"
    np.save(plain, np.arange(4))
    with pytest.raises(ConfigError, match="not a pickled dict"):
        reader.list(DatasetConfig(root=abc_root, split_file=plain))
    garbage = tmp_path / "garbage.npy"
    garbage.write_bytes(b"not numpy at all")
    with pytest.raises(ConfigError, match="not a readable .npy"):
        reader.list(DatasetConfig(root=abc_root, split_file=garbage))
    twice = tmp_path / "twice.json"
    twice.write_text(json.dumps({"test": ["0001"], "valid": ["0001"]}))
    with pytest.raises(ConfigError, match="both"):
        reader.list(DatasetConfig(root=abc_root, split_file=twice))
    badjson = tmp_path / "bad.json"
    badjson.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        reader.list(DatasetConfig(root=abc_root, split_file=badjson))
    notlists = tmp_path / "notlists.json"
    notlists.write_text(json.dumps({"test": "0001"}))
    with pytest.raises(ConfigError, match="list of ids"):
        reader.list(DatasetConfig(root=abc_root, split_file=notlists))
    # the data set's own file, corrupt: a DatasetError (the root is bad, not an option)
    (abc_root / "objects" / "data_split.npy").write_bytes(b"broken")
    with pytest.raises(DatasetError, match="data_split.npy"):
        reader.list(DatasetConfig(root=abc_root))


# ----------------------------------------------------------------------------- shapenet

BOTTLE, MUG, CHAIR, JAR = "02876657", "03797390", "03001627", "03593526"


def _shapenet(root: Path, version: int, models: dict[str, list[str]]) -> Path:
    for synset, ids in models.items():
        for mid in ids:
            d = root / synset / mid
            _cube(d / "model.obj" if version == 1 else d / "models" / "model_normalized.obj")
    return root


@pytest.fixture
def sn_v1(tmp_path: Path) -> Path:
    root = _shapenet(tmp_path / "v1", 1, {BOTTLE: ["b2", "b1"], MUG: ["m1"], CHAIR: ["c1"]})
    (root / "taxonomy.json").write_text("[]")  # a file at the top: not a synset
    (root / MUG / "no_mesh").mkdir()  # a model folder without a mesh: skipped
    return root


@pytest.fixture
def sn_v2(tmp_path: Path) -> Path:
    root = _shapenet(tmp_path / "v2", 2, {BOTTLE: ["b1"], MUG: ["m2", "m1"], "01234567": ["u1"]})
    _shapenet(root, 1, {BOTTLE: ["b0"]})  # v1 and v2 models mixed in one synset
    return root


def test_shapenet_v1_all_categories(sn_v1: Path, caplog):
    with caplog.at_level(logging.WARNING, logger="t2s_data.datasets.shapenet"):
        recs = get_reader("shapenet").list(DatasetConfig(root=sn_v1))
    assert _ids(recs) == [f"{BOTTLE}/b1", f"{BOTTLE}/b2", f"{CHAIR}/c1", f"{MUG}/m1"]
    assert [r.category for r in recs] == ["bottle", "bottle", "chair", "mug"]
    assert recs[0].path == sn_v1 / BOTTLE / "b1" / "model.obj"
    assert all(r.extra["layout"] == "v1" for r in recs)
    assert [r.split for r in recs] == [deterministic_split(r.id) for r in recs]
    assert "no_mesh" in caplog.text


def test_shapenet_v2_and_mixed_layouts(sn_v2: Path):
    recs = get_reader("shapenet").list(DatasetConfig(root=sn_v2))
    assert _ids(recs) == ["01234567/u1", f"{BOTTLE}/b0", f"{BOTTLE}/b1", f"{MUG}/m1", f"{MUG}/m2"]
    assert [r.category for r in recs] == ["01234567", "bottle", "bottle", "mug", "mug"]
    assert [r.extra["layout"] for r in recs] == ["v2", "v1", "v2", "v2", "v2"]
    assert recs[2].path == sn_v2 / BOTTLE / "b1" / "models" / "model_normalized.obj"


def test_shapenet_categories_names_ids_and_limit(sn_v1: Path):
    reader = get_reader("shapenet")
    recs = reader.list(DatasetConfig(root=sn_v1, categories=("Mug", "bottle")))
    assert _ids(recs) == [f"{BOTTLE}/b1", f"{BOTTLE}/b2", f"{MUG}/m1"]
    recs = reader.list(DatasetConfig(root=sn_v1, categories=(CHAIR,)))
    assert _ids(recs) == [f"{CHAIR}/c1"]
    recs = reader.list(DatasetConfig(root=sn_v1, categories=("bottle", "mug"), limit=2))
    assert _ids(recs) == [f"{BOTTLE}/b1", f"{BOTTLE}/b2"]
    # a requested category without a folder is only warned about while others are present
    recs = reader.list(DatasetConfig(root=sn_v1, categories=("mug", "guitar")))
    assert _ids(recs) == [f"{MUG}/m1"]


def test_shapenet_synset_table():
    from t2s_data.datasets.shapenet import synset_of

    expected = {
        "bottle": "02876657", "mug": "03797390", "bowl": "02880940", "camera": "02942699",
        "guitar": "03467517", "jar": "03593526", "airplane": "02691156", "bag": "02773838",
        "bench": "02828884", "cabinet": "02933112", "car": "02958343", "chair": "03001627",
        "display": "03211117", "lamp": "03636649", "loudspeaker": "03691459", "rifle": "04090263",
        "sofa": "04256520", "table": "04379243", "telephone": "04401088", "watercraft": "04530566",
        "monitor": "03211117", "speaker": "03691459", "vessel": "04530566",
    }
    for name, sid in expected.items():
        assert synset_of(name) == sid, name


def test_shapenet_split_json_and_csv(sn_v1: Path, tmp_path: Path):
    reader = get_reader("shapenet")
    js = tmp_path / "split.json"
    js.write_text(json.dumps({"train": [f"{BOTTLE}/b1", "m1"], "val": ["c1"], "test": [f"{BOTTLE}/zz"]}))
    recs = reader.list(DatasetConfig(root=sn_v1, split_file=js))
    assert [(r.id, r.split) for r in recs] == [
        (f"{BOTTLE}/b1", "train"), (f"{BOTTLE}/b2", ""), (f"{CHAIR}/c1", "val"), (f"{MUG}/m1", "train"),
    ]
    # ShapeNet's official CSV writes synset ids without their leading zero
    csvf = tmp_path / "all.csv"
    csvf.write_text(
        "id,synsetId,subSynsetId,modelId,split\n"
        f"1,{int(BOTTLE)},{int(BOTTLE)},b1,test\n"
        f"2,{BOTTLE},{BOTTLE},b2,val\n"
        f"3,{int(MUG)},4444444,m1,train\n"
        f"4,{int(JAR)},{int(JAR)},j9,train\n"
    )
    recs = reader.list(DatasetConfig(root=sn_v1, split_file=csvf))
    assert [r.split for r in recs] == ["test", "val", "", "train"]


def test_shapenet_errors(sn_v1: Path, tmp_path: Path):
    reader = get_reader("shapenet")
    with pytest.raises(DatasetError, match="does not exist; pass the folder"):
        reader.list(DatasetConfig(root=tmp_path / "nope"))
    with pytest.raises(DatasetError, match="no --root"):
        reader.list(DatasetConfig())
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="no 8-digit synset folders"):
        reader.list(DatasetConfig(root=empty))
    (empty / BOTTLE / "x").mkdir(parents=True)  # a model folder, but no mesh in it
    with pytest.raises(DatasetError, match="no ShapeNet meshes"):
        reader.list(DatasetConfig(root=empty))
    with pytest.raises(ConfigError, match="unknown ShapeNet category 'blorp'.*bottle.*mug"):
        reader.list(DatasetConfig(root=sn_v1, categories=("blorp",)))
    with pytest.raises(DatasetError, match="none of the requested categories"):
        reader.list(DatasetConfig(root=sn_v1, categories=("guitar",)))
    with pytest.raises(ConfigError, match="does not exist"):
        reader.list(DatasetConfig(root=sn_v1, split_file=tmp_path / "missing.json"))
    badcsv = tmp_path / "bad.csv"
    badcsv.write_text("name,split\nb1,train\n")
    with pytest.raises(ConfigError, match="lacks the column"):
        reader.list(DatasetConfig(root=sn_v1, split_file=badcsv))
    badjson = tmp_path / "bad.json"
    badjson.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="mapping"):
        reader.list(DatasetConfig(root=sn_v1, split_file=badjson))


# ----------------------------------------------------------------------------- folder


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    root = tmp_path / "tree"
    for rel in ("a.obj", "b.STL", "cats/c.ply", "cats/d.off", "dogs/sub/e.glb", "dogs/x.obj", "dogs/x.stl",
                ".hidden/h.obj"):
        _cube(root / rel)
    (root / "notes.txt").write_text("not a mesh")
    (root / "cats" / "c.mtl").write_text("newmtl x")
    return root


def test_folder_ids_categories_order(tree: Path):
    recs = get_reader("folder").list(DatasetConfig(root=tree))
    assert _ids(recs) == ["a", "b", "cats/c", "cats/d", "dogs/sub/e", "dogs/x.obj", "dogs/x.stl"]
    assert [r.category for r in recs] == ["", "", "cats", "cats", "dogs", "dogs", "dogs"]
    assert [r.split for r in recs] == [deterministic_split(r.id) for r in recs]
    assert recs[1].path == tree / "b.STL"
    assert recs[4].path == tree / "dogs" / "sub" / "e.glb"
    assert _ids(get_reader("folder").list(DatasetConfig(root=tree, limit=3))) == ["a", "b", "cats/c"]


def test_folder_id_collisions_stay_unique():
    from t2s_data.datasets.folder import assign_ids

    rels = [Path("a.obj"), Path("a.stl"), Path("a.obj.ply"), Path("b.obj")]
    ids = assign_ids(rels)
    assert ids == {Path("a.obj"): "a.obj", Path("a.stl"): "a.stl", Path("a.obj.ply"): "a.obj.ply",
                   Path("b.obj"): "b"}


def test_folder_categories_and_split_file(tree: Path, tmp_path: Path):
    reader = get_reader("folder")
    recs = reader.list(DatasetConfig(root=tree, categories=("cats",)))
    assert _ids(recs) == ["cats/c", "cats/d"]
    with pytest.raises(ConfigError, match="unknown category 'birds'.*cats, dogs"):
        reader.list(DatasetConfig(root=tree, categories=("birds",)))
    js = tmp_path / "split.json"
    js.write_text(json.dumps({"train": ["a", "cats/c"], "test": ["dogs/x.stl"]}))
    recs = reader.list(DatasetConfig(root=tree, split_file=js))
    assert [r.split for r in recs] == ["train", "", "train", "", "", "", "test"]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"train": ["a"], "test": ["a"]}))
    with pytest.raises(ConfigError, match="both"):
        reader.list(DatasetConfig(root=tree, split_file=bad))


def test_folder_errors(tmp_path: Path):
    reader = get_reader("folder")
    with pytest.raises(DatasetError, match="does not exist; pass the folder"):
        reader.list(DatasetConfig(root=tmp_path / "nope"))
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    (empty / "sub" / "readme.txt").write_text("x")
    with pytest.raises(DatasetError, match="no mesh files"):
        reader.list(DatasetConfig(root=empty))


# ----------------------------------------------------------------------------- demo


def test_demo_records():
    reader = get_reader("demo")
    recs = reader.list(DatasetConfig())
    again = reader.list(DatasetConfig())
    assert _ids(recs) == _ids(again)
    assert len(set(_ids(recs))) == len(recs)
    assert len(recs) >= 1000
    from t2s_data.datasets.demo import PROCEDURAL_SHAPES

    n = len(PROCEDURAL_SHAPES)
    assert _ids(recs[:n]) == [f"procedural/{s}" for s in PROCEDURAL_SHAPES]
    assert all(r.path is None and r.procedural and r.category == "procedural" for r in recs[:n])
    assert all(r.path is not None and r.path.is_file() and not r.procedural for r in recs[n:])
    assert {"sphere", "box", "torus", "capsule", "cylinder", "cone"} <= set(PROCEDURAL_SHAPES)

    named = [r for r in recs if r.category == "pybullet"]
    assert len(named) >= 8
    assert {"pybullet/duck", "pybullet/objects/mug", "pybullet/lego/lego"} <= set(_ids(named))
    rnd = [r for r in recs if r.category == "random_urdfs"]
    assert len(rnd) >= 1000
    assert recs[n : n + len(named)] == named and recs[n + len(named) :] == rnd  # fixed order
    nums = [int(r.id.rsplit("/", 1)[1]) for r in rnd]
    assert nums == sorted(nums)
    assert "pybullet/random_urdfs/168" in _ids(rnd)

    counts = {s: sum(r.split == s for r in recs) / len(recs) for s in ("train", "val", "test")}
    assert abs(counts["train"] - 0.8) < 0.05
    assert abs(counts["val"] - 0.1) < 0.05
    assert abs(counts["test"] - 0.1) < 0.05
    # split by position: any limit holds 80/10/10 to within one object
    for limit in (10, 23, 50, 60):
        sub = reader.list(DatasetConfig(limit=limit))
        assert [r.split for r in sub] == [r.split for r in recs[:limit]]
        for name, frac in (("val", 0.1), ("test", 0.1)):
            assert abs(sum(r.split == name for r in sub) - frac * limit) <= 1, (limit, name)

    assert _ids(reader.list(DatasetConfig(limit=3))) == _ids(recs[:3])
    only = reader.list(DatasetConfig(categories=("procedural",)))
    assert _ids(only) == _ids(recs[:n])
    with pytest.raises(ConfigError, match="unknown demo category"):
        reader.list(DatasetConfig(categories=("chairs",)))


def _analytic_volume(p: dict) -> float:
    k = p["kind"]
    if k == "sphere":
        return 4 / 3 * math.pi * p["radius"] ** 3
    if k == "box":
        return float(np.prod(p["extents"]))
    if k == "torus":
        return 2 * math.pi**2 * p["major"] * p["minor"] ** 2
    if k == "capsule":
        return math.pi * p["radius"] ** 2 * p["height"] + 4 / 3 * math.pi * p["radius"] ** 3
    if k == "cylinder":
        return math.pi * p["radius"] ** 2 * p["height"]
    if k == "cone":
        return math.pi * p["radius"] ** 2 * p["height"] / 3
    raise AssertionError(k)


def test_procedural_meshes_watertight_and_volume():
    from t2s_data.datasets.demo import PROCEDURAL_SHAPES, procedural_mesh

    for name, params in PROCEDURAL_SHAPES.items():
        v, f = procedural_mesh(name)
        assert v.dtype == np.float64 and v.ndim == 2 and v.shape[1] == 3, name
        assert f.dtype == np.int64 and f.ndim == 2 and f.shape[1] == 3, name
        m = trimesh.Trimesh(v, f, process=False)
        assert m.is_watertight and m.is_winding_consistent, name
        assert m.volume > 0, name  # outward-oriented
        assert m.volume == pytest.approx(_analytic_volume(params), rel=0.02), name
        assert np.allclose(m.bounds.mean(axis=0), 0.0, atol=1e-9), name  # centred
    with pytest.raises(ConfigError, match="unknown procedural shape"):
        procedural_mesh("dodecahedron")


def _superellipsoid_volume(a, e1, e2) -> float:
    """V = 2 a1 a2 a3 ε1 ε2 B(ε1/2 + 1, ε1) B(ε2/2, ε2/2) (Jaklič et al., "Segmentation and recovery of superquadrics")."""
    from math import gamma

    def beta(x, y):
        return gamma(x) * gamma(y) / gamma(x + y)

    return 2 * a[0] * a[1] * a[2] * e1 * e2 * beta(e1 / 2 + 1, e1) * beta(e2 / 2, e2 / 2)


def test_parametric_families_listed_seeded_watertight_and_to_their_parameters():
    from t2s_data.datasets.demo import FAMILIES, PARAMETRIC_COUNT, parametric_mesh, parametric_params
    from t2s_data.meshio import load_record

    reader = get_reader("demo")
    default = reader.list(DatasetConfig())
    assert not any(r.category == "parametric" for r in default)  # asked for by name only
    recs = reader.list(DatasetConfig(categories=("parametric",)))
    assert len(recs) == PARAMETRIC_COUNT and len(set(_ids(recs))) == len(recs)
    assert [r.id.split("/")[1].rsplit("-", 1)[0] for r in recs[:12]] == list(FAMILIES) * 2
    both = reader.list(DatasetConfig(categories=("procedural", "pybullet", "random_urdfs", "parametric")))
    assert _ids(both[: len(default)]) == _ids(default)  # appended: earlier positions (and splits) unchanged
    rng = np.random.default_rng(0)
    for r in [recs[i] for i in range(12)] + [recs[i] for i in rng.choice(len(recs), 6, replace=False)]:
        v, f = parametric_mesh(r.procedural)
        assert np.array_equal(v, parametric_mesh(r.procedural)[0])  # the name alone fixes the mesh
        m = trimesh.Trimesh(v, f, process=False)
        assert m.is_watertight and m.is_winding_consistent and m.volume > 0, r.id
        p = parametric_params(r.procedural)
        rot = np.asarray(p["rotation"])
        assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-12) and np.linalg.det(rot) == pytest.approx(1.0)
        fam = p["family"]
        ref = {"box": lambda: float(np.prod(p["extents"])),
               "cylinder": lambda: math.pi * p["radius"] ** 2 * p["height"],
               "capsule": lambda: math.pi * p["radius"] ** 2 * p["height"] + 4 / 3 * math.pi * p["radius"] ** 3,
               "torus": lambda: 2 * math.pi ** 2 * p["major"] * p["minor"] ** 2,
               "superquadric": lambda: _superellipsoid_volume(p["axes"], *p["exponents"])}.get(fam)
        if ref is not None:  # tessellation error only
            assert m.volume == pytest.approx(ref(), rel=0.04), (r.id, m.volume, ref())
        else:  # union: between its largest part and the sum of its parts
            parts = [4 / 3 * math.pi * q["size"][0] ** 3 if q["kind"] == "sphere" else
                     8 * float(np.prod(q["size"])) if q["kind"] == "box" else
                     math.pi * q["size"][0] ** 2 * 2 * q["size"][1] + 4 / 3 * math.pi * q["size"][0] ** 3
                     for q in p["parts"]]
            assert 0.9 * max(parts) <= m.volume <= 1.05 * sum(parts), (r.id, m.volume, parts)
    v, f, sha = load_record(recs[3])  # the mesh loader builds them like the procedural shapes
    assert len(f) == len(parametric_mesh(recs[3].procedural)[1]) and len(sha) == 64
    with pytest.raises(ConfigError, match="parametric"):
        parametric_mesh("parametric/box-0001")  # object 1 is a cylinder
