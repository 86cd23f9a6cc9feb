"""The one writer of every output file: atomic, interrupt-safe, never over an input.

Every output (netCDF trees, CSV and text tables, figures, catalogues) is written by
:func:`atomic_output`: the content goes to a temporary file in the target directory,
which replaces the target with ``os.replace`` only once it is complete.  So

* a failed write (full disk, permission, an exception in the writer) leaves no
  partial file, no temporary file, and an existing output unchanged;
* SIGINT and SIGTERM during a write remove the temporary file and end the command as
  interrupted (:class:`~diffastro_bayes.errors.Interrupted`, exit status 130 / 143 on
  the command line), even where a C library swallowed the ``KeyboardInterrupt``;
* the output path is checked before the work (:func:`check_output_path`,
  :func:`check_outputs`), and no output may be one of the command's inputs (compared
  by resolved path and by inode).

netCDF trees are serialised in memory first and then written with plain ``os.write``
calls, so a full disk is an ``OSError`` from Python, not an error inside HDF5 (which
left half-closed HDF5 objects behind that crashed the interpreter at exit).
"""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
import threading
from pathlib import Path

from diffastro_bayes.errors import Interrupted, OutputError


def one_line(err: BaseException) -> str:
    """An exception as one line: ``Class: message``."""
    msg = " ".join(str(err).split())
    return f"{err.__class__.__name__}: {msg}" if msg else err.__class__.__name__


def check_output_path(path: str | os.PathLike) -> Path:
    """Refuse an output path that cannot be written, before any work is done."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path} is a directory, not an output file")
    parent = path.parent
    if not parent.exists():
        raise OutputError(f"output directory {parent} does not exist")
    if not parent.is_dir():
        raise OutputError(f"{parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"output directory {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK) and not os.access(parent, os.W_OK):
        raise OutputError(f"{path} is not writable")
    return path


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_not_input(out: str | os.PathLike, *inputs: str | os.PathLike | None, what: str = "--out") -> None:
    """Refuse an output that is one of the inputs (same resolved path or same inode)."""
    out = Path(out)
    for inp in inputs:
        if inp is None:
            continue
        if _same_file(out, Path(inp)):
            raise OutputError(f"{what} {out} would overwrite the input {inp}; choose another output file")


def check_outputs(outputs: dict, inputs=()) -> None:
    """Check every output path (``{option: path}``, ``None`` entries skipped) before any
    work: writable, not a directory, not an input, not given twice."""
    seen = {}
    for opt, path in outputs.items():
        if path is None:
            continue
        check_output_path(path)
        check_not_input(path, *inputs, what=opt)
        key = Path(path).resolve()
        if key in seen:
            raise OutputError(f"{opt} and {seen[key]} name the same file {path}")
        seen[key] = opt


def check_output_dir(path: str | os.PathLike, inputs=()) -> Path:
    """An output directory: created if missing (its parent must exist), must not be a
    file or contain... an input is fine inside it, but it must not *be* an input."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path} exists and is not a directory")
    if not path.exists():
        if not path.parent.is_dir():
            raise OutputError(f"cannot create {path}: {path.parent} does not exist")
        try:
            path.mkdir()
        except OSError as err:
            raise OutputError(f"cannot create {path}: {one_line(err)}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"output directory {path} is not writable")
    for inp in inputs:
        if inp is not None and _same_file(path, Path(inp)):
            raise OutputError(f"output directory {path} is the input {inp}")
    return path


class _Signals:
    """SIGINT/SIGTERM during a write: remember the signal and raise :class:`Interrupted`.

    The flag survives a library that catches the exception (h5py and pandas call back
    into Python from C), so the writer can still refuse to publish the file."""

    def __init__(self):
        self.received = None
        self._old = {}

    def _handler(self, signum, frame):
        self.received = signum
        raise Interrupted(signum)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, mode: int | None = None):
    """Yield a temporary path next to ``path``; on a clean exit it replaces ``path``.

    On any error or interrupt the temporary file is removed and ``path`` is left as it
    was.  Write errors become :class:`~diffastro_bayes.errors.OutputError`.  ``mode``
    defaults to 0o666 less the umask (what ``open`` would give)."""
    path = check_output_path(path)
    if mode is None:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise OutputError(f"cannot write {path}: {one_line(err)}") from None
    os.close(fd)
    tmp = Path(tmp)
    sigs = _Signals()
    try:
        with sigs:
            yield tmp
            if sigs.received is not None:  # a library swallowed the interrupt
                raise Interrupted(sigs.received)
            os.chmod(tmp, mode)
            os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"cannot write {path}: {one_line(err)} (nothing written; any existing "
                          "file is unchanged)") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: str | os.PathLike, data) -> Path:
    """Write bytes (or a memoryview) atomically."""
    with atomic_output(path) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_TRUNC)
        try:
            view = memoryview(data).cast("B")
            while view:
                n = os.write(fd, view[: 1 << 24])
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a text file (UTF-8) atomically."""
    return write_bytes(path, text.encode("utf-8"))


def write_csv(path: str | os.PathLike, df) -> Path:
    """Write a pandas DataFrame as CSV (no index) atomically."""
    return write_text(path, df.to_csv(index=False))
