"""Fuzzing in the default run: each fuzz target of ``bench/fuzz.py`` (BVH, ASF and AMC
readers, the index header, the wire's request conversion) over mutations of a seed corpus
built from the shared data, driven by hypothesis for a fraction of a second each.

Any exception other than the project's clean errors fails. ``python bench/fuzz.py`` runs the
same targets for minutes (outcome-guided); crashes found there become cases here."""

from __future__ import annotations

import importlib.util
import logging
import random
import sys
from pathlib import Path
from types import ModuleType

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dmg.io.asfamc import parse_asf, read_amc
from dmg.io.errors import MotionFormatError

_BENCH = Path(__file__).resolve().parents[1] / "bench" / "fuzz.py"


def _load_bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("dmg_bench_fuzz", _BENCH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


fz = _load_bench()


@pytest.fixture(scope="module")
def targets(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    if not (shared_data / "bandai-namco-1" / "data").is_dir() or not (
        shared_data / "cmu-asfamc" / "02"
    ).is_dir():
        pytest.skip("shared data missing")
    return {t.name: t for t in fz.build_targets(shared_data, tmp_path_factory.mktemp("fuzz"))}


@pytest.mark.parametrize("name", ["bvh", "asf", "amc", "index", "wire"])
@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), ops=st.integers(1, 6), pick=st.integers(0, 7))
def test_fuzz_target_raises_only_clean_errors(targets, name, seed, ops, pick) -> None:  # type: ignore[no-untyped-def]
    if name not in targets:
        pytest.skip(f"no {name} target (grpc missing?)")
    t = targets[name]
    data = fz.mutate(t.seeds[pick % len(t.seeds)], random.Random(seed), ops)
    logging.disable(logging.WARNING)
    try:
        sig, err = fz.outcome(t, data)
    finally:
        logging.disable(logging.NOTSET)
    if err is not None:
        raise err


def test_short_outcome_guided_run_finds_no_traceback(targets) -> None:  # type: ignore[no-untyped-def]
    logging.disable(logging.WARNING)
    try:
        for t in targets.values():
            rep = fz.fuzz(t, inputs=150, seconds=0.4, seed=1, out=None)
            assert not rep.failures, rep.failures[0]
            assert rep.inputs > 0 and rep.outcomes > 1
    finally:
        logging.disable(logging.NOTSET)


# ---- crashes found by bench/fuzz.py, kept as cases ------------------------------------------


def test_amc_superscript_digit_frame_line(shared_data: Path, tmp_path: Path) -> None:
    # "²".isdigit() is True but int("²") raises: was a ValueError traceback.
    asf = shared_data / "cmu-asfamc" / "02" / "02.asf"
    if not asf.is_file():
        pytest.skip("CMU data missing")
    p = tmp_path / "x.amc"
    p.write_text(":DEGREES\n1\nroot 0 0 0 0 0 0\n\u00b2\nroot 0 0 0 0 0 0\n", encoding="utf-8")
    with pytest.raises(MotionFormatError):
        read_amc(p, parse_asf(asf))
