"""The MAP fit file and the paper's findings that the default suite can afford."""

import _small_fits
import numpy as np
import pytest

from diffastro_bayes import cards, errors, simulate
from diffastro_bayes.analysis import diagnostics
from diffastro_bayes.infer import fit


@pytest.fixture(scope="module")
def small_fit(small_sim, small_map):
    """The session's shared fit tree of the small simulation (also read by test_forecast,
    test_report and test_sensitivity): these checks do not depend on the number of draws."""
    return _small_fits.fit_tree(small_sim, small_map)


def test_fit_groups_names_and_dims(small_fit, small_sim):
    t = small_fit
    for g in ("posterior", "point_estimate", "laplace_sd", "residuals", "observed_data", "constant_data", "truth"):
        assert g in t.children, g
    post, truth = t["posterior"], t["truth"]
    for name in ("eta0", "zeta0", "pm_eta", "pm_zeta", "plate", "cal_al", "cal_ac"):
        assert post[name].dims[:2] == ("chain", "draw")
        assert post[name].dims[2:] == truth[name].dims == small_sim["truth"][name].dims
        assert post[name].attrs["units"] == truth[name].attrs["units"]
    # parameters fixed by the gauge: frame 0's plate, zero spread, equal to the truth
    p0 = post["plate"].isel(frame=0).values
    assert np.all(p0.std(axis=(0, 1)) == 0) and np.all(p0[0, 0] == truth["plate"].isel(frame=0).values)
    assert t["residuals"]["eta"].attrs["units"] == t["observed_data"]["eta"].attrs["units"] == "rad"
    assert "gauge_constraints" in post.attrs and post.attrs["gauge_mode"] == "constraints"


def test_normalised_residuals_and_truth_recovery(small_fit):
    al, ac = diagnostics.normalized_residual_std(small_fit)
    assert 0.93 < al < 1.05 and 0.93 < ac < 1.05
    pe, tr, sd = small_fit["point_estimate"], small_fit["truth"], small_fit["laplace_sd"]
    z = np.concatenate([((pe[k] - tr[k]) / sd[k]).values[sd[k].values > 0] for k in pe.data_vars])
    # one seed, ~2000 correlated z-scores: a coarse check; the 20-seed test is tests/test_recovery.py
    assert abs(z.mean()) < 0.25 and 0.8 < z.std() < 1.2


def test_perfect_g13_al_residuals_match_input_sigma():
    # the paper: ~37 stars with G < 13, perfect instrument -> micro-arcsecond AL stability
    card = cards.load_card("perfect_g13")
    sim = simulate.simulate(card, seed=2)
    res = fit.solve_map(sim, card)
    tab = diagnostics.stability_table(fit.fit_tree(sim, res, n_draws=20))
    al = tab[tab.direction == "AL"]
    assert 25 <= sim["constant_data"].sizes["source"] <= 50
    for _, row in al.iterrows():
        # the residual std of a bin scatters by ~sigma/sqrt(2 n_obs) around sigma*sqrt(1 - p/n);
        # the paper's Poisson error std/sqrt(n_stars) is the looser bar it shows
        assert row.stability_uas < max(row.poisson_err_uas, 3 * row.sigma_input_uas / np.sqrt(2 * row.n_obs)), row


def test_too_few_stars_for_the_calibration_is_a_clear_error():
    card = cards.load_card("full_g13", ["scenario.gmag_max=12.0"])
    sim = simulate.simulate(card, seed=0)
    with pytest.raises(errors.UnderdeterminedError, match="calibration block under-determined"):
        fit.solve_map(sim, card)


@pytest.mark.parametrize("switch", ["model.quadratic=true", "model.parallax=true"])
def test_optional_blocks_solve(small_sim, switch):
    from conftest import SMALL

    card = cards.card_from_dict(SMALL)
    card = cards.load_card(None, [f"scan.n_transits={SMALL['scan']['n_transits']}",
                                  f"scenario.gmag_max={SMALL['scenario']['gmag_max']}", "observations.model=all_2d", switch])
    res = fit.solve_map(small_sim, card)
    assert res.converged
    tree = fit.fit_tree(small_sim, res, n_draws=20)
    al, ac = diagnostics.normalized_residual_std(tree)
    assert 0.9 < al < 1.05 and 0.9 < ac < 1.05
    name = "plate_quad" if "quadratic" in switch else "parallax"
    assert name in tree["posterior"] and tree["posterior"][name].attrs["units"]
    # the simulated truth has no quadratic distortion beyond 0.5 uas and zero parallax:
    # the estimates are consistent with zero / the truth within 4 sd
    z = ((tree["point_estimate"][name] - tree["truth"][name]) / tree["laplace_sd"][name]).values
    z = z[np.isfinite(z)]
    assert np.abs(z).max() < 5 and abs(z.mean()) < 0.5
