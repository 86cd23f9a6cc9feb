"""The memory guard: jobs that cannot fit are refused before anything big is allocated,
with the estimate in a one-line message; the estimates follow measured peak RSS."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap

import pytest
from conftest import TINY, TINY_SET, must_not_run

from diffastro_bayes import errors, io, memory
from diffastro_bayes import cli


def _run(capsys, *argv):
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, [line for line in err.splitlines() if line.strip()]


@pytest.fixture
def no_simulation(monkeypatch):
    """The simulator's allocations fail the test if reached."""
    import importlib

    forward = importlib.import_module("diffastro_bayes.simulate.forward")  # the module, not simulate.forward
    monkeypatch.setattr(forward, "forward_jit", must_not_run("forward_jit", "the memory guard should have refused the job first"))
    monkeypatch.setattr(forward, "make_catalogue", must_not_run("make_catalogue", "the memory guard should have refused the job first"))


@pytest.fixture(scope="module")
def tiny_file(tmp_path_factory, tiny_sim):
    path = tmp_path_factory.mktemp("mem") / "tiny.nc"
    io.write_tree(tiny_sim, path)
    return path


def test_1e5_stars_refused_before_allocation(capsys, tmp_path, monkeypatch, no_simulation):
    # ~1e5 stars in 64 frames need ~10 GB: refused under an 8 GB budget (DIFFASTRO_MEMORY_GB)
    monkeypatch.setenv("DIFFASTRO_MEMORY_GB", "8")
    rc, out, err = _run(capsys, "simulate", "--set", "scenario.n_g13=12000.0", "--out", str(tmp_path / "x.nc"))
    assert rc == 2 and len(err) == 1, err
    assert "stars x 64 frames needs ~" in err[0] and "8.0 GB available" in err[0], err
    assert "scenario.n_g13" in err[0]
    assert not (tmp_path / "x.nc").exists()


def test_1e5_stars_for_many_transits_refused_anywhere(capsys, tmp_path, no_simulation):
    # ~1e5 stars x 8000 frames: ~1 TB, more than any machine this runs on
    rc, out, err = _run(capsys, "simulate", "--set", "scenario.n_g13=12000.0", "--set", "scan.n_transits=1000",
                        "--out", str(tmp_path / "x.nc"))
    assert rc == 2 and len(err) == 1, err
    assert "x 8000 frames needs ~" in err[0] and "GB available" in err[0], err


def test_extrapolated_field_refused():
    est = memory.estimate_simulation(math.inf, 16)
    with pytest.raises(errors.ResourceError, match="needs ~inf GB"):
        memory.check(est)


def test_absurd_laplace_draws_refused(capsys, tmp_path, monkeypatch, tiny_file):
    from diffastro_bayes.infer import fit

    monkeypatch.setattr(fit, "laplace_draws", must_not_run("laplace_draws", "the memory guard should have refused the job first"))
    monkeypatch.setattr(fit, "solve_map", must_not_run("solve_map", "the memory guard should have refused the job first"))  # refused before the MAP runs
    rc, out, err = _run(capsys, "solve", str(tiny_file), "--quiet", "--set", "solver.n_draws=100000000",
                        "--out", str(tmp_path / "fit.nc"))
    assert rc == 2 and len(err) == 1, err
    assert "1.0e8 Laplace draws needs ~" in err[0] and "lower solver.n_draws" in err[0], err
    assert not (tmp_path / "fit.nc").exists()


def test_absurd_nuts_draws_refused(capsys, tmp_path, monkeypatch, tiny_file):
    from diffastro_bayes.infer import fit

    monkeypatch.setattr(fit, "solve_map", must_not_run("solve_map", "the memory guard should have refused the job first"))
    rc, out, err = _run(capsys, "solve", str(tiny_file), "--quiet", "--method", "nuts", "--chains", "4",
                        "--draws", "1000000000", "--out", str(tmp_path / "fit.nc"))
    assert rc == 2 and len(err) == 1, err
    assert "NUTS on" in err[0] and "samples" in err[0] and "lower nuts.draws" in err[0], err


