"""Sweeps (issue 6, item 6): many seeds or prior settings through one vmapped MAP, in
process or on a Dask LocalCluster, gathered into one DataTree.

Every sweep here uses batches of 5 members and the default 8 Gauss-Newton steps, so
one compiled batch serves all of them.  The Dask cluster has 2 single-threaded
workers in this process (``processes=False``: they share this process's jit cache, so
the test does not recompile; ``--processes`` gives separate worker processes).
"""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from diffastro_bayes import cards, cli, errors, io
from diffastro_bayes.analysis import forecast, sweep
from diffastro_bayes.infer import fit
from diffastro_bayes.physics import constants as C
from diffastro_bayes.plate import residuals

BASE_SEED = 0
BATCH = 5
SEEDS = list(range(10))
"""Two batches: the Dask sweep gives one to each of its 2 workers, so gathering them in
seed order is tested (20 seeds, 4 batches, cost twice as much for the same checks)."""


@pytest.fixture(scope="module")
def card(tiny_card):
    return tiny_card


@pytest.fixture(scope="module")
def sim(tiny_sim):
    assert tiny_sim.attrs["seed"] == BASE_SEED
    return tiny_sim


@pytest.fixture(scope="module")
def local(card, sim):
    return sweep.sweep_map(card, seeds=SEEDS, sim=sim, batch_size=BATCH, progress=False)


def test_sweep_tree_layout(local, sim, card):
    assert local["point_estimate"].sizes["sweep"] == len(SEEDS)
    assert local["laplace_sd"].sizes["sweep"] == len(SEEDS)
    np.testing.assert_array_equal(local["members"]["seed"].values, SEEDS)
    assert local["point_estimate"]["eta0"].dims == ("sweep", "source")
    assert local["point_estimate"]["cal_al"].dims == ("sweep", "fov", "ccd_row", "ccd_col", "degree")
    assert local.attrs["n_iter"] == 8 and local.attrs["batch_size"] == BATCH
    assert int(local["members"]["converged"].sum()) == len(SEEDS)
    assert "truth" in local.children and "constant_data" in local.children
    # seeds change the fit: no two members agree
    eta0 = local["point_estimate"]["eta0"].values
    assert len({row.tobytes() for row in eta0}) == len(SEEDS)
    # normalised residuals of a correct model: their mean square lies between
    # 1 - n_free / n_measurements (flat priors use up every free parameter: 0.874^2 here,
    # ~95 stars, 720 free parameters, 3040 measurements) and 1 (priors that fix everything)
    c = forecast.counts_only(sim, card)
    rms = np.sqrt((local["members"]["resid_std_eta"].values ** 2 + local["members"]["resid_std_zeta"].values ** 2) / 2)
    lo = np.sqrt(1 - c["n_free"] / c["n_measurements"])
    assert np.all((rms > lo - 0.03) & (rms < 1.0)), (lo, rms)


def test_dask_sweep_equals_in_process(card, sim, local):
    client = sweep.dask_client(n_workers=2, processes=False)
    try:
        assert len(client.scheduler_info()["workers"]) == 2
        remote = sweep.sweep_map(card, seeds=SEEDS, sim=sim, batch_size=BATCH, client=client, progress=False)
    finally:
        cluster = client.cluster
        client.close()
        cluster.close()
    xr.testing.assert_identical(remote, local)
    for group in ("point_estimate", "laplace_sd", "members"):
        for name, v in local[group].data_vars.items():
            assert np.array_equal(remote[group][name].values, v.values), (group, name)  # bit for bit


def test_base_seed_reproduces_base_observations(card, sim):
    eta, zeta = sweep.noise_realisation(sim, card, BASE_SEED)
    # (observed - noise) + noise: equal to rounding, 1e-17 rad = 2e-12 uas
    np.testing.assert_allclose(eta, sim["observed_data"]["eta"].values, rtol=0, atol=1e-17)
    np.testing.assert_allclose(zeta, sim["observed_data"]["zeta"].values, rtol=0, atol=1e-17)
    other, _ = sweep.noise_realisation(sim, card, BASE_SEED + 1)
    sig = sim["constant_data"]["sigma_eta"].values
    z = (other - eta) / sig  # difference of two independent N(0, sigma) draws: sd sqrt(2)
    assert 1.2 < np.std(z) < 1.6


def test_member_matches_solve_map(card, sim, local):
    """Member k of the vmapped sweep = fit.solve_map on the same noise realisation.

    They differ only by the stopping rule (solve_map stops below solver.tol_uas = 1e-4 uas,
    the sweep runs 8 steps) and the gauge's star positions (the sweep's come from the base
    observations, solve_map's from the member's own): 0.01 uas covers both with room."""
    k = 7
    tree = io.with_observations(sim, *sweep.noise_realisation(sim, card, SEEDS[k]))
    res = fit.solve_map(tree, card)
    pe = local["point_estimate"].isel(sweep=k)
    for name in ("eta0", "zeta0", "cal_al", "cal_ac"):
        diff = np.max(np.abs(pe[name].values - np.asarray(res.params[name]))) / C.UAS2RAD
        assert diff < 0.01, (name, diff)
    for name in ("pm_eta", "pm_zeta"):
        diff = np.max(np.abs(pe[name].values - np.asarray(res.params[name]))) / C.UAS2RAD * C.JULIAN_YEAR_DAYS
        assert diff < 0.01, (name, diff)  # uas/yr
    r_eta, r_zeta = residuals(res.params, res.data)
    for d, r in (("eta", r_eta), ("zeta", r_zeta)):
        want = np.std(np.asarray(r) / tree["constant_data"][f"sigma_{d}"].values)
        assert local["members"][f"resid_std_{d}"].values[k] == pytest.approx(want, rel=1e-6)
    sd = res.sd()
    for name in ("eta0", "pm_eta", "plate", "cal_al"):
        np.testing.assert_allclose(local["laplace_sd"].isel(sweep=k)[name].values, np.asarray(sd[name]), rtol=1e-6)


