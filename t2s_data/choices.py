"""The values of the enumerated options, in one light module (no numpy, no zarr) so that the command
lines can offer them as choices (``--mode <grasp|poke>``) without importing the stages at start-up.
The stages import their constants from here; ``choice`` makes the type of such an option."""

from __future__ import annotations

import typing
from collections.abc import Iterable

TOUCH_MODES = ("grasp", "poke")  # render-touch: ActiveVT grasps or TouchSDF pokes
SDF_DTYPES = ("float32", "float16")  # the stored T-SDF's dtype
NORMALISATIONS = ("unit-cube", "sdfusion")  # t2s_data.normalize.PRESETS
MESH_FORMATS = ("obj", "ply", "glb")  # t2s-data export / t2s-reconstruct --export-format
FRAMES = ("canonical", "sim", "source")  # frames a mesh or point cloud can be written or read in (docs/conventions.md)


def choice(values: Iterable[str]) -> typing.Any:
    """The annotation of an option taking one of ``values``: typer shows them as ``<a|b|c>`` and refuses
    others (``Literal`` of the values)."""
    return typing.Literal[tuple(values)]
