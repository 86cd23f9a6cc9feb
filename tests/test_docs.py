"""The README's Python example runs as written, and every benchmark script still
imports and explains itself (they are run by hand, so nothing else would notice).

Each runs in a child Python, all of them started side by side when the module begins
(:func:`children`), so that they share the machine's cores while the test process waits."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = sorted(p.name for p in (ROOT / "benchmarks").glob("bench_*.py"))
TIMEOUT_S = 600

README_RUNNER = """
import sys
for i, code in enumerate(sys.argv[1:]):
    exec(compile(code, f"README.md (python block {i + 1})", "exec"), {})  # each block in a fresh namespace
"""


def _warning_flags():
    """``-W`` options for a child: the suite's own warning filters (pyproject), so that a
    warning in the README example fails it as it would in this process."""
    ini = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    return [f"-W{f}" for f in ini.get("filterwarnings", [])]


def _readme_blocks():
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.DOTALL)


@pytest.fixture(scope="module")
def children(tmp_path_factory):
    """{"readme": (proc, folder), script: (proc, None)}: the README's python blocks in one
    child (cwd: a fresh folder), ``benchmarks/SCRIPT --help`` in one each."""
    folder = tmp_path_factory.mktemp("readme")
    procs = {"readme": (subprocess.Popen([sys.executable, *_warning_flags(), "-c", README_RUNNER, *_readme_blocks()], cwd=folder,
                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True), folder)}
    for script in SCRIPTS:
        procs[script] = (subprocess.Popen([sys.executable, str(ROOT / "benchmarks" / script), "--help"],
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True), None)
    yield procs
    for proc, _ in procs.values():
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def _finish(proc):
    try:
        return proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"did not finish in {TIMEOUT_S} s: {proc.communicate()[1][-2000:]}")


def test_readme_python_example_runs(children):
    assert _readme_blocks(), "README.md has no python example"
    proc, folder = children["readme"]
    _, err = _finish(proc)
    assert proc.returncode == 0, err[-3000:]
    assert (folder / "fit.nc").stat().st_size > 0


@pytest.mark.parametrize("script", SCRIPTS)
def test_benchmark_help(script, children):
    proc, _ = children[script]
    out, err = _finish(proc)
    assert proc.returncode == 0, err[-2000:]
    assert "usage:" in out
