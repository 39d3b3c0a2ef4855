"""Store locations: local folders (Path) and fsspec URLs (str), told apart without importing zarr, so
that the lowest layers (t2s_data.layout, t2s_data.store) share them without an import cycle."""

from __future__ import annotations

from pathlib import Path
from typing import Union

StoreLocation = Union[Path, str]


def is_url(location: StoreLocation) -> bool:
    """True for an fsspec URL (``scheme://…``, chained ``a::b://…`` too); a Path is never one."""
    return isinstance(location, str) and "://" in location


def url_protocols(url: str) -> list[str]:
    """The protocols of a URL, outermost first: ``simplecache::s3://b/x`` -> ['simplecache', 's3']."""
    return [part.split("://", 1)[0] for part in url.split("::")]