@pytest.mark.slow  # a second compiled batch (~50 s under load 14 on 2 cores): run with -m slow
def test_frames_first_sweep_equals_stars_first(card, sim, local):
    """The sweep in the frames-first elimination order (what multi-day cards get,
    solver.order) equals the stars-first sweep: 0.01 uas on every parameter (plate
    constants at the 0.3 deg field edge, proper motions in uas/yr), Laplace sd to 1e-6 relative."""
    fcard = cards.card_from_dict({**card, "solver": {**card["solver"], "elimination": "frames"}})
    frames = sweep.sweep_map(fcard, seeds=SEEDS[:BATCH], sim=sim, batch_size=BATCH, progress=False)
    edge = 0.3 * C.DEG2RAD
    for name in ("eta0", "zeta0", "pm_eta", "pm_zeta", "plate", "cal_al", "cal_ac"):
        ref = local["point_estimate"].isel(sweep=slice(0, BATCH))[name].values
        scale = edge if name == "plate" else C.JULIAN_YEAR_DAYS if name.startswith("pm") else 1.0
        diff = np.max(np.abs(frames["point_estimate"][name].values - ref)) * scale / C.UAS2RAD
        assert diff < 0.01, (name, diff)
        np.testing.assert_allclose(frames["laplace_sd"][name].values,
                                   local["laplace_sd"].isel(sweep=slice(0, BATCH))[name].values, rtol=1e-6)


def test_prior_sweep(card, sim, local):
    """A prior sweep: a 0.01 mas/yr proper-motion prior dominates the data, 47 mas/yr does not."""
    tree = sweep.sweep_map(card, prior_grid={"priors.pm.scale": [0.01, 47.0]}, sim=sim, batch_size=BATCH,
                           progress=False)
    m = tree["members"]
    np.testing.assert_array_equal(m["priors.pm.scale"].values, [0.01, 47.0])
    sd_pm = tree["laplace_sd"]["pm_eta"].values / C.MASYR2RADDAY  # mas/yr
    assert np.all(sd_pm[0] <= 0.01 * (1 + 1e-9))  # the posterior is never wider than the prior
    assert np.median(sd_pm[1]) > 10 * np.median(sd_pm[0])
    # the card's own prior recovers the truth (in the sweep's gauge) within 5 Laplace sd, star by star
    # (the 0.01 mas/yr prior shrinks real motions of up to 1000 mas/yr: biased on purpose)
    for name in ("eta0", "zeta0"):
        z = (tree["point_estimate"][name].values[1] - tree["truth"][name].values) / tree["laplace_sd"][name].values[1]
        assert np.max(np.abs(z)) < 5, (name, np.max(np.abs(z)))


def test_prior_sweep_refuses_other_keys(card, sim):
    with pytest.raises(errors.SweepError, match="may only vary"):
        sweep.sweep_map(card, prior_grid={"model.likelihood": ["student_t"]}, sim=sim, progress=False)
    with pytest.raises(errors.CardError, match="priors.pm.scale must be positive"):
        sweep.sweep_map(card, prior_grid={"priors.pm.scale": [-1.0]}, sim=sim, progress=False)


@pytest.mark.parametrize("text,expect", [("0:20", list(range(20))), ("3:9:3", [3, 6]), ("7", [7]), ("1,4,9", [1, 4, 9])])
def test_parse_seeds(text, expect):
    assert sweep.parse_seeds(text) == expect


def test_cli_sweep(card, local, tmp_path, capsys):
    out = tmp_path / "sweep.nc"
    card_file = tmp_path / "tiny.toml"  # the very card of `local` (the CLI's default card has other priors)
    card_file.write_text(cards.dumps(card))
    rc = cli.main(["sweep", str(card_file), "--seeds", "0:5", "--batch-size", str(BATCH), "--quiet", "--out", str(out)])
    stdout, err = capsys.readouterr()
    assert rc == 0, err
    assert "5/5 converged" in stdout
    got = io.read_tree(out)
    # the first batch of the 20-seed sweep is the same computation
    xr.testing.assert_identical(got["point_estimate"], local["point_estimate"].isel(sweep=slice(0, 5)))
    rc = cli.main(["sweep", str(card_file), "--seeds", "0:5", "--batch-size", str(BATCH), "--dask", "--workers", "2",
                   "--quiet", "--out", str(tmp_path / "dask.nc")])
    stdout, err = capsys.readouterr()
    assert rc == 0, err
    xr.testing.assert_identical(io.read_tree(tmp_path / "dask.nc")["point_estimate"], got["point_estimate"])


@pytest.mark.parametrize("argv,needle", [
    (["--seeds", "5:2"], "selects no seed"),
    (["--seeds", "a:b"], "--seeds expects"),
    (["--prior", "model.likelihood=student_t"], "may only vary [priors] entries"),
    (["--prior", "priors.pm.scale=-3"], "priors.pm.scale must be positive"),
    (["--set", "scan.n_transits=0"], "scan.n_transits must be at least 1"),
])
def test_cli_sweep_errors(argv, needle, tmp_path, capsys):
    rc = cli.main(["sweep", *argv, "--quiet", "--out", str(tmp_path / "s.nc")])
    _, err = capsys.readouterr()
    assert rc == 2 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], err
    assert not (tmp_path / "s.nc").exists()
