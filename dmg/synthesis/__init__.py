"""Synthesis: keys -> search -> graph -> blend -> refine -> stream.

- :mod:`~dmg.synthesis.request`: the request model (keyframes, options, limits, validation);
- :mod:`~dmg.synthesis.keys`: keys files and keys lifted from a clip;
- :mod:`~dmg.synthesis.search`: the bidirectional tree search of one pair;
- :mod:`~dmg.synthesis.graph`: the trees and their connections;
- :mod:`~dmg.synthesis.blend`: splicing and time warping the chosen path;
- :mod:`~dmg.synthesis.refine`: foot-skate cleanup;
- :mod:`~dmg.synthesis.stream`: the per-pair generator that puts them together.
"""

from dmg.synthesis.request import (
    ExplicitPose,
    Keyframe,
    Placement,
    RequestError,
    SynthesisOptions,
    validate,
)
from dmg.synthesis.stream import Segment, concatenate, synthesize

__all__ = [
    "ExplicitPose",
    "Keyframe",
    "Placement",
    "RequestError",
    "Segment",
    "SynthesisOptions",
    "concatenate",
    "synthesize",
    "validate",
]
