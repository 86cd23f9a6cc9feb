"""Compiled programs kept across processes: a ``jax.jit`` that a repeated command does not trace.

JAX's persistent compilation cache (:func:`diffastro_bayes.configure_jax_cache`) skips
compiling in a repeated command, but JAX still traces every function and lowers it to
StableHLO to find its cache entry: seconds of a warm ``diffastro solve``.  :func:`jit`
is ``jax.jit`` plus, while :func:`persistent` is on (the command line turns it on for
each command), a store of the traced and lowered programs (``jax.export``, serialised
StableHLO), one file per program in :func:`programs_dir`, beside JAX's cache folder; a
later process deserialises the program instead of tracing the Python function, and its
compiled executable still comes from JAX's cache.  A call looks its program up by

- the function (module, qualified name and first line) and its static arguments (``repr``),
- the structure (pytree) and the abstract values (shape, dtype, weak type) of the others,
- the JAX, jaxlib and NumPy versions, the float64 switch and a few other JAX settings
  that change a program, the device, and a hash of this package's source files,

so that any change to the package, JAX or the shapes makes a new entry.  Every file
records its full key and is checked against it (and its input structure against the
call's) when loaded; an entry that cannot be read, is stale or does not match, or whose
program refuses the arguments, is ignored (logged at debug level) and the function is
traced and compiled as ``jax.jit`` would.  Off (the default in the Python API, and with
``DIFFASTRO_JAX_CACHE=0`` / ``--no-jax-cache``), :func:`jit` is ``jax.jit`` with a wrapper
call.  Calls under a JAX transformation (tracers among the arguments) always go to
``jax.jit``.  Files are written through :mod:`diffastro_bayes.io.atomic` (not fsynced:
a damaged entry is only a cache miss).  The folder may be deleted at any time.

Known limit: a program is keyed by the package's source, not by module globals changed
at run time; with the store on, a monkeypatched constant read while tracing is not seen
by a program loaded from disk (the in-process ``jax.jit`` cache has the same limit within
a process).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import inspect
import logging
import os
import pickle
from pathlib import Path

import jax

from diffastro_bayes.io.atomic import write_bytes

logger = logging.getLogger(__name__)

FORMAT = 1
"""Version of the entry files' layout (part of every key)."""
SUFFIX = ".jexe"

PROGRAMS_ENV = "DIFFASTRO_JAX_PROGRAMS"
"""Environment variable: ``0`` (``false``, ``no``, ``off``) keeps the programs off while
JAX's compilation cache stays on (the test suite sets it: its commands trace as before)."""

_STATE = {"dir": None}  # the folder while the store is on, else None
_SOURCE_HASH: list = []


def programs_dir() -> Path | None:
    """The folder of the store: ``<JAX's compilation cache folder>-programs`` (default
    ``~/.cache/diffastro_bayes/jax-programs``); ``None`` when JAX's cache is off or
    :data:`PROGRAMS_ENV` is ``0``."""
    cfg = jax.config
    if not cfg.jax_enable_compilation_cache or not cfg.jax_compilation_cache_dir:
        return None
    if os.environ.get(PROGRAMS_ENV, "").strip().lower() in ("0", "false", "no", "off"):
        return None
    return Path(str(cfg.jax_compilation_cache_dir).rstrip("/\\") + "-programs")


@contextlib.contextmanager
def persistent(folder: str | os.PathLike | None = "auto"):
    """Keep compiled programs on disk while the block runs (``folder``: default
    :func:`programs_dir`; ``None``: off)."""
    old = _STATE["dir"]
    _STATE["dir"] = programs_dir() if folder == "auto" else (Path(folder) if folder is not None else None)
    try:
        yield _STATE["dir"]
    finally:
        _STATE["dir"] = old


def source_hash() -> str:
    """SHA-256 of every ``.py`` file of the package (names and contents), once per process."""
    if not _SOURCE_HASH:
        root = Path(__file__).resolve().parent.parent
        h = hashlib.sha256()
        for p in sorted(root.rglob("*.py")):
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
        _SOURCE_HASH.append(h.hexdigest())
    return _SOURCE_HASH[0]


def _environment() -> str:
    import jaxlib
    import numpy as np

    cfg = jax.config
    dev = jax.devices()[0]
    return (f"format {FORMAT}; jax {jax.__version__}; jaxlib {jaxlib.__version__}; numpy {np.__version__}; "
            f"x64 {cfg.jax_enable_x64}; matmul {cfg.jax_default_matmul_precision}; "
            f"promotion {cfg.jax_numpy_dtype_promotion}; {dev.platform} {dev.device_kind} "
            f"{dev.client.platform_version}; source {source_hash()}")


class _Plain:
    """Marker: this key runs through ``jax.jit`` (not serialisable, or refused)."""


