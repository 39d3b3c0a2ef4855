"""Typed errors of training and evaluation; caught and printed only at the CLI boundary.

They derive from t2s_data.errors so one `except T2SError` at a CLI catches both packages' errors.
"""

from t2s_data.errors import ConfigError, StoreError, T2SError


class CheckpointError(T2SError):
    """A checkpoint is missing, unreadable, or does not fit the store it is used with."""


__all__ = ["T2SError", "ConfigError", "StoreError", "CheckpointError"]
