"""Importing this module compiles the index build's kernels (the MOTION reader
:mod:`dmg.io.numparse` and forward kinematics in :mod:`dmg.index.build`): a build's fork
server imports it, so every worker it forks has them ready."""

from dmg.index import build
from dmg.io import numparse

numparse.warm()
build.warm()
