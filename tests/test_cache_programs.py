"""The on-disk store of traced programs (``io.programs``): a later process loads a program
instead of tracing the Python function, and any entry it cannot trust is traced again.

A "new process" is a fresh :class:`programs.CachedJit` of the same function (its in-memory
table empty); whether the Python function was traced is counted by a side effect in its
body, which runs only while JAX traces it.  References: ``jax.jit`` of the same function.
"""

from __future__ import annotations

import pickle
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffastro_bayes.io import programs

TRACED: list = []


class Pair(NamedTuple):
    a: jax.Array
    b: jax.Array


def _make_body():
    """A new function object each time (JAX's in-process trace cache is per function
    object), with the same module, name and line: as in a new process."""
    def body(n, p: Pair, x, scale=1.0):
        TRACED.append(n)
        s = p.b @ p.b.T
        return {"s": jnp.cumsum(p.a * x) + n, "t": Pair(s * scale, jnp.linalg.cholesky(s + 4 * jnp.eye(3)))}
    return body


def _fresh():
    return programs.CachedJit(_make_body(), static_argnames=("n",))


def _ref():
    return jax.jit(_make_body(), static_argnames=("n",))


ARGS = (2, Pair(jnp.linspace(0.0, 1.0, 5), jnp.arange(9.0).reshape(3, 3)), 3.0)


def _same(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # bit for bit
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)


@pytest.fixture
def store(tmp_path):
    with programs.persistent(tmp_path / "programs") as folder:
        yield folder


def test_second_process_loads_the_program_without_tracing(store):
    ref = _ref()(*ARGS, scale=0.5)
    TRACED.clear()
    out = _fresh()(*ARGS, scale=0.5)
    assert TRACED, "the first call traces"
    assert len(list(store.glob("*" + programs.SUFFIX))) == 1
    _same(out, ref)
    TRACED.clear()
    again = _fresh()(*ARGS, scale=0.5)  # a new process: the entry on disk
    assert TRACED == [], "the stored program was traced again"
    _same(again, ref)
    # another static value or another shape is another program
    _fresh()(3, *ARGS[1:], scale=0.5)
    _fresh()(ARGS[0], Pair(jnp.ones(4), ARGS[1].b), 3.0, scale=0.5)
    assert len(list(store.glob("*" + programs.SUFFIX))) == 3


def test_corrupt_or_stale_entry_is_traced_again(store):
    ref = _ref()(*ARGS)
    _fresh()(*ARGS)
    (entry,) = store.glob("*" + programs.SUFFIX)
    good = entry.read_bytes()
    bad = {"truncated": good[: len(good) // 2], "garbage": b"not a pickle",
           "stale key": pickle.dumps((programs.FORMAT, "another function's key", [], pickle.loads(good)[3])),
           "old format": pickle.dumps((programs.FORMAT - 1, *pickle.loads(good)[1:]))}
    for what, data in bad.items():
        entry.write_bytes(data)
        TRACED.clear()
        out = _fresh()(*ARGS)
        assert TRACED, f"a {what} entry was used"
        _same(out, ref)
        assert entry.read_bytes() != data, f"the {what} entry was not replaced"
        TRACED.clear()
        _fresh()(*ARGS)
        assert TRACED == [], f"the entry rewritten after the {what} one is not used"


def test_changed_package_source_is_a_new_entry(store, monkeypatch):
    _fresh()(*ARGS)
    monkeypatch.setattr(programs, "_SOURCE_HASH", ["edited"])
    TRACED.clear()
    _fresh()(*ARGS)
    assert TRACED, "a program of the old source was used"
    assert len(list(store.glob("*" + programs.SUFFIX))) == 2


def test_off_and_under_transformations_it_is_jax_jit(tmp_path, store):
    ref = _ref()
    with programs.persistent(None):
        _same(_fresh()(*ARGS), ref(*ARGS))
    assert not list(store.glob("*"))
    # under vmap the arguments are tracers: jax.jit's own path, nothing stored
    xs = jnp.array([1.0, 2.0])
    f = _fresh()
    out = jax.vmap(lambda x: f(ARGS[0], ARGS[1], x)["s"])(xs)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(jax.vmap(lambda x: ref(ARGS[0], ARGS[1], x)["s"])(xs)))
    assert not list(store.glob("*"))


def test_store_sits_beside_jax_cache_and_the_cli_turns_it_on(monkeypatch, capsys):
    monkeypatch.delenv(programs.PROGRAMS_ENV, raising=False)
    folder = jax.config.jax_compilation_cache_dir
    if not jax.config.jax_enable_compilation_cache or not folder:
        assert programs.programs_dir() is None
    else:
        assert str(programs.programs_dir()) == str(folder).rstrip("/") + "-programs"
    with programs.persistent() as f:
        assert f == programs.programs_dir()
    assert programs._STATE["dir"] is None  # off again after the block
    monkeypatch.setenv(programs.PROGRAMS_ENV, "0")
    assert programs.programs_dir() is None
    # a command runs with the store on (DIFFASTRO_JAX_PROGRAMS unset), and off after it
    monkeypatch.delenv(programs.PROGRAMS_ENV)
    import importlib

    from diffastro_bayes.cli import summary

    main = importlib.import_module("diffastro_bayes.cli.main")

    seen = []
    monkeypatch.setattr(summary, "cmd_summary", lambda args: seen.append(programs._STATE["dir"]))
    assert main.main(["summary", "fit.nc"]) == 0
    assert seen == [programs.programs_dir()] and programs._STATE["dir"] is None
