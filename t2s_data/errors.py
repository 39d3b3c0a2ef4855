"""Typed errors of the data pipeline; caught and printed only at the CLI boundary."""


class T2SError(Exception):
    """Base class: a problem the user can fix (message says what and how)."""


class ConfigError(T2SError):
    """A stage was asked for something impossible (bad option, missing input)."""


class DatasetError(T2SError):
    """A data set root is missing or does not have the expected layout."""


class StoreError(T2SError):
    """A store cannot be opened, created or resumed."""


class MeshError(T2SError):
    """One object's mesh cannot be used; fails that object only."""
