"""The motion database: clips as one array per attribute, their labels, the kNN index, and the
file it persists to. Import from here: ``from dmg.index import Database``.

Modules: ``store`` (the arrays and clip lookups), ``build`` (file discovery and the parallel
ingest), ``knn`` (PCA + kd-tree queries), ``labels`` (clip labels and label filters),
``fileformat`` (the index file and the cache policy), ``database`` (:class:`Database`, the
facade over them).
"""

from dmg.index.database import Database
from dmg.index.errors import DatabaseError
from dmg.index.labels import clip_labels
from dmg.motion.roles import leg_length

__all__ = ["Database", "DatabaseError", "clip_labels", "leg_length"]
