"""Clip labels: where they come from (Bandai ``.json`` + ``cfg/`` files, or file and folder
names) and filtering clips by them.

A clip's labels are a ``{key: value}`` dict of strings; a filter is ``{key: [allowed
values]}`` and a clip matches when, for every key, its value is one of the allowed ones.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Mapping, Sequence
from collections.abc import Set as AbstractSet
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

# Bandai Namco file stems: dataset-<N>_<content>_<style>_<take>; the cfg label files list
# "dataset-<N>_<label>" per line. The one place that knows the naming.
_BANDAI_PREFIX = re.compile(r"^dataset-\d+_")
_BANDAI_STEM = re.compile(r"^dataset-\d+_([^_]+)_([^_]+)_\d+$")

# Content and style label lists of a Bandai folder, or None where there is no cfg/.
BandaiCfg = tuple[list[str], list[str]] | None
# A label filter as a hashable, order-independent key (None: no filter).
FilterKey = tuple[tuple[str, tuple[str, ...]], ...] | None


def bandai_label_list(path: Path) -> list[str]:
    """Labels of a Bandai ``cfg/*_label.txt`` file, one per line, ``dataset-N_`` prefix cut."""
    return [_BANDAI_PREFIX.sub("", x.strip()) for x in path.read_text().splitlines()]


def bandai_stem_labels(stem: str) -> dict[str, str]:
    """``{"content", "style"}`` from a Bandai file stem, ``{}`` if it is not one."""
    m = _BANDAI_STEM.match(stem)
    return {"content": m.group(1), "style": m.group(2)} if m else {}


def _bandai_cfg(path: Path) -> BandaiCfg:
    """The content and style label lists of the nearest ``cfg/`` above ``path``."""
    for d in path.parents:
        c, s = d / "cfg" / "content_label.txt", d / "cfg" / "style_label.txt"
        if c.is_file() and s.is_file():
            return bandai_label_list(c), bandai_label_list(s)
        if d == d.parent:
            break
    return None


def clip_labels(
    path: str | os.PathLike[str], cfg_cache: dict[str, BandaiCfg] | None = None
) -> dict[str, str]:
    """Labels of a clip from the Bandai ``.json`` + ``cfg/`` labels, or its file/folder names.

    Bandai: ``dataset-N_{content}_{style}_{take}.bvh`` with ``{"content": i, "style": j}``
    beside it. Elsewhere: ``folder`` (parent folder name) and ``name`` (file stem).
    cfg_cache: per-folder cfg lists, shared over the clips of one build. (``os.path``
    rather than ``Path``: a build calls it for every clip, and Path objects cost more than
    reading the small label file.)
    """
    path = os.fspath(path)
    folder, stem = os.path.dirname(path), os.path.splitext(os.path.basename(path))[0]
    labels = {"folder": os.path.basename(folder)}
    js = os.path.splitext(path)[0] + ".json"
    try:
        with open(js, "rb") as f:
            text = f.read()
    except OSError:  # no label file beside it
        text = None
    if text is not None:
        try:
            idx = json.loads(text)
            if cfg_cache is not None and folder in cfg_cache:
                cfg = cfg_cache[folder]
            else:
                cfg = _bandai_cfg(Path(path))
                if cfg_cache is not None:
                    cfg_cache[folder] = cfg
            if cfg is not None:
                labels["content"] = cfg[0][int(idx["content"])]
                labels["style"] = cfg[1][int(idx["style"])]
        except (ValueError, KeyError, IndexError, TypeError) as e:
            log.warning("%s: ignoring unreadable labels (%s)", js, e)
    if "content" not in labels:
        labels.update(bandai_stem_labels(stem))
    return labels


def matches(
    labels: Mapping[str, str], select: Mapping[str, Sequence[str] | AbstractSet[str]]
) -> bool:
    """True when ``labels`` has, for every key of ``select``, one of its allowed values."""
    return all(labels.get(k) in v for k, v in select.items())


def label_values(clip_labels: Sequence[Mapping[str, str]]) -> dict[str, list[str]]:
    """Every label key of ``clip_labels`` with its sorted distinct values, keys sorted."""
    out: dict[str, set[str]] = {}
    for lab in clip_labels:
        for k, v in lab.items():
            out.setdefault(k, set()).add(v)
    return {k: sorted(v) for k, v in sorted(out.items())}


def clip_mask(
    clip_labels: Sequence[Mapping[str, str]],
    known: Mapping[str, Sequence[str]],
    select: Mapping[str, Sequence[str]],
) -> NDArray[np.bool_]:
    """``(C,) bool``: clips matching ``select``. ``KeyError`` naming the key or value when the
    filter asks for one not in ``known`` (a typo would otherwise silently match nothing)."""
    for key, values in select.items():
        if key not in known:
            raise KeyError(f"unknown label {key!r}; labels: {', '.join(known)}")
        bad = [v for v in values if v not in known[key]]
        if bad:
            raise KeyError(f"unknown value(s) {bad} for label {key!r}")
    allowed = {k: set(v) for k, v in select.items()}
    ok: NDArray[np.bool_] = np.array([matches(lab, allowed) for lab in clip_labels], np.bool_)
    return ok.reshape(-1)


def filter_key(select: Mapping[str, Sequence[str]] | None) -> FilterKey:
    """A hashable, order-independent key of a filter (None for no filter), for caches."""
    if not select:
        return None
    return tuple(sorted((k, tuple(sorted(v))) for k, v in select.items()))
