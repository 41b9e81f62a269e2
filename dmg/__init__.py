"""Dynamic Motion Graphs in-betweening: the core library.

The public API, importable from here::

    from dmg import Database, Keyframe, SynthesisOptions, synthesize, concatenate, save_motion

Layers (``ARCHITECTURE.md``): :mod:`dmg.motion` -> :mod:`dmg.io` -> :mod:`dmg.index` ->
:mod:`dmg.synthesis` -> :mod:`dmg.evaluation`. Names load on first use, so ``import dmg``
stays cheap and importing one layer does not pull in the ones above it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_API = {
    "Skeleton": "dmg.motion.skeleton",
    "Motion": "dmg.motion.skeleton",
    "MotionFormatError": "dmg.io",
    "load_motion": "dmg.io",
    "save_motion": "dmg.io",
    "Database": "dmg.index",
    "DatabaseError": "dmg.index",
    "Keyframe": "dmg.synthesis",
    "Placement": "dmg.synthesis",
    "ExplicitPose": "dmg.synthesis",
    "SynthesisOptions": "dmg.synthesis",
    "RequestError": "dmg.synthesis",
    "Segment": "dmg.synthesis",
    "synthesize": "dmg.synthesis",
    "concatenate": "dmg.synthesis",
    "PairDiagnostics": "dmg.synthesis.diagnostics",
}

__all__ = [
    "Database",
    "DatabaseError",
    "ExplicitPose",
    "Keyframe",
    "Motion",
    "MotionFormatError",
    "PairDiagnostics",
    "Placement",
    "RequestError",
    "Segment",
    "Skeleton",
    "SynthesisOptions",
    "concatenate",
    "load_motion",
    "save_motion",
    "synthesize",
]

if TYPE_CHECKING:
    from dmg.index import Database, DatabaseError
    from dmg.io import MotionFormatError, load_motion, save_motion
    from dmg.motion.skeleton import Motion, Skeleton
    from dmg.synthesis import (
        ExplicitPose,
        Keyframe,
        Placement,
        RequestError,
        Segment,
        SynthesisOptions,
        concatenate,
        synthesize,
    )
    from dmg.synthesis.diagnostics import PairDiagnostics


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'dmg' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_API])
