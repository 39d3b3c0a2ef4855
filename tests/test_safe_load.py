"""Issue 19, item 1: no code runs from a file — pickled .npy of the ActiveVT layout, torch checkpoints."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from t2s_data.safeload import UnsafePickleError, load_npy


class _Payload:
    """A pickle that, when loaded unrestricted, creates the marker file (stands for any code)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def _evil_npy(path: Path, marker: Path) -> None:
    arr = np.empty((), dtype=object)
    arr[()] = {"pos": np.zeros(3, np.float32), "rot": _Payload(marker)}
    np.save(path, arr, allow_pickle=True)


def test_plain_dicts_and_arrays_load(tmp_path: Path):
    p = tmp_path / "ok.npy"
    d = {"pos": np.arange(3, dtype=np.float32), "rot": np.eye(3, dtype=np.float32), "names": ["a", "b"],
         "s": np.array(["0002", "0003"]), "x": np.float32(1.5), "n": None, "t": (1, 2.0, True)}
    np.save(p, d)
    out = load_npy(p).item()
    assert out["names"] == ["a", "b"] and out["t"] == (1, 2.0, True) and out["n"] is None
    np.testing.assert_array_equal(out["rot"], np.eye(3))
    assert out["rot"].dtype == np.float32 and out["x"] == np.float32(1.5)
    assert list(out["s"]) == ["0002", "0003"]
    q = tmp_path / "num.npy"
    np.save(q, np.arange(6.0).reshape(2, 3))
    np.testing.assert_array_equal(load_npy(q), np.arange(6.0).reshape(2, 3))


def test_code_in_a_pickled_npy_is_refused_and_does_not_run(tmp_path: Path):
    marker = tmp_path / "ran"
    p = tmp_path / "evil.npy"
    _evil_npy(p, marker)
    with pytest.raises(UnsafePickleError, match="posix.mkdir|os.mkdir"):
        load_npy(p)
    assert not marker.exists()


def test_activevt_split_file_with_code_fails_with_reason(tmp_path: Path):
    from t2s_data.datasets.abc import load_split_npy
    from t2s_data.errors import ConfigError

    marker = tmp_path / "ran"
    p = tmp_path / "data_split.npy"
    arr = np.empty((), dtype=object)
    arr[()] = {"test": ["a"], "x": _Payload(marker)}
    np.save(p, arr, allow_pickle=True)
    with pytest.raises(ConfigError, match="could run code"):
        load_split_npy(p)
    assert not marker.exists()


def test_activevt_ref_frame_with_code_fails_that_object(tmp_path: Path):
    from t2s_data.stages.activevt import ActiveVTDataError, _load

    marker = tmp_path / "ran"
    p = tmp_path / "0_ref_frame.npy"
    _evil_npy(p, marker)
    with pytest.raises(ActiveVTDataError, match="could run code"):
        _load(p, tmp_path, pickled=True)
    assert not marker.exists()
    good = tmp_path / "1_ref_frame.npy"
    np.save(good, {"pos": np.ones(3, np.float32), "rot": np.eye(3, dtype=np.float32)})
    assert _load(good, tmp_path, pickled=True)["pos"].tolist() == [1.0, 1.0, 1.0]


def test_torch_checkpoint_with_code_is_refused(tmp_path: Path):
    torch = pytest.importorskip("torch")
    from t2s_train.checkpoint import load_checkpoint
    from t2s_train.errors import CheckpointError

    marker = tmp_path / "ran"
    ckpt = tmp_path / "step-000000001.ckpt"
    torch.save({"model": {}, "model_config": {}, "evil": _Payload(marker)}, ckpt)
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_checkpoint(ckpt)
    assert not marker.exists()
    # the same file through plain pickle semantics would have run the payload (the test is meaningful)
    torch.load(ckpt, weights_only=False)
    assert marker.exists()
