"""Scalar easing curves shared by blending, foot cleanup and key repair."""

from __future__ import annotations

from typing import TypeVar

import numpy as np

T = TypeVar("T", float, np.ndarray)


def smoothstep(t: T) -> T:
    """``3t^2 - 2t^3`` for ``t`` in [0, 1] (clipped): a fade with zero slope at both ends, so a
    blend or correction starts and stops without a kink (a linear fade kinks the path)."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)
