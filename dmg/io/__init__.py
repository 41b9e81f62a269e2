"""Motion file readers and writers; :func:`load_motion` picks one by extension."""

from __future__ import annotations

import os
from pathlib import Path

# usd imports only its siblings (atomic, errors), never this package, so there is no cycle;
# it loads pxr (usd-core) lazily on first use, so importing it here costs nothing.
from dmg.io.asfamc import read_amc
from dmg.io.bvh import read_bvh, write_bvh
from dmg.io.errors import MotionFormatError
from dmg.io.usd import read_usd, write_usd
from dmg.motion.skeleton import Motion

__all__ = ["MotionFormatError", "load_motion", "read_bvh", "save_motion", "write_bvh"]

MOTION_SUFFIXES = (".bvh", ".amc", ".usd", ".usda", ".usdc")


def load_motion(path: str | os.PathLike[str], **kwargs: object) -> Motion:
    """Read any supported motion file (BVH, ASF/AMC, UsdSkel).

    For ``.amc`` the skeleton is the ``.asf`` in the same folder (the only one, or the one
    whose name is the subject prefix of the ``.amc``), unless ``asf=`` is given.
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".bvh":
        return read_bvh(path, **kwargs)  # type: ignore[arg-type]
    if suffix == ".amc":
        return read_amc(path, **kwargs)  # type: ignore[arg-type]
    if suffix in (".usd", ".usda", ".usdc"):
        return read_usd(path, **kwargs)  # type: ignore[arg-type]
    raise MotionFormatError(path, 0, f"unsupported motion file type {suffix!r}")


def save_motion(path: str | os.PathLike[str], motion: Motion, **kwargs: object) -> None:
    """Write BVH or UsdSkel (``.usda``/``.usdc``/``.usd``) by extension, atomically."""
    suffix = Path(path).suffix.lower()
    if suffix == ".bvh":
        write_bvh(path, motion, **kwargs)  # type: ignore[arg-type]
    elif suffix in (".usd", ".usda", ".usdc"):
        write_usd(path, motion, **kwargs)  # type: ignore[arg-type]
    else:
        raise ValueError(f"cannot write motion files of type {suffix!r} (use .bvh, .usda, .usdc)")
