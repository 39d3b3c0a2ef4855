"""Reading pickled ``.npy`` files without running code from them.

ActiveVT ships dicts saved with ``np.save`` (``data_split.npy``, ``*_ref_frame.npy``); ``np.load(...,
allow_pickle=True)`` would run whatever the pickle asks for. ``load_npy`` reads the ``.npy`` header
itself and unpickles an object array with an unpickler that resolves only numpy's array
reconstruction functions: plain containers (dict, list, tuple, str, numbers, None, bool), numpy
arrays and numpy scalars load; any other global (``os.system``, ``builtins.eval``, a class …) is
refused with ``UnsafePickleError`` before it is called.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np

#: (module, name) pairs an object-array pickle may name: numpy's own array/scalar reconstruction
SAFE_GLOBALS = frozenset(
    (mod, name)
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray")
    for name in ("_reconstruct", "scalar")
) | {("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict")}


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global outside SAFE_GLOBALS (it could run code); nothing was called."""


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in SAFE_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(f"refused to load {module}.{name} (only plain containers and numpy arrays are allowed)")


def restricted_loads(data: bytes):
    return _RestrictedUnpickler(io.BytesIO(data)).load()


def load_npy(path: Path):
    """The array of a ``.npy`` file; an object array is unpickled with the restricted unpickler.

    Raises ``UnsafePickleError`` for a pickle that names anything else, ``ValueError`` / ``EOFError``
    / ``pickle.UnpicklingError`` for a damaged file (as ``np.load`` does)."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:  # pragma: no cover - read_magic accepts only these
            raise ValueError(f"unsupported .npy version {version}")
        if not dtype.hasobject:
            f.seek(0)
            return np.load(f, allow_pickle=False)
        payload = f.read()
    arr = restricted_loads(payload)
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"the pickle holds a {type(arr).__name__}, not an array")
    return arr
