"""The one error type of the index layer."""

from __future__ import annotations


class DatabaseError(ValueError):
    """The database cannot be built or loaded (mixed skeletons, no files, corrupt index)."""