class CachedJit:
    """``jax.jit(fun, static_argnums, static_argnames)`` with the on-disk store (see
    the module).  Attributes (``lower``, ``trace``, ...) are the ``jax.jit`` object's."""

    def __init__(self, fun, static_argnums=None, static_argnames=None):
        self._fun = fun
        self._jitted = jax.jit(fun, static_argnums=static_argnums, static_argnames=static_argnames)
        static_argnums = () if static_argnums is None else static_argnums
        static_argnames = () if static_argnames is None else static_argnames
        functools.update_wrapper(self, fun)
        params = list(inspect.signature(fun).parameters)
        nums = {static_argnums} if isinstance(static_argnums, int) else set(static_argnums)
        names = {static_argnames} if isinstance(static_argnames, str) else set(static_argnames)
        self._static_pos = frozenset(nums | {params.index(n) for n in names if n in params})
        self._static_names = frozenset(names | {params[i] for i in nums if i < len(params)})
        code = getattr(fun, "__code__", None)
        self._name = (f"{getattr(fun, '__module__', None)}.{getattr(fun, '__qualname__', repr(fun))}"
                      f":{getattr(code, 'co_firstlineno', '')}")
        self._loaded: dict = {}

    def __getattr__(self, name):
        return getattr(self._jitted, name)

    def __get__(self, obj, objtype=None):  # pragma: no cover - not used as a method
        return self if obj is None else functools.partial(self, obj)

    def __call__(self, *args, **kwargs):
        if _STATE["dir"] is None:
            return self._jitted(*args, **kwargs)
        dyn_args = tuple(a for i, a in enumerate(args) if i not in self._static_pos)
        dyn_kwargs = {k: v for k, v in kwargs.items() if k not in self._static_names}
        static = tuple(a for i, a in enumerate(args) if i in self._static_pos) + tuple(
            sorted((k, v) for k, v in kwargs.items() if k in self._static_names))
        leaves, tree = jax.tree_util.tree_flatten((dyn_args, dyn_kwargs))
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self._jitted(*args, **kwargs)
        try:
            key = (static, tree, tuple(jax.typeof(x) for x in leaves))
            hash(key)
        except TypeError:  # not an array-like leaf, or an unhashable static argument: jax.jit decides
            return self._jitted(*args, **kwargs)
        compiled = self._loaded.get(key)
        if compiled is None:
            compiled = self._loaded[key] = self._load_or_compile(key, args, kwargs)
        if compiled is _Plain:
            return self._jitted(*args, **kwargs)
        try:
            return compiled(*dyn_args, **dyn_kwargs)
        except TypeError as err:  # the executable refuses these arguments: never use it again
            logger.debug("program %s refused its arguments (%s): traced instead", self._name, err)
            self._loaded[key] = _Plain
            return self._jitted(*args, **kwargs)

    def key_text(self, key) -> str:
        static, tree, avals = key
        return f"{self._name}; static {static!r}; tree {tree}; avals {avals}; {_environment()}"

    def _load_or_compile(self, key, args, kwargs):
        folder = _STATE["dir"]
        text = self.key_text(key)
        if " at 0x" in text:  # a static argument without a stable repr: no file
            return _Plain
        path = folder / (hashlib.sha256(text.encode()).hexdigest()[:40] + SUFFIX)
        exp = None
        if path.is_file():
            try:
                exp = _read_entry(path, text, key[1])
            except Exception as err:  # noqa: BLE001  (a damaged, foreign or stale file: trace again)
                logger.debug("program cache entry %s not used (%s: %s)", path.name, type(err).__name__, err)
        if exp is None:
            try:
                exp = jax.export.export(self._jitted)(*args, **kwargs)
                classes = _register(exp.in_tree) | _register(exp.out_tree)
            except Exception as err:  # noqa: BLE001  (not exportable: jax.jit as it is)
                logger.debug("program %s not exportable (%s: %s)", self._name, type(err).__name__, err)
                return _Plain
            try:
                entry = pickle.dumps((FORMAT, text, sorted(classes), bytes(exp.serialize())),
                                     protocol=pickle.HIGHEST_PROTOCOL)
                folder.mkdir(parents=True, exist_ok=True)
                write_bytes(path, entry, durable=False)
            except Exception as err:  # noqa: BLE001  (not serialisable or not writable: this process only)
                logger.debug("program %s not stored (%s: %s)", self._name, type(err).__name__, err)
        return jax.jit(exp.call)  # traces one call of the exported module, compiles (JAX's cache) once


def _register(tree) -> set:
    """Register every NamedTuple class in a pytree structure for ``jax.export``
    serialisation; returns their (module, qualified name)."""
    found, todo = set(), [tree]
    while todo:
        t = todo.pop()
        data = t.node_data()
        cls = data[0] if data is not None else None
        if isinstance(cls, type) and issubclass(cls, tuple) and hasattr(cls, "_fields"):
            found.add((cls.__module__, cls.__qualname__))
            _register_class(cls)
        todo.extend(t.children())
    return found


_REGISTERED: set = set()


def _register_class(cls) -> None:
    if cls not in _REGISTERED:
        jax.export.register_namedtuple_serialization(cls, serialized_name=f"{cls.__module__}.{cls.__qualname__}")
        _REGISTERED.add(cls)


def _read_entry(path: Path, text: str, in_tree):
    """The ``jax.export.Exported`` of an entry file, after checking its format, its full
    key and its input structure (``ValueError`` if any differs)."""
    import importlib

    fmt, stored_text, classes, blob = pickle.loads(path.read_bytes())
    if fmt != FORMAT or stored_text != text:
        raise ValueError("stale entry: its key differs")
    for module, qualname in classes:
        obj = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
        _register_class(obj)
    exp = jax.export.deserialize(bytearray(blob))
    if exp.in_tree != in_tree:
        raise ValueError("stale entry: its input structure differs")
    return exp


def jit(fun=None, *, static_argnums=None, static_argnames=None):
    """``jax.jit`` whose compiled program a later process can load instead of tracing it
    again (while :func:`persistent` is on); usable as ``@jit`` or ``@jit(static_argnames=...)``."""
    if fun is None:
        return functools.partial(jit, static_argnums=static_argnums, static_argnames=static_argnames)
    return CachedJit(fun, static_argnums, static_argnames)