def test_huge_sweep_refused(monkeypatch, tiny_sim, tiny_card):
    from diffastro_bayes.analysis import sweep

    monkeypatch.setattr(sweep, "noise_realisation", must_not_run("noise_realisation", "the memory guard should have refused the job first"))
    with pytest.raises(errors.ResourceError, match="a sweep of 3000000 members"):
        sweep.sweep_map(tiny_card, seeds=range(3_000_000), sim=tiny_sim, progress=False)


def test_check_message_and_budget(monkeypatch):
    monkeypatch.setenv("DIFFASTRO_MEMORY_GB", "2")
    assert memory.available() <= 2e9
    est = memory.estimate_map(1e5, 64, 954, 500)
    with pytest.raises(errors.ResourceError) as e:
        memory.check(est)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("the MAP fit of 1.0e5 stars x 64 frames with 500 Laplace draws needs ~")
    assert "2.0 GB available" in msg
    assert memory.check(memory.estimate_simulation(95, 16)) > 0
    monkeypatch.setenv("DIFFASTRO_MEMORY_GB", "lots")
    with pytest.raises(errors.ResourceError, match="DIFFASTRO_MEMORY_GB"):
        memory.available()


def test_available_memory_is_plausible(monkeypatch):
    monkeypatch.delenv("DIFFASTRO_MEMORY_GB", raising=False)
    assert 1e8 < memory.available() < 1e14


def test_estimates_grow_with_every_size():
    base = memory.estimate_map(349, 64, 954, 500).total
    assert memory.estimate_map(349, 64, 954, 5000).total > base
    assert memory.estimate_map(3490, 64, 954, 500).total > base
    assert memory.estimate_map(349, 128, 1338, 500).total > base
    nuts = memory.estimate_nuts(349, 64, 954, 4, 500)
    assert nuts.total > memory.estimate_nuts(349, 64, 954, 4, 500, dense=False).total
    assert memory.estimate_nuts(349, 64, 954, 8, 500).total > nuts.total


MEASURE = textwrap.dedent('''
    import json, sys, tempfile, os
    from diffastro_bayes import cards, io, memory, simulate
    from diffastro_bayes.infer import fit
    def peak():  # VmHWM, not ru_maxrss: that one keeps the (pytest) parent's peak across fork + exec
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) * 1024.0
    card = cards.card_from_dict(json.loads(sys.argv[1]))
    r0 = peak()
    sim = simulate.simulate(card, seed=0)
    with tempfile.TemporaryDirectory() as d:
        io.write_tree(sim, os.path.join(d, "sim.nc"))
    r1 = peak()
    res = fit.solve_map(sim, card)
    fit.fit_tree(sim, res)
    r2 = peak()
    lay, n_obs = res.layout, sim["observed_data"].sizes["obs"]
    print(json.dumps({
        "sim": r1 - r0, "sim_est": memory.estimate_simulation(lay.n_src, lay.n_frame).total,
        "fit": r2 - r0, "fit_est": memory.estimate_map(lay.n_src, lay.n_frame, lay.n_global,
                                                       card["solver"]["n_draws"], n_obs=n_obs,
                                                       n_params_star=lay.ns).total}))
''')


def test_tiny_estimates_follow_measured_peak_rss():
    """The estimates of the tiny card are within a factor 3 of the measured peak RSS
    increase (a fresh process: after the imports, through simulate + write, then MAP + fit file)."""
    r = subprocess.run([sys.executable, "-c", MEASURE, json.dumps(TINY)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("sim", "fit"):
        ratio = m[f"{key}_est"] / m[key]
        assert 1 / 3 < ratio < 3, (key, m)
        assert ratio > 0.9, (key, m)  # conservative: not an under-estimate


def test_tiny_set_is_accepted(capsys, tmp_path):
    """The guard lets the ordinary tiny simulation through (CLI)."""
    rc, out, err = _run(capsys, "simulate", *TINY_SET, "--out", str(tmp_path / "t.nc"))
    assert rc == 0, err
