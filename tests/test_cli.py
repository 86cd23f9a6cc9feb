"""The command line: help, simulate/solve/run on a small card, one-line errors."""

import numpy as np
import pytest

from diffastro_bayes import cli, io

SMALL = ["--set", "scan.n_transits=2", "--set", "scenario.gmag_max=14.0"]  # with the linear_pm card


def test_help_explains_every_command(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("simulate", "solve", "run"):
        assert cmd in out


def test_simulate_solve_run(tmp_path, capsys):
    sim = tmp_path / "sim.nc"
    assert cli.main(["simulate", "linear_pm_g14", "--seed", "4", "--out", str(sim)] + SMALL) == 0
    t = io.read_tree(sim)
    assert t.attrs["seed"] == 4 and "observed_data" in t.children
    fitf = tmp_path / "fit.nc"
    assert cli.main(["solve", str(sim), "--method", "map", "--quiet", "--out", str(fitf)]) == 0
    f = io.read_tree(fitf)
    assert {"posterior", "point_estimate", "residuals", "truth"} <= set(f.children)
    assert cli.main(["run", "linear_pm_g14", "--seed", "4", "--quiet", "--out", str(tmp_path / "run")] + SMALL) == 0
    out = capsys.readouterr().out
    assert "residual std per G bin" in out and (tmp_path / "run" / "stability.csv").exists()
    # the run's fit equals a solve of its own simulation (same card and seed)
    g = io.read_tree(tmp_path / "run" / "fit.nc")
    np.testing.assert_array_equal(g["point_estimate"]["eta0"].values, f["point_estimate"]["eta0"].values)


def test_user_errors_are_one_line(tmp_path, capsys):
    code = cli.main(["simulate", "--set", "scan.n_transit=3", "--out", str(tmp_path / "x.nc")])
    err = capsys.readouterr().err
    assert code == 2 and "unknown card key 'scan.n_transit'" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "x.nc").exists()
    code = cli.main(["solve", str(tmp_path / "missing.nc"), "--out", str(tmp_path / "f.nc")])
    assert code == 2 and "no such file" in capsys.readouterr().err
