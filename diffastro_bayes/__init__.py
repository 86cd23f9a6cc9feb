"""diffastro_bayes: Bayesian differential astrometry for Gaia-like EPSL observations.

Importing the package switches JAX to float64 (``jax_enable_x64``): field angles of
~1000 arcsec measured to 1 micro-arcsecond need ~1e-9 relative precision, which
float32 (~1e-7) cannot give.  Where JAX is not imported yet this is done through the
``JAX_ENABLE_X64`` environment variable that JAX reads when it is imported (so that the
command line's ``--help`` need not load JAX); where it is, through ``jax.config``.

It also turns on JAX's persistent compilation cache, so that a repeated command (the
same card and sizes in a new process) loads its compiled programs from disk instead of
compiling them again (:func:`configure_jax_cache`): the folder is
``$XDG_CACHE_HOME/diffastro_bayes/jax`` (``~/.cache/diffastro_bayes/jax``), every
program that took at least :data:`JAX_CACHE_MIN_COMPILE_S` to compile is kept.  Opt out
with ``DIFFASTRO_JAX_CACHE=0`` (or ``diffastro --no-jax-cache``); a folder path in
``DIFFASTRO_JAX_CACHE`` is used instead of the default one.  A cache folder set for JAX
itself (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is never overridden.  The
folder may be deleted at any time (it only grows; entries are keyed by JAX version,
program and shapes).

Layers, bottom to top (each imports only from those below it; ``tests/test_layout.py``
checks it): ``errors``; ``physics``; ``io``; ``memory``; ``cards``; ``simulate``; ``plate``;
``solver``; ``infer`` (the only numpyro importer); ``analysis``; ``report`` (the only
matplotlib importer); ``cli``.  See ``docs/design.md``.
"""

from __future__ import annotations

import logging
import os
import sys

__version__ = "0.1.0"

if "jax" in sys.modules:
    sys.modules["jax"].config.update("jax_enable_x64", True)
else:
    os.environ["JAX_ENABLE_X64"] = "1"

JAX_CACHE_ENV = "DIFFASTRO_JAX_CACHE"
"""Environment variable: ``0`` (or ``false``, ``no``, ``off``) turns the persistent
compilation cache off, ``1`` (or unset) uses the default folder, anything else is the
folder to use."""
JAX_CACHE_MIN_COMPILE_S = 0.0
"""Programs that took at least this long to compile [s] are written to the cache (JAX's
own default, 1 s, would skip the many small jitted functions of a solve, whose compile
times add up to most of a short command's run time)."""
_OURS: dict = {}  # the settings this module made (so that only they are undone)


def jax_cache_dir(environ=None) -> str | None:
    """The compilation cache folder diffastro uses (``None``: off), from
    ``DIFFASTRO_JAX_CACHE`` and ``XDG_CACHE_HOME`` (default ``~/.cache``)."""
    env = os.environ if environ is None else environ
    value = env.get(JAX_CACHE_ENV, "").strip()
    if value.lower() in ("0", "false", "no", "off"):
        return None
    if value and value.lower() not in ("1", "true", "yes", "on"):
        return os.path.abspath(os.path.expanduser(value))
    base = env.get("XDG_CACHE_HOME", "").strip() or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "diffastro_bayes", "jax")


def cache_folder_usable(folder: str) -> bool:
    """Whether ``folder`` can hold the cache: it is, or can be made, a writable folder
    (probed by making it; what the probe made is removed again, so nothing is left behind
    when the cache is then turned off)."""
    path = os.path.abspath(folder)
    made, p = [], path
    while not os.path.exists(p) and os.path.dirname(p) != p:
        made.append(p)  # deepest first
        p = os.path.dirname(p)
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return False
    ok = os.path.isdir(path) and os.access(path, os.W_OK | os.X_OK)
    for d in made:
        try:
            os.rmdir(d)
        except OSError:
            break
    return ok


def configure_jax_cache(enabled: bool = True) -> str | None:
    """Turn JAX's persistent compilation cache on (in :func:`jax_cache_dir`) or off.

    Before JAX is imported this sets the environment variables JAX reads at import
    (``JAX_COMPILATION_CACHE_DIR``, ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS``;
    ``JAX_ENABLE_COMPILATION_CACHE=false`` to turn it off), afterwards ``jax.config``.
    A cache folder the user set for JAX is kept (and used); ``enabled=False`` (the
    command line's ``--no-jax-cache``) turns the cache off whoever set it.  Returns the
    folder in use, or ``None``."""
    jax = sys.modules.get("jax")
    folder = jax_cache_dir() if enabled else None
    if folder is not None and not cache_folder_usable(folder):
        # one line instead of a JAX warning per program; the commands run without the cache
        logging.getLogger(__name__).warning(
            "the compilation cache folder %s cannot be written: running without the cache (set %s to another folder, or to 0)", folder, JAX_CACHE_ENV)
        folder, enabled = None, False
    if jax is None:
        for key in list(_OURS):  # undo only what this function set earlier
            if os.environ.get(key) == _OURS.pop(key):
                del os.environ[key]
        settings = {}
        if not enabled:
            settings["JAX_ENABLE_COMPILATION_CACHE"] = "false"
        elif "JAX_COMPILATION_CACHE_DIR" in os.environ:  # the user's own folder
            return os.environ["JAX_COMPILATION_CACHE_DIR"]
        elif folder is not None:
            settings["JAX_COMPILATION_CACHE_DIR"] = folder
            settings["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(JAX_CACHE_MIN_COMPILE_S)
        for key, value in settings.items():
            if key not in os.environ:
                os.environ[key] = _OURS[key] = value
        return folder
    cfg = jax.config
    if not enabled:
        cfg.update("jax_enable_compilation_cache", False)
        return None
    current = cfg.jax_compilation_cache_dir
    if current and current != _OURS.get("config"):
        return current  # the user's own folder
    if folder is None and current:  # opted out after this module set its folder
        cfg.update("jax_compilation_cache_dir", None)
        del _OURS["config"]
    if folder is not None:
        cfg.update("jax_compilation_cache_dir", folder)
        if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
            cfg.update("jax_persistent_cache_min_compile_time_secs", JAX_CACHE_MIN_COMPILE_S)
        _OURS["config"] = folder
    return folder


configure_jax_cache()

__all__ = ["__version__", "cache_folder_usable", "configure_jax_cache", "jax_cache_dir"]
