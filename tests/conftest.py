"""Shared fixtures: one tiny, one small and one default-size simulation per test session."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

# JAX's persistent compilation cache (diffastro_bayes turns it on): never the user's own
# ~/.cache during the tests, but a folder of this session (subprocesses inherit it)
_JAX_CACHE = tempfile.mkdtemp(prefix="diffastro-test-jax-cache-")
os.environ["DIFFASTRO_JAX_CACHE"] = _JAX_CACHE
atexit.register(shutil.rmtree, _JAX_CACHE, True)
# the CLI's store of traced programs (io/programs.py) stays off: commands trace as before
# (tests/test_cache_programs.py turns it on where it is tested)
os.environ.setdefault("DIFFASTRO_JAX_PROGRAMS", "0")

import jax  # noqa: E402
import pytest

import diffastro_bayes  # noqa: E402, F401  (switches JAX to float64)
from diffastro_bayes import cards, simulate  # noqa: E402
from diffastro_bayes.infer import fit  # noqa: E402

OLD_OBS = {"model": "all_2d"}
"""``observations`` of the shared small and tiny cards: every AF window 2-D, no Sky Mapper (the
observation model before issue 12), so that the machinery tests keep their references; the
default observation model ("gaia": 1-D faint AF windows + SM AC) is tested on tiny cards in
tests/test_sky_mapper.py and on the default card by the tests that load it."""

SMALL = {"scan": {"n_transits": 4}, "scenario": {"gmag_max": 15.0}, "observations": OLD_OBS}
"""A reduced full-model scenario: 4 transits (32 frames), G < 15 (~150 stars)."""


TINY = {"scan": {"n_transits": 4, "n_columns": 4}, "scenario": {"gmag_max": 14.0}, "observations": OLD_OBS}
"""The smallest full-model scenario: 4 transits x 4 columns (16 frames), G < 14 (~95
stars), for validation, fuzzing and sweeps."""
TINY_SET = ["--set", "scan.n_transits=4", "--set", "scan.n_columns=4", "--set", "scenario.gmag_max=14.0",
            "--set", "observations.model=all_2d"]
"""The same as ``diffastro`` command-line overrides."""


def must_not_run(what: str, why: str = "the refusal should come before any work"):
    """A stand-in for ``what`` that fails the test if it is called."""
    def f(*a, **k):
        raise AssertionError(f"{what} was called: {why}")
    return f


@pytest.fixture(scope="session", autouse=True)
def _x64():
    assert jax.config.jax_enable_x64
    yield


@pytest.fixture(scope="session")
def small_card():
    return cards.card_from_dict(SMALL)


@pytest.fixture(scope="session")
def small_sim(small_card):
    return simulate.simulate(small_card, seed=3)


@pytest.fixture(scope="session")
def small_map(small_sim, small_card):
    return fit.solve_map(small_sim, small_card)


@pytest.fixture(scope="session")
def tiny_card():
    return cards.card_from_dict(TINY)


@pytest.fixture(scope="session")
def tiny_sim(tiny_card):
    """Seed 0; tests copy it before changing anything."""
    return simulate.simulate(tiny_card, seed=0)


@pytest.fixture(scope="session")
def tiny_map(tiny_sim, tiny_card):
    """The MAP fit of :func:`tiny_sim` (a ``MapResult``; shared: do not change it)."""
    return fit.solve_map(tiny_sim, tiny_card)


@pytest.fixture(scope="session")
def default_card():
    return cards.load_card("default")


@pytest.fixture(scope="session")
def default_sim(default_card):
    return simulate.simulate(default_card, seed=1)
