"""Importing this module compiles the MOTION table reader (:func:`dmg.io.numparse.warm`):
an index build's fork server imports it, so every worker it forks has the reader ready."""

from dmg.io import numparse

numparse.warm()
