"""``diffastro``: simulate Gaia-like EPSL observations and solve the overlapping-frame
plate model, from the shell.  Every command is a thin layer over the Python API.

Units on the command line: magnitudes in G, angles in micro-arcseconds (written "µas"
everywhere a person reads it; "uas" only in names such as ``tol_uas`` and CSV columns)
in printed tables; files store internal units (rad, day) with a ``units`` attribute.

Each command lives in a module of this package with an ``add_cli(subparsers)``; only the
module of the command being run is imported, so ``diffastro --help`` does not load JAX.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import threading

COMMANDS = {
    "simulate": ("pipeline", "simulate observations for a card"),
    "solve": ("pipeline", "fit the plate model to an observation file"),
    "run": ("pipeline", "simulate + MAP solve + stability summary"),
    "report": ("report", "stability table, paper-style figures and index.html for fit files"),
    "paper": ("report", "run the paper's experiments and compare with its findings"),
    "summary": ("summary", "posterior per block in µas, mas/yr, mas; export RA/Dec/pm as an astropy table"),
    "forecast": ("forecast", "Fisher forecast of posterior sd and stability for a card (no fit)"),
    "sensitivity": ("sensitivity", "power-scaling prior/likelihood sensitivity of a fit; prior-scale sweeps"),
    "sweep": ("sweep", "many seeds or prior settings through one vmapped MAP (optionally on Dask)"),
    "sbc": ("sbc", "simulation-based calibration of the posterior"),
    "targets": ("targets", "reconstructed target-star positions and proper motions of a fit, with the frame's uncertainty"),
}
"""Command -> (module of ``diffastro_bayes.cli``, one-line help shown by ``diffastro --help``)."""

logger = logging.getLogger("diffastro_bayes")
"""The package's logger: the CLI gives it one stderr handler, at INFO (``-v``: DEBUG,
``-q``: WARNING, ``-qq``: ERROR).  Messages about the run (what was written, timings,
notes) go there; a command's results (its tables) go to stdout."""


class DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` shows each option's default, unless its help already names one or the
    default is empty (None, False: a flag or "from the card")."""

    def _get_help_string(self, action):
        text = action.help or ""
        empty = action.default is None or action.default is False or action.default is argparse.SUPPRESS
        if "default" in text.lower() or empty or isinstance(action, (argparse._VersionAction, argparse._CountAction)):
            return text
        return super()._get_help_string(action)


class _StderrHandler(logging.StreamHandler):
    """A handler that writes to the current ``sys.stderr`` (also when a test replaces it)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


_HANDLER = _StderrHandler()
_HANDLER.setFormatter(logging.Formatter("%(message)s"))


def configure_logging(verbose: int = 0, quiet: int = 0) -> None:
    """The package logger's level from ``-v``/``-q`` counts (INFO by default)."""
    level = {-2: logging.ERROR, -1: logging.WARNING, 0: logging.INFO}.get(max(verbose - quiet, -2), logging.DEBUG)
    logger.setLevel(level)
    if _HANDLER not in logger.handlers:
        logger.addHandler(_HANDLER)
    logger.propagate = False


def add_common_options(parser) -> None:
    """``-v/--verbose`` and ``-q/--quiet`` (repeatable) on a command."""
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more messages (debug level); repeatable")
    parser.add_argument("-q", "--quiet", action="count", default=0,
                        help="fewer messages: no progress bars or notes (-qq: errors only)")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("diffastro_bayes")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
        return "unknown"


class _LazyVersion(argparse._VersionAction):
    """``--version``: the installed version, looked up only when asked for
    (``importlib.metadata`` takes 0.1-0.5 s, which every command paid when building its parser)."""

    def __call__(self, parser, namespace, values, option_string=None):
        self.version = f"diffastro {_version()}"
        super().__call__(parser, namespace, values, option_string)


def _command_in(argv) -> str | None:
    for a in argv:
        if not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def build_parser(command: str | None = "*") -> argparse.ArgumentParser:
    """The parser; ``command`` names the one whose options are built (``"*"``: all)."""
    p = argparse.ArgumentParser(
        prog="diffastro",
        description="Bayesian differential astrometry of Gaia-like EPSL observations around the North "
                    "Ecliptic Pole (Abbas et al. 2017): simulate, solve the overlapping-frame plate model, report.",
        epilog="Cards: a path to a TOML file or the name of a shipped card (default, full_g16, perfect_g13, ...). "
               "Any card entry can be overridden with --set key=value (e.g. --set scan.n_transits=4). "
               "Every command takes -v (more messages) and -q (no progress bars or notes; -qq: errors only); messages "
               "go to stderr, results to stdout. 'diffastro COMMAND --help' explains each command and shows its "
               "defaults.")
    p.add_argument("--version", action=_LazyVersion, help="show the version and exit")
    p.add_argument("--no-jax-cache", action="store_true",
                   help="do not use JAX's persistent compilation cache nor the compiled programs kept beside it "
                        "(default: on, in $XDG_CACHE_HOME/diffastro_bayes/jax and jax-programs, or "
                        "~/.cache/diffastro_bayes/..., so that a repeated command skips tracing and compiling; "
                        "DIFFASTRO_JAX_CACHE=0 turns both off, DIFFASTRO_JAX_CACHE=FOLDER moves them)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules = sorted({m for m, _ in COMMANDS.values()}) if command == "*" else (
        [COMMANDS[command][0]] if command in COMMANDS else [])
    for m in modules:
        importlib.import_module(f"diffastro_bayes.cli.{m}").add_cli(sub)
    for sp in sub.choices.values():  # also after the command: diffastro solve ... --no-jax-cache
        sp.formatter_class = DefaultsFormatter
        add_common_options(sp)
        sp.add_argument("--no-jax-cache", action="store_true", default=argparse.SUPPRESS,
                        help="do not use JAX's persistent compilation cache nor its compiled programs (see "
                             "diffastro --help)")
    for name, (_, help_) in COMMANDS.items():
        if name not in sub.choices:
            sub.add_parser(name, help=help_, add_help=False)
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command_in(argv))
    args = parser.parse_args(argv)
    configure_logging(args.verbose, args.quiet)
    if args.no_jax_cache:  # before any command imports JAX
        import diffastro_bayes

        diffastro_bayes.configure_jax_cache(False)
    from diffastro_bayes import errors

    def on_sigterm(signum, frame):  # SIGTERM ends a command like Ctrl-C: outputs cleaned up, status 143
        raise errors.Interrupted(signum)

    old_term = None
    if threading.current_thread() is threading.main_thread():
        old_term = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        from diffastro_bayes.io import programs

        with programs.persistent():  # compiled programs kept across commands (off with the JAX cache)
            args.func(args)  # warnings keep Python's default filters (no forced "default" action)
    except errors.USER_ERRORS as err:
        logger.error(f"diffastro {args.command}: error: {err}")
        return 2
    except KeyboardInterrupt as err:
        signum = getattr(err, "signum", 2)
        logger.error("diffastro: interrupted" + (" (SIGTERM)" if signum == 15 else ""))
        return 128 + signum
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
