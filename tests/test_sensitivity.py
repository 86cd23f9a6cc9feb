"""Prior sensitivity: psense on the fit file's own groups, the prior share, the sweep."""

from __future__ import annotations

import _small_fits
import numpy as np
import pandas as pd
import pytest

from diffastro_bayes import cli, io
from diffastro_bayes.analysis import sensitivity
from diffastro_bayes.physics import constants as C


@pytest.fixture(scope="module")
def small_fit(small_sim, small_map):
    tree = _small_fits.fit_tree(small_sim, small_map)
    # fit files carry log_prior / log_likelihood; with_log_groups only fills them in for older files
    return sensitivity.with_log_groups(tree)


def test_log_groups_follow_the_contract(small_fit):
    ll, lp, post = small_fit["log_likelihood"], small_fit["log_prior"], small_fit["posterior"]
    assert set(ll.data_vars) == {"eta", "zeta"}
    assert ll["eta"].dims == ("chain", "draw", "obs") and ll.sizes["draw"] <= 200
    assert set(lp.data_vars) == set(post.data_vars)
    assert all(lp[v].dims == ("chain", "draw") for v in lp.data_vars)
    # flat position priors contribute nothing; the normal pm prior varies over the draws
    assert float(np.ptp(lp["eta0"].values)) == 0.0 and float(np.ptp(lp["pm_eta"].values)) > 0.0


def test_psense_runs_on_the_fit_without_conversion(small_fit):
    from arviz_stats import psense

    with np.errstate(divide="ignore", invalid="ignore"):
        out = psense(small_fit, group="likelihood", var_names=["eta0", "cal_al"])
    assert set(out.data_vars) == {"eta0", "cal_al"}
    assert np.all(np.isfinite(out["eta0"].values)) and np.all(out["eta0"].values >= 0)


def test_prior_share_is_the_prior_fraction_of_the_precision(small_fit, small_card):
    share = sensitivity.prior_share(small_fit)
    sd = small_fit["laplace_sd"]
    scale = small_card["priors"]["pm"]["scale"] * C.MASYR2RADDAY  # normal prior: Fisher 1/scale^2
    np.testing.assert_allclose(share["pm_eta"], (sd["pm_eta"].values / scale) ** 2, rtol=1e-12)
    assert np.all(share["eta0"] == 0)  # flat prior
    for v in share.values():
        assert np.all((v >= 0) & (v <= 1 + 1e-9))  # a share of the posterior precision


@pytest.fixture(scope="module")
def sweep(small_sim, small_card, small_map):
    grid = {"priors.pm.scale": [1.0, 0.1], "gauge.mode": ["prior"]}
    return sensitivity.prior_sweep(small_sim, small_card, grid, relative=True, baseline=small_map)


def test_sweep_baseline_is_reproduced_and_scales_move_positions(sweep, small_card):
    sh = sweep.shifts.set_index(["key", "value"])
    scale = small_card["priors"]["pm"]["scale"]
    same, tight = sh.loc[("priors.pm.scale", scale)], sh.loc[("priors.pm.scale", 0.1 * scale)]
    # refitting with the card's own scale reproduces the baseline to the solver's tolerance
    assert same.max_shift_eta0 < 10 * small_card["solver"]["tol_uas"]
    st = sweep.stability
    assert np.all(np.abs(st[(st.key == "priors.pm.scale") & (st.value == scale)].delta_stability_uas) < 1e-3)
    # a 10x tighter prior pulls the (prior-informed) proper motions by more than their sd
    assert tight.rms_shift_pm_eta > 1e3 * max(same.rms_shift_pm_eta, 1e-6)
    assert tight.max_shift_over_sd_pm_eta > 1.0


def test_prior_only_gauge_leaves_the_stability_table(sweep, small_fit):
    """Without constraints (priors only) the parameters move along the gauge directions, but
    what the data see hardly changes: every stability value moves by less than a tenth of its
    Poisson error, and the residuals by less than 5 % of the smallest input sigma.  (They do
    change, by ~2 uas rms on this card: not all 96 constrained directions are exactly null.)"""
    row = sweep.shifts.set_index("key").loc["gauge.mode"]
    assert row.gauge_constraints == 0
    st = sweep.stability[sweep.stability.key == "gauge.mode"]
    assert np.all(np.abs(st.delta_stability_uas) < 0.1 * st.poisson_err_uas)
    sig_min = float(small_fit["constant_data"]["sigma_eta"].min()) * C.RAD2UAS
    assert max(row.rms_residual_change_al_uas, row.rms_residual_change_ac_uas) < 0.05 * sig_min


def test_sensitivity_cli_and_block_table(small_fit, tmp_path, capsys):
    path = io.write_tree(small_fit, tmp_path / "fit.nc")
    csv = tmp_path / "sens.csv"
    assert cli.main(["sensitivity", str(path), "--noise-shuffles", "2", "--csv", str(csv)]) == 0
    out = capsys.readouterr().out
    assert "prior-sensitive blocks" in out and "pm_zeta" in out
    tab = pd.read_csv(csv).set_index("block")
    assert set(tab.index) == set(small_fit["posterior"].data_vars)
    assert tab.loc["eta0", "own_prior"] == 0.0  # scaling a flat prior changes nothing
    assert np.all(tab.prior_noise > 0) and np.all(tab.likelihood_noise > 0)
    share = sensitivity.prior_share(small_fit)
    for block in tab.index:
        v = np.asarray(share[block])[1:] if block == "plate" else np.asarray(share[block])
        assert np.isclose(tab.loc[block, "prior_share_max"], v.max(), rtol=1e-6)
        # the diagnosis falls back to the prior share where psense does not resolve the block
        if not (np.isfinite(tab.loc[block, "prior"]) and np.isfinite(tab.loc[block, "likelihood"])):
            assert tab.loc[block, "diagnosis"].startswith("prior-informed" if v.max() >= 0.05 else "likelihood")


def test_sensitivity_cli_sweep_values_are_toml(small_fit, tmp_path, capsys, monkeypatch):
    """``--sweep model.quadratic=true,false`` passes booleans (not the strings), the same
    grid ``cards.parse_grid`` (and so ``diffastro sweep --prior``) reads; an unknown key
    is one error line naming it, before any refit."""
    from diffastro_bayes import cards, errors

    path = io.write_tree(small_fit, tmp_path / "fit.nc")
    seen = {}

    def fake(tree, grid=None, **kw):
        seen["grid"] = grid
        raise errors.CardError("stop here")

    monkeypatch.setattr(sensitivity, "prior_sweep", fake)
    argv = ["sensitivity", str(path), "--noise-shuffles", "2", "--sweep", "model.quadratic=true,false",
            "priors.pm.scale=10,47"]
    assert cli.main(argv) == 2
    assert seen["grid"] == {"model.quadratic": [True, False], "priors.pm.scale": [10, 47]}
    assert seen["grid"] == cards.parse_grids(argv[-2:], "--prior")
    monkeypatch.undo()
    capsys.readouterr()
    assert cli.main(["sensitivity", str(path), "--noise-shuffles", "2", "--sweep", "model.quadx=true"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "model.quadx" in err[0] and "Traceback" not in err[0]
