"""Importing this module compiles the index build's kernels (the MOTION reader
:mod:`dmg.io.numparse`, forward kinematics in :mod:`dmg.index.build` and the contacts in
:mod:`dmg.motion.contacts`): a build's fork server imports it, so every worker it forks has
them ready."""

from dmg.index import build

build.warm()
