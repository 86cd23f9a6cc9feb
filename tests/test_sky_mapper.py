"""Sky Mapper observations and 1-D faint AF windows, the default observation model
(``observations.model = "gaia"``; issue 12, item 1).

References independent of the implementation: the card's column interval (the SM strips
precede AF1 by one and two AF column pitches, docs/physics.md sec. 1), Table 1 of the paper
interpolated log-linearly here with numpy, the catalogue magnitudes and the card's
threshold for the counts, and scipy's sparse solution (tests/reference.py) for the solver.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
import reference
import xarray as xr
from conftest import TINY

from diffastro_bayes import cards, errors, io, simulate
from diffastro_bayes.analysis import diagnostics, forecast
from diffastro_bayes.infer import fit
from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics import instrument

GAIA = {**TINY, "observations": {"model": "gaia"}}
"""The tiny card (4 transits x 4 columns, G < 14) with the default observation model."""
FLAT = {"priors": {k: {"family": "flat"} for k in ("positions", "pm", "plate_linear", "plate_offset", "cal")}}


@pytest.fixture(scope="module")
def gaia_card():
    return cards.card_from_dict(GAIA)


@pytest.fixture(scope="module")
def gaia_sim(gaia_card):
    return simulate.simulate(gaia_card, seed=0)


@pytest.fixture(scope="module")
def gaia_map(gaia_sim, gaia_card):
    return fit.solve_map(gaia_sim, gaia_card)


def _labels(cd):
    return np.asarray(cd["strip"].values).astype(str)


def test_sm_geometry_and_sigmas(gaia_sim, gaia_card):
    """One SM row per star and transit with AF rows, SM1 in the preceding FoV and SM2 in the
    following, in the transit's AF1 frame; its crossing precedes the star's AF1 crossing by two
    (SM1) or one (SM2) column intervals; AC only, with Table 1's AC sigma; the SM rows' linear
    plate misfit is at the gnomonic model's floor (< 1 uas rms: without the known aberration
    drift, constant_data/zeta_drift, it is ~9 uas on the default card)."""
    cd, od = gaia_sim["constant_data"], gaia_sim["observed_data"]
    strip, src, frame = _labels(cd), cd["source_idx"].values, cd["frame_idx"].values
    fov, col, tr = cd["fov_idx"].values, cd["ccd_col_idx"].values, cd["transit_idx"].values
    sm = np.char.startswith(strip, "SM")
    assert sm.any()
    np.testing.assert_array_equal(strip[sm], np.where(fov[sm] == 0, "SM1", "SM2"))
    np.testing.assert_array_equal(col[sm], 0)
    np.testing.assert_array_equal(strip[~sm], np.char.add("AF", (col[~sm] + 1).astype(str)))
    af_pairs = set(zip(src[~sm].tolist(), tr[~sm].tolist()))
    sm_pairs = list(zip(src[sm].tolist(), tr[sm].tolist()))
    assert len(sm_pairs) == len(set(sm_pairs)) == len(af_pairs) and set(sm_pairs) == af_pairs
    # crossing times: the SM strip precedes AF1 by 2 (SM1) or 1 (SM2) column intervals
    t = cd["t"].values * C.DAYSEC
    t_af1 = {(s, f): tt for s, f, tt, m, c in zip(src, frame, t, sm, col) if not m and c == 0}
    lead = np.array([t_af1[(s, f)] - tt for s, f, tt in zip(src[sm], frame[sm], t[sm])])
    k = np.where(fov[sm] == 0, 2.0, 1.0)
    # 1 ms: the AF1 AL calibration (a few mas at 60 arcsec/s) shifts the AF1 crossing by < 0.1 ms
    np.testing.assert_allclose(lead, k * gaia_card["scan"]["column_interval_s"], rtol=0, atol=1e-3)
    # AC only; Table 1's AC sigma (log-linear in G) for every star, SM included
    g = cd["gmag"].values[src]
    want = np.exp(np.interp(g, instrument.TABLE1_G, np.log(instrument.TABLE1_SIGMA_AC_UAS))) * C.UAS2RAD
    np.testing.assert_allclose(cd["sigma_zeta"].values[sm], want[sm], rtol=1e-12)
    assert np.all(np.isnan(od["eta"].values[sm])) and np.all(np.isnan(cd["sigma_eta"].values[sm]))
    assert not cd["al_observed"].values[sm].any() and cd["ac_observed"].values[sm].all()
    # 1-D faint AF windows: AC only below the card's threshold
    thr = gaia_card["observations"]["af_2d_gmag_max"]
    np.testing.assert_array_equal(cd["ac_observed"].values[~sm], g[~sm] < thr)
    mis = gaia_sim["truth/effects"]["model_misfit_zeta"].values[sm] / C.UAS2RAD
    assert np.sqrt(np.mean(mis**2)) < 1.0


def test_counts_per_star_on_the_default_card(default_sim, default_card):
    """Issue 12's done-when: in 24 h, G >= 13 stars carry 64 AL and 8 AC (SM) observations,
    brighter ones 64 AL and 64 AF AC plus 8 SM AC."""
    assert default_card["observations"]["model"] == "gaia"
    cd = default_sim["constant_data"]
    src, g = cd["source_idx"].values, cd["gmag"].values
    sm = np.char.startswith(_labels(cd), "SM")
    n = g.size
    n_al = np.bincount(src, cd["al_observed"].values, minlength=n)
    n_ac = np.bincount(src, cd["ac_observed"].values, minlength=n)
    n_sm = np.bincount(src, sm, minlength=n)
    faint = g >= default_card["observations"]["af_2d_gmag_max"]
    assert faint.sum() > 200 and (~faint).sum() > 20
    for m, ac in ((faint, 8), (~faint, 72)):
        np.testing.assert_array_equal(n_al[m], 64)
        np.testing.assert_array_equal(n_ac[m], ac)
        np.testing.assert_array_equal(n_sm[m], 8)


def test_file_contract(gaia_sim, tmp_path):
    """xarray alone reads the labels; validation refuses an SM row with AL, an unknown strip,
    an SM label in the wrong FoV, a repeated SM row and an aberration drift on an AF row."""
    path = tmp_path / "sim.nc"
    io.write_tree(gaia_sim, path)
    with xr.open_datatree(path, engine="h5netcdf") as t:
        cd = t["constant_data"].load()
    assert cd["strip"].attrs["units"] == "1" and cd["zeta_drift"].attrs["units"] == "rad"
    assert set(np.asarray(cd["strip"].values).astype(str)) >= {"SM1", "SM2", "AF1"}
    io.validate_observations(io.read_tree(path))
    base = gaia_sim.to_dict()
    sm = np.flatnonzero(np.char.startswith(_labels(gaia_sim["constant_data"]), "SM"))

    def edited(edit):
        d = {k: v.copy() for k, v in base.items()}
        edit(d["/observed_data"], d["/constant_data"])
        return xr.DataTree.from_dict(d)

    def with_al(od, cd):
        al = cd["al_observed"].values.copy()
        al[sm[0]] = True
        cd["al_observed"] = cd["al_observed"].copy(data=al)
        for ds, var in ((od, "eta"), (cd, "sigma_eta")):
            v = ds[var].values.copy()
            v[sm[0]] = 1e-9
            ds[var] = ds[var].copy(data=v)

    def relabel(value):
        def f(od, cd):
            lab = _labels(cd).astype(object)
            lab[sm[0]] = value
            cd["strip"] = cd["strip"].copy(data=lab.astype(str))
        return f

    def repeat(od, cd):
        for ds in (od, cd):
            for name in [v for v in ds.data_vars if ds[v].dims == ("obs",)]:
                v = ds[name].values.copy()
                v[sm[1]] = v[sm[0]]
                ds[name] = ds[name].copy(data=v)

    def drift_on_af(od, cd):
        v = cd["zeta_drift"].values.copy()
        v[0] = 1e-10  # obs 0 is an AF row (the SM rows follow the AF rows)
        cd["zeta_drift"] = cd["zeta_drift"].copy(data=v)

    wrong_fov = "SM2" if _labels(gaia_sim["constant_data"])[sm[0]] == "SM1" else "SM1"
    for edit, needle in ((with_al, "Sky Mapper observations measure AL"), (relabel("SM3"), "unknown labels"),
                         (relabel(wrong_fov), "disagrees with the CCD column or FoV"),
                         (repeat, "repeated .source, frame. observations"),
                         (drift_on_af, "zeta_drift is non-zero on AF rows")):
        with pytest.raises(errors.FileFormatError, match=needle):
            io.validate_observations(edited(edit))


def test_solver_with_sm_equals_scipy(gaia_sim):
    """The MAP with SM rows (flat priors, no calibration in model and truth) equals scipy's
    sparse solution of the same problem to 0.01 uas."""
    card = cards.card_from_dict({**GAIA, **FLAT, "model": {"calibration": False}, "effects": {"calibration": False}})
    sim = simulate.simulate(card, seed=0)
    res = fit.solve_map(sim, card)
    lay = res.layout
    ts0, tg0 = fit.initial_guess(lay, res.data)
    ts, tg, _ = reference.solve(lay, res.data, res.index, res.constraints, ts0, tg0)
    tol = 0.01 * C.UAS2RAD
    field = 0.3 * C.DEG2RAD  # plate constants: 0.01 uas at the field edge
    np.testing.assert_allclose(np.asarray(res.theta_s), ts, rtol=0, atol=tol)
    np.testing.assert_allclose(np.asarray(res.theta_g) * field, tg * field, rtol=0, atol=tol)


def test_fit_file_and_forecast(gaia_sim, gaia_map, gaia_card):
    """``log_likelihood``: AL on the AF rows (``obs_al``), AC on the rows that measured it
    (``obs_ac``, SM included); residuals NaN exactly where not measured; the stability table
    counts SM AC; the Fisher forecast's sd of the AC blocks equals the fit's Laplace sd (AC
    coefficients by their prior, the same in both); the stars per CCD count the SM stars on AF1."""
    tree = fit.fit_tree(gaia_sim, gaia_map, n_draws=10)
    cd = gaia_sim["constant_data"]
    al, ac = cd["al_observed"].values, cd["ac_observed"].values
    ll = tree["log_likelihood"]
    assert ll["eta"].dims == ("chain", "draw", "obs_al") and ll["eta"].shape[-1] == int(al.sum())
    assert ll["zeta"].dims == ("chain", "draw", "obs_ac") and ll["zeta"].shape[-1] == int(ac.sum())
    assert np.array_equal(np.isnan(tree["residuals"]["eta"].values), ~al)
    assert np.array_equal(np.isnan(tree["residuals"]["zeta"].values), ~ac)
    tab = diagnostics.stability_table(tree)
    g = cd["gmag"].values[cd["source_idx"].values]
    row = tab[(tab.direction == "AC") & (tab.gmag_bin == "13-14")].iloc[0]
    assert row.n_obs == int(np.sum(ac & (g >= 13) & (g < 14))) > 0
    fc = forecast.forecast(gaia_sim, gaia_card)
    # every parameter's forecast sd equals the fit's Laplace sd to 1e-3 relative (measured
    # 2026-12-15: 6e-5 at most, plate constants; the start and the MAP differ by ~1e-6 of the
    # Jacobian). Before the start took only measured values (an SM row's AL stand-in entered the
    # AL plate fits) the fit's eta0 sd was ~12x the forecast's.
    sd = gaia_map.sd()
    for name in sd:
        np.testing.assert_allclose(fc.sd[name], np.asarray(sd[name]), rtol=1e-3, atol=0, err_msg=name)
    # and the residuals: std(r / sigma) over the measurements that exist equals the leverages'
    # sqrt(mean(1 - h)) within 3 sampling sd, 3 / sqrt(2 n) (AC: 8 SM rows for a faint star's 2 AC
    # parameters; the forecast at the old start predicted ~0.05 too much on perfect_g15)
    h, ok = fc.leverage, np.column_stack([al, ac])
    for got, j in zip(diagnostics.normalized_residual_std(tree), (0, 1)):
        assert abs(got - np.sqrt(np.mean(1 - h[ok[:, j], j]))) < 3 / np.sqrt(2 * ok[:, j].sum())
    # stars with AC per AF CCD: the 2-D AF windows there, and on AF1 the SM stars (shared calibration)
    lay = gaia_map.layout
    ccd = lay.ccd_index(cd["fov_idx"].values, cd["ccd_row_idx"].values, cd["ccd_col_idx"].values)
    src = cd["source_idx"].values
    per_ccd = [len(set(src[ac & (ccd == c)])) for c in range(2 * lay.n_rows * lay.n_cols)]
    assert fc.counts["min_stars_per_ccd_ac"] == min(per_ccd)


def test_ac_calibration_by_prior(default_sim, default_card, caplog):
    """On the default card the few G < 13 stars leave AF CCDs with fewer than 3 stars measured
    AC: a flat calibration prior is refused, naming the CCD; the default (population) prior
    makes them prior-dominated, which the fit logs."""
    flat_cal = cards.override(default_card, ["priors.cal.family=flat"])
    with pytest.raises(errors.UnderdeterminedError, match="stars measured AC"):
        fit.problem(default_sim, flat_cal)
    with caplog.at_level(logging.INFO, logger="diffastro_bayes.infer.fit"):
        lay, data, _ = fit.problem(default_sim, default_card)
    assert "prior-dominated" in caplog.text
    assert fit.ccd_counts(lay, data)[1][1].min() < 3
