"""The notebooks in notebooks/ execute at reduced size, and each .ipynb is the jupytext
pairing of its reviewed .py (percent format) with outputs stripped.

Size: ``DIFFASTRO_NB_SMALL=1`` (G < 14, 4 transits, one short NUTS chain).  The
quickstart writes its simulation into ``DIFFASTRO_NB_CACHE`` and the posterior and prior
notebooks read it, so the three share one simulation; JAX's persistent compilation cache (a
directory of this test session) lets the kernels reuse each other's compiled programs.

The four executions are independent kernels, each in a child process (:data:`RUNNER`), so
two run side by side (:data:`PARALLEL`) while the test process waits: target_stars starts
with the quickstart, the two that read the quickstart's simulation after it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import jupytext  # the test extra installs these: a missing one is an error, not a skip
import nbclient  # noqa: F401  (the children use it)
import nbformat
import pytest

NB_DIR = Path(__file__).resolve().parent.parent / "notebooks"
ORDER = ["quickstart", "posterior_uncertainty", "prior_sensitivity", "target_stars"]
AFTER = {"posterior_uncertainty": "quickstart", "prior_sensitivity": "quickstart"}
"""Notebooks that read what another one writes (the quickstart's simulation) start when it has finished."""
TIMEOUT_S = 600
PARALLEL = int(os.environ.get("DIFFASTRO_TEST_NB_PARALLEL", "2"))
"""Kernels at a time (``DIFFASTRO_TEST_NB_PARALLEL``; 1: one after another): two for a
2-core machine; more only oversubscribe it (each JAX process runs its own thread pools)."""
EXPECTED_TEXT = {
    # what each notebook must print: its key results, not just "no error"
    "quickstart": ["Gauss-Newton iterations", "std(residual / sigma): AL", "stability_uas",
                   "measured vs forecast residual std [µas]:", "z mean"],
    "posterior_uncertainty": ["MAP: ", " constraints", "nuts/laplace"],
    "prior_sensitivity": ["groups in the fit file:", "log_likelihood", "stability |std - sigma| per G bin",
                          "largest change of any stability value [µas]:"],
    "target_stars": ["reference stars, 1 target", "the frame adds", "orbit posterior:", "period "],
}


def _code(nb):
    return [c.source.strip() for c in nb.cells if c.cell_type == "code"]


@pytest.mark.parametrize("name", ORDER)
def test_notebook_is_paired_and_stripped(name):
    py, ipynb = NB_DIR / f"{name}.py", NB_DIR / f"{name}.ipynb"
    assert py.exists() and ipynb.exists(), f"{name}: both the .py and the paired .ipynb must exist"
    nb = nbformat.read(ipynb, as_version=4)
    from_py = jupytext.read(py)
    assert _code(nb) == _code(from_py), f"{name}.ipynb is out of date: run 'jupytext --sync notebooks/{name}.py'"
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.get("outputs"), f"{name}.ipynb holds outputs: strip them"
            assert cell.get("execution_count") is None, f"{name}.ipynb holds execution counts"


RUNNER = """
import sys
import nbclient, nbformat
src, dst, cwd, timeout = sys.argv[1:]
nb = nbformat.read(src, as_version=4)
try:
    nbclient.NotebookClient(nb, timeout=int(timeout), kernel_name="python3",
                            resources={"metadata": {"path": cwd}}).execute()
finally:
    nbformat.write(nb, dst)  # the outputs so far, also after a failing cell
"""
"""Executes one notebook in a child process; a failing cell's traceback (CellExecutionError)
goes to its stderr."""


class _Runs:
    """The notebook executions of this module: at most :data:`PARALLEL` at a time, each
    started as soon as what it reads exists."""

    def __init__(self, env, tmp, wanted):
        self.env, self.tmp, self.wanted, self.procs = env, tmp, wanted, {}

    def _start_ready(self):
        for name in self.wanted:
            if sum(p.poll() is None for p in self.procs.values()) >= PARALLEL:
                return
            dep = AFTER.get(name) if AFTER.get(name) in self.wanted else None
            if name not in self.procs and (dep is None or (dep in self.procs and self.procs[dep].poll() is not None)):
                cwd = self.tmp / name
                cwd.mkdir()
                with open(self.tmp / f"{name}.err", "w") as err:
                    self.procs[name] = subprocess.Popen(
                        [sys.executable, "-c", RUNNER, str(NB_DIR / f"{name}.ipynb"), str(self.tmp / f"{name}.ipynb"),
                         str(cwd), str(TIMEOUT_S)], env=self.env, stdout=subprocess.DEVNULL, stderr=err)

    def result(self, name):
        """The executed notebook ``name`` (waits for it; fails the test if a cell failed)."""
        t0 = time.monotonic()
        while name not in self.procs or self.procs[name].poll() is None:
            self._start_ready()
            if time.monotonic() - t0 > 2 * TIMEOUT_S:
                pytest.fail(f"{name} did not finish in {2 * TIMEOUT_S} s")
            time.sleep(0.2)
        self._start_ready()
        err = (self.tmp / f"{name}.err").read_text()
        assert self.procs[name].returncode == 0, f"{name} failed:\n{err[-5000:]}"
        return nbformat.read(self.tmp / f"{name}.ipynb", as_version=4)

    def close(self):
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def runs(tmp_path_factory, request):
    cache = tmp_path_factory.mktemp("nb_cache")
    env = {**os.environ, "DIFFASTRO_NB_SMALL": "1", "DIFFASTRO_NB_CACHE": str(cache),
           "MPLBACKEND": "module://matplotlib_inline.backend_inline",  # figures become image outputs
           "JAX_COMPILATION_CACHE_DIR": str(tmp_path_factory.mktemp("jax_cache")),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}
    # only the notebooks this session runs (``-k``), in ORDER
    selected = {item.callspec.params["name"] for item in request.session.items
                if getattr(item, "originalname", None) == "test_notebook_executes"}
    r = _Runs(env, tmp_path_factory.mktemp("nb_runs"), [n for n in ORDER if n in selected])
    yield r
    r.close()


@pytest.mark.parametrize("name", ORDER)
def test_notebook_executes(name, runs):
    nb = runs.result(name)
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    text = "".join(o.get("text", "") if o.output_type == "stream" else o.get("data", {}).get("text/plain", "")
                   for o in outputs if o.output_type in ("stream", "execute_result", "display_data"))
    missing = [t for t in EXPECTED_TEXT[name] if t not in text]
    assert not missing, f"{name} did not print {missing}"
    # every plt.show() of the notebook drew a figure
    n_shows = (NB_DIR / f"{name}.py").read_text().count("plt.show()")
    images = [o for o in outputs if o.output_type == "display_data" and "image/png" in o.get("data", {})]
    assert n_shows > 0 and len(images) >= n_shows, (name, n_shows, len(images))
