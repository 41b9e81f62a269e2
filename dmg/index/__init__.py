"""The motion database: clips as one array per attribute, their labels, the kNN index, and the
file it persists to. Import from here: ``from dmg.index import Database``."""

from dmg.index.database import Database, DatabaseError, clip_labels, leg_length

__all__ = ["Database", "DatabaseError", "clip_labels", "leg_length"]
