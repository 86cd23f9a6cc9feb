"""The one writer (``io.atomic``) under hostile conditions, in subprocesses.

Each test runs a child Python (bounded by a timeout) that writes through ``io.atomic``,
mostly as ``diffastro simulate`` on the tiny card, with ``os.write`` on the hidden
temporary file (``.NAME.*.tmp``) patched to be slow, to fail with ENOSPC, to raise, or
to swallow a KeyboardInterrupt.  Afterwards: the right exit status, one stderr line,
no temporary file, and a pre-existing target unchanged byte for byte.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from conftest import TINY_SET

TIMEOUT = 240  # seconds for one child (JAX import + tiny simulation take ~10 s)

# patches os.write for file descriptors open on a hidden temporary file of io.atomic
PRELUDE = textwrap.dedent('''
    import errno, os, signal, sys, time
    MODE = os.environ["ATOMIC_TEST_MODE"]
    _write = os.write

    def _is_tmp(fd):
        try:
            name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
        except OSError:
            return False
        return name.startswith(".") and name.endswith(".tmp")

    def write(fd, data):
        if not _is_tmp(fd):
            return _write(fd, data)
        if MODE == "slow":  # a write that takes long enough to be interrupted
            time.sleep(0.2)
            return _write(fd, data[:4096])
        if MODE == "enospc":
            _write(fd, data[:4096])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if MODE == "boom":
            _write(fd, data[:4096])
            raise RuntimeError("boom in the writer")
        if MODE == "swallow":  # a library that catches the KeyboardInterrupt itself
            os.kill(os.getpid(), signal.SIGINT)
            try:
                time.sleep(1.0)
            except KeyboardInterrupt:
                pass
            return _write(fd, data)
        if MODE == "convert":  # ... or turns it into another exception
            os.kill(os.getpid(), signal.SIGINT)
            try:
                time.sleep(1.0)
            except KeyboardInterrupt:
                raise RuntimeError("library error after an interrupt") from None
        return _write(fd, data)

    os.write = write
''')

CLI = PRELUDE + textwrap.dedent('''
    from diffastro_bayes.cli.main import main
    sys.exit(main(sys.argv[1:]))
''')

OLD = b"a pre-existing output that must survive\n" * 100


def _child(script, args, mode, **kw):
    env = {**os.environ, "ATOMIC_TEST_MODE": mode}
    return subprocess.Popen([sys.executable, "-c", script, *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _tmp_files(folder: Path):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp"))


def _stderr_lines(err: str):
    return [line for line in err.splitlines() if line.strip()]


def _target(folder: Path) -> Path:
    target = folder / "sim.nc"
    target.write_bytes(OLD)
    return target


def _simulate(target, mode):
    return _child(CLI, ["simulate", *TINY_SET, "--out", str(target)], mode)


def _finish(proc):
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"child did not finish in {TIMEOUT} s; stderr: {err[-2000:]}")
    return proc.returncode, out, err


def _signal_when_tmp_appears(proc, folder, signum):
    t0 = time.monotonic()
    while not _tmp_files(folder):
        if proc.poll() is not None:
            _, err = proc.communicate()
            pytest.fail(f"child ended (rc {proc.returncode}) before writing; stderr: {err[-2000:]}")
        if time.monotonic() - t0 > TIMEOUT:
            proc.kill()
            pytest.fail("no temporary file appeared")
        time.sleep(0.02)
    time.sleep(0.1)  # inside the (slowed) write loop
    proc.send_signal(signum)


def _assert_clean(folder, target, err):
    assert _tmp_files(folder) == [], "temporary file left behind"
    assert target.read_bytes() == OLD, "the existing target changed"
    assert "Traceback" not in err, err
    lines = _stderr_lines(err)
    assert len(lines) == 1, err


@pytest.mark.parametrize("signum, status, text", [(signal.SIGTERM, 143, "interrupted (SIGTERM)"),
                                                   (signal.SIGINT, 130, "interrupted")])
def test_signal_during_write_leaves_nothing(tmp_path, signum, status, text):
    target = _target(tmp_path)
    proc = _simulate(target, "slow")
    _signal_when_tmp_appears(proc, tmp_path, signum)
    rc, out, err = _finish(proc)
    assert rc == status, (rc, err)
    assert "simulated" not in out + err  # the success message goes to stderr (logging)
    _assert_clean(tmp_path, target, err)
    assert text in err


def test_enospc_inside_the_write(tmp_path):
    target = _target(tmp_path)
    rc, out, err = _finish(_simulate(target, "enospc"))
    assert rc == 2, (rc, err)
    assert rc != 139
    _assert_clean(tmp_path, target, err)
    assert "No space left on device" in err and err.startswith("diffastro simulate: error:"), err


def _mount_tmpfs(folder: Path, size="1m"):
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return "not root or no mount(8)"
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True,
                       text=True, timeout=30)
    return None if r.returncode == 0 else f"mount -t tmpfs refused here: {r.stderr.strip() or r.returncode}"


def test_full_disk_tmpfs(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    why = _mount_tmpfs(disk, size="64k")
    if why:
        pytest.skip(why)
    try:
        target = _target(disk)
        # the tiny card's simulation (~260 kB; the card of the other children, whose compiled
        # programs are in the session's cache) does not fit in 64 kB
        rc, _, err = _finish(_simulate(target, "none"))
        assert rc == 2, (rc, err)
        _assert_clean(disk, target, err)
        assert "No space left on device" in err, err
    finally:
        subprocess.run(["umount", str(disk)], timeout=30)


def test_exception_in_the_writer(tmp_path):
    """A bug inside the writer: its traceback (exit 1), but no success and nothing left."""
    target = _target(tmp_path)
    rc, out, err = _finish(_simulate(target, "boom"))
    assert rc == 1, (rc, err)
    assert "boom in the writer" in err and "simulated" not in out + err + err  # the success message goes to stderr (logging)
    assert _tmp_files(tmp_path) == [] and target.read_bytes() == OLD


@pytest.mark.parametrize("mode", ["swallow", "convert"])
def test_swallowed_interrupt_is_not_success(tmp_path, mode):
    """The writer catches the KeyboardInterrupt after the handler ran (and returns, or
    raises something else): the received flag still ends the command as interrupted."""
    target = _target(tmp_path)
    rc, out, err = _finish(_simulate(target, mode))
    assert rc == 130, (rc, err)
    assert "simulated" not in out + err  # the success message goes to stderr (logging)
    _assert_clean(tmp_path, target, err)


# --- io.atomic directly (no JAX: fast) -------------------------------------------------------

DIRECT = PRELUDE + textwrap.dedent('''
    from diffastro_bayes import errors, io
    what, path = sys.argv[1], sys.argv[2]
    try:
        if what == "tree":  # a big synthetic DataTree through io.write_tree
            import numpy as np, xarray as xr
            ds = xr.Dataset({"x": ("n", np.arange(2_000_000, dtype=float))})
            io.write_tree(xr.DataTree.from_dict({"/": ds}), path)
        elif what == "serialise":  # SIGINT while a library serialises: deferred, then Interrupted
            def make():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.2)
                return b"data"
            io.write_bytes(path, make)
        elif what == "callback":  # an exception in the writer callback of atomic_output
            with io.atomic_output(path) as tmp:
                open(tmp, "wb").write(b"partial")
                raise ValueError("writer failed")
    except errors.Interrupted as e:
        print(f"interrupted {e.signum}", file=sys.stderr); sys.exit(128 + e.signum)
    except errors.OutputError as e:
        print(f"error: {e}", file=sys.stderr); sys.exit(2)
    except ValueError as e:
        print(f"ValueError {e}", file=sys.stderr); sys.exit(3)
    print("written")
''')


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_during_write_tree_of_a_big_tree(tmp_path, signum):
    target = _target(tmp_path)
    proc = _child(DIRECT, ["tree", str(target)], "slow")
    _signal_when_tmp_appears(proc, tmp_path, signum)
    rc, out, err = _finish(proc)
    assert rc == 128 + signum, (rc, err)
    _assert_clean(tmp_path, target, err)
    assert "written" not in out


def test_enospc_in_write_tree(tmp_path):
    target = _target(tmp_path)
    rc, out, err = _finish(_child(DIRECT, ["tree", str(target)], "enospc"))
    assert rc == 2, (rc, err)
    _assert_clean(tmp_path, target, err)
    assert "No space left on device" in err


@pytest.mark.parametrize("what, status", [("serialise", 130), ("callback", 3)])
def test_interrupted_serialisation_and_failing_callback(tmp_path, what, status):
    target = _target(tmp_path)
    rc, out, err = _finish(_child(DIRECT, [what, str(target)], "none"))
    assert rc == status, (rc, err)
    _assert_clean(tmp_path, target, err)
    assert "written" not in out


def test_clean_write_replaces_the_target(tmp_path):
    target = _target(tmp_path)
    rc, out, err = _finish(_child(DIRECT, ["tree", str(target)], "none"))
    assert rc == 0 and "written" in out, err
    assert _tmp_files(tmp_path) == [] and target.read_bytes() != OLD
    assert oct(target.stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m
