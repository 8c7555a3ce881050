"""The dataset errors, in a leaf module so that the cache (paths, locks) and the file format can
both raise them without importing each other."""

from __future__ import annotations


class DatasetError(RuntimeError):
    """A dataset file that cannot be used: missing, corrupted, truncated or of another version."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """No dataset at the expected place; the message names the command that makes it."""


class DatasetLockedError(DatasetError):
    """Another process is writing this dataset (it holds the dataset's lock)."""
