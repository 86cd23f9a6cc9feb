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


def check_output_dir(path: str | os.PathLike, inputs=(), names=()) -> Path:
    """An output directory, checked without creating it: not a file, writable (or its
    parent is, to create it), not one of the ``inputs``, and none of the files ``names``
    it will hold is an input.  :func:`make_output_dir` creates it once the inputs have
    been read, so a refused command leaves no empty folder behind."""
    path = Path(path)
    inputs = [Path(p) for p in inputs if p is not None]
    if path.exists() and not path.is_dir():
        raise OutputError(f"--out {path} exists and is not a directory")
    for inp in inputs:
        if _same_file(path, inp):
            raise OutputError(f"--out {path} is the input {inp}")
    if path.exists():
        if not os.access(path, os.W_OK | os.X_OK):
            raise OutputError(f"output directory {path} is not writable")
    else:
        parent = path.parent
        if not parent.is_dir():
            raise OutputError(f"cannot create the output directory {path}: {parent} does not exist")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise OutputError(f"cannot create the output directory {path}: {parent} is not writable")
    for name in names:
        check_not_input(path / name, *inputs, what=f"--out {path}: {name}")
    return path


def make_output_dir(path: str | os.PathLike, inputs=()) -> Path:
    """:func:`check_output_dir`, then create the directory if it is missing."""
    path = check_output_dir(path, inputs)
    if not path.exists():
        try:
            path.mkdir()
        except OSError as err:
            raise OutputError(f"cannot create {path}: {one_line(err)}") from None
    return path


class _Signals:
    """SIGINT/SIGTERM during a write: remember the signal and end the write as interrupted.

    ``mode`` says what a signal does: ``"raise"`` raises :class:`Interrupted` at once;
    ``"defer"`` only records it while a library serialises (raising inside h5py or
    matplotlib can leave their C state half-made), a second signal then raises;
    ``"hold"`` only records it (while the temporary file is created or removed).
    The flag survives a library that catches the exception (h5py and pandas call back
    into Python from C), so the writer can still refuse to publish the file."""

    def __init__(self, mode: str = "raise"):
        self.received = None
        self.mode = mode
        self._old = {}

    def _handler(self, signum, frame):
        first = self.received is None
        if first:
            self.received = signum
        if self.mode == "raise" or (self.mode == "defer" and not first):
            raise Interrupted(signum)

    def check(self):
        """Raise :class:`Interrupted` if a signal was received (and recorded only)."""
        if self.received is not None:
            raise Interrupted(self.received)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()
        return False


def _fsync_dir(path: Path) -> None:
    """Make a rename durable (best effort: not every file system can open a directory)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, mode: int | None = None, durable: bool = True):
    """Yield a temporary path next to ``path``; on a clean exit it replaces ``path``.

    On any error or interrupt the temporary file is removed and ``path`` is left as it
    was.  Write errors (``OSError``: full disk, permissions) become
    :class:`~diffastro_bayes.errors.OutputError`; SIGINT/SIGTERM become
    :class:`~diffastro_bayes.errors.Interrupted`, also where the writer (a library)
    swallowed the ``KeyboardInterrupt`` or turned it into another exception.  Signals
    are handled from before the temporary file exists until it is gone or renamed.
    ``mode`` defaults to 0o666 less the umask (what ``open`` would give).  ``durable=False``
    skips the directory fsync (for cache entries, where a file lost in a crash is a miss)."""
    path = check_output_path(path)
    if mode is None:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    with _Signals(mode="hold") as sigs:
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        except OSError as err:
            raise OutputError(f"cannot write {path}: {one_line(err)}") from None
        tmp = Path(tmp)
        try:
            os.close(fd)
            sigs.mode = "raise"
            sigs.check()
            yield tmp
            sigs.mode = "hold"
            sigs.check()  # a library swallowed the interrupt: do not publish
            os.chmod(tmp, mode)
            os.replace(tmp, path)
        except BaseException as err:
            sigs.mode = "hold"  # no second interrupt while the temporary file is removed
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            if sigs.received is not None and not isinstance(err, Interrupted):
                raise Interrupted(sigs.received) from None
            if isinstance(err, OSError):
                raise OutputError(f"cannot write {path}: {one_line(err)} (nothing written; any existing "
                                  "file is unchanged)") from None
            raise
        if durable:
            _fsync_dir(path.parent)
    sigs.check()  # a signal during the rename: the file is complete, the command still stops


def serialise(make):
    """Call ``make()`` (a library serialising an output in memory) with SIGINT/SIGTERM
    deferred until it returns, then raise :class:`Interrupted` if one came (a second
    signal interrupts at once)."""
    with _Signals(mode="defer") as sigs:
        try:
            out = make()
        except BaseException:
            if sigs.received is not None:
                raise Interrupted(sigs.received) from None
            raise
    sigs.check()
    return out


def write_bytes(path: str | os.PathLike, data, durable: bool = True) -> Path:
    """Write bytes (or a memoryview, or a function returning them: see :func:`serialise`)
    atomically, with plain ``os.write`` calls; ``durable=False``: no fsync (a cache entry)."""
    path = check_output_path(path)
    owned = callable(data)
    if owned:
        data = serialise(data)
    try:
        with atomic_output(path, durable=durable) as tmp:
            _write_all(tmp, data, durable)
    finally:
        if owned and isinstance(data, memoryview):
            data.release()  # xarray returns a view of its BytesIO: release it before the BytesIO goes
    return path


def _write_all(tmp: Path, data, durable: bool = True) -> None:
    """``data`` into ``tmp`` by plain ``os.write`` calls.  Every memoryview is released on
    the way out, also on an error: a view still held by a traceback when the interpreter
    exits can outlive the BytesIO it exports (a crash, rc 139, after the error line)."""
    fd = os.open(tmp, os.O_WRONLY | os.O_TRUNC)
    try:
        with memoryview(data) as mv, mv.cast("B") as view:
            off = 0
            while off < len(view):
                with view[off: off + (1 << 24)] as chunk:
                    off += os.write(fd, chunk)
        if durable:
            os.fsync(fd)
    finally:
        os.close(fd)


def write_text(path: str | os.PathLike, text) -> Path:
    """Write a text file (UTF-8; ``text`` may be a function returning it) atomically."""
    return write_bytes(path, lambda: (text() if callable(text) else text).encode("utf-8"))


def write_csv(path: str | os.PathLike, df) -> Path:
    """Write a pandas DataFrame as CSV (no index) atomically."""
    return write_text(path, lambda: df.to_csv(index=False))


def write_figure(path: str | os.PathLike, fig, **savefig_kw) -> Path:
    """Render a matplotlib figure (or anything with ``savefig(file, format=...)``) in
    memory and write it atomically; the format is the path's suffix (default png)."""
    import io as _io

    fmt = Path(path).suffix.lstrip(".").lower() or "png"

    def render():
        buf = _io.BytesIO()
        fig.savefig(buf, format=fmt, **savefig_kw)
        return buf.getbuffer()

    return write_bytes(path, render)
