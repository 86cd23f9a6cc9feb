"""Fisher forecast: agrees with the Laplace sd of an actual fit and predicts its residuals."""

from __future__ import annotations

import _small_fits
import numpy as np
import pytest

from diffastro_bayes import cards, cli
from diffastro_bayes.analysis import diagnostics, forecast


@pytest.fixture(scope="module")
def small_fit(small_sim, small_map):
    return _small_fits.fit_tree(small_sim, small_map)


@pytest.fixture(scope="module")
def small_forecast(small_sim, small_card):
    # the observation file only: the forecast never sees the fit nor the truth
    obs = small_sim.copy()
    del obs["truth"]
    return forecast.forecast(obs, small_card)


def test_forecast_matches_laplace_sd_per_block(small_forecast, small_fit):
    """The issue's criterion: within 5 % of the fit's Laplace sd for every block (the Jacobian
    at the data-only start differs from the one at the MAP by ~1e-6 of itself)."""
    cmp = forecast.compare_with_fit(small_fit, small_forecast)
    assert {"eta0", "zeta0", "pm_eta", "pm_zeta", "plate_abde", "plate_cf", "cal_al_deg0", "cal_ac_deg2"} <= set(cmp.block)
    for _, row in cmp.iterrows():
        assert abs(row.ratio_rms - 1.0) < 0.05, row.block
        assert row.max_rel_dev < 0.05, f"{row.block}: a parameter's forecast sd is off by {row.max_rel_dev:.3g}"


def test_leverages_sum_to_the_free_parameters(small_forecast, small_card):
    """The hat matrix J Cov J^T W of the constrained problem has trace n_free - tr(Cov P): the
    free parameters less what the priors P determine (for flat priors a projection of rank
    n_free).  The sum of the leverages must equal that (tr(Cov P) from the forecast's sd and
    the priors' Fisher curvature; P is diagonal)."""
    from diffastro_bayes import solver
    from diffastro_bayes.plate import pack

    fc = small_forecast
    lay = fc.layout
    prior = solver.prior_vectors(small_card, lay)
    ss, sg = pack(lay, fc.sd)
    ps = solver.prior_terms(ss * 0, prior.kind_s, prior.loc_s, prior.scale_s, prior.df_s)[2]
    pg = solver.prior_terms(sg * 0, prior.kind_g, prior.loc_g, prior.scale_g, prior.df_g)[2]
    tr_prior = float(np.sum(ps * ss**2) + np.sum(pg * sg**2))  # normal priors: curvature independent of theta
    n_free = fc.counts["n_free"]
    assert abs(fc.effective_parameters + tr_prior - n_free) < 1e-6 * n_free
    assert np.all(fc.leverage > -1e-9) and np.all(fc.leverage < 1 + 1e-9)


def test_predicted_residual_std_matches_the_fit(small_forecast, small_fit):
    """Per G bin the measured residual std lies within 4 predicted sampling sd
    (std / sqrt(2 n_obs)) of the forecast; overall, std(r/sigma) matches sqrt(mean(1 - h))
    within 3 / sqrt(2 n_obs)."""
    pred = small_forecast.stability()
    meas = diagnostics.stability_table(small_fit)
    both = meas.merge(pred, on=["gmag_bin", "direction", "n_stars", "n_obs"], suffixes=("", "_pred"))
    assert len(both) == len(meas)
    dev = np.abs(both.std_residual_uas - both.predicted_std_uas) / both.predicted_scatter_uas
    assert np.all(dev < 4.0), both.assign(dev=dev)[["gmag_bin", "direction", "dev"]]
    al, ac = diagnostics.normalized_residual_std(small_fit)
    h = small_forecast.leverage
    n = h.shape[0]
    for got, j in ((al, 0), (ac, 1)):
        assert abs(got - np.sqrt(np.mean(1 - h[:, j]))) < 3 / np.sqrt(2 * n)


def test_forecast_text_and_cli_errors(small_forecast, tmp_path, capsys):
    text = forecast.format_forecast(small_forecast)
    assert "measurements per free unknown" in text and "predicted_std_uas" in text and "cal_al_deg0" in text
    # a user error is one line on stderr with exit status 2
    assert cli.main(["forecast", "--sim", str(tmp_path / "missing.nc")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.nc" in err[0]


def test_counts_only_uses_the_gauge_analysis_count(tiny_sim, tiny_card, tiny_map):
    """The rule-of-thumb counts use the number of constraints the gauge analysis chooses
    (not a formula: 70 on the default card where the analysis finds 96)."""
    from diffastro_bayes.analysis import forecast as fc

    c = fc.counts_only(tiny_sim, tiny_card)
    res = tiny_map  # conftest's shared MAP fit of tiny_sim
    assert c["gauge_count"] == "analysis"
    assert c["n_constraints"] == len(res.constraints.names) == res.gauge.n_null
    assert c["n_free"] == res.layout.n_params - len(res.constraints.names)
    prior = cards.override(tiny_card, {"gauge.mode": "prior"})
    assert fc.counts_only(tiny_sim, prior)["n_constraints"] == 0


def test_counts_only_on_the_default_card(default_sim, default_card):
    """docs/gauge.md: 51 gauge constraints on the default card (seed 1; 96 with every AF window
    2-D, observations.model = "all_2d"), as the analysis finds."""
    from diffastro_bayes import solver
    from diffastro_bayes.infer import fit
    from diffastro_bayes.solver import gauge

    c = forecast.counts_only(default_sim, default_card)
    lay, data, idx = fit.problem(default_sim, default_card)
    theta_s, theta_g = fit.initial_guess(lay, data)
    prior = solver.prior_vectors(default_card, lay)
    nm = fit.gauge_matrix(lay, solver.normal_at(lay, theta_s, theta_g, data, idx, prior, fisher=True, with_prior=False),
                          theta_s, prior, ac_cal=fit.ac_cal_by_prior(default_card))
    cons, analysis = gauge.analyse(lay, default_card, nm, np.asarray(theta_s[:, 0]), np.asarray(theta_s[:, 1]))
    assert c["n_constraints"] == len(cons.names) == analysis.n_null == 51
