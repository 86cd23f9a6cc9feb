"""NUTS fits: format (ArviZ-native, MAP-fit names), geometry, diagnostics, SBC.

Fast tests share one whitened run on the toy problem of ``test_model`` (24 stars, 8
frames, no calibration; 2 chains x 200 draws); the slow ones check the issue's "done
when" numbers on the reduced full-model scenario of ``conftest.SMALL`` and run a
reduced SBC.
"""

from __future__ import annotations

import html
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import arviz as az
import astropy.units as u
import numpy as np
import pandas as pd
import pytest
import xarray as xr
from test_model import toy_card, toy_tree

from diffastro_bayes import cli, errors, io
from diffastro_bayes.cli.main import build_parser
from diffastro_bayes.infer import fit, model, nuts, sbc
from diffastro_bayes.report import sbc as report_sbc

CHAINS, WARMUP, DRAWS = 2, 100, 200


@pytest.fixture(scope="module")
def toy():
    tree, card = toy_tree(), toy_card()
    return tree, card, fit.solve_map(tree, card)


@pytest.fixture(scope="module")
def toy_nuts(toy):
    tree, card, _ = toy
    return nuts.fit_nuts(tree, card, chains=CHAINS, warmup=WARMUP, draws=DRAWS, progress=False, seed=0)


@pytest.fixture(scope="module")
def toy_map_tree(toy):
    tree, _, res = toy
    return fit.fit_tree(tree, res, n_draws=200, seed=0)


def test_posterior_names_and_dims_match_map_fit(toy_nuts, toy_map_tree):
    post, ref = toy_nuts["posterior"], toy_map_tree["posterior"]
    assert set(post.data_vars) == set(ref.data_vars)
    for k in ref.data_vars:
        assert post[k].dims == ref[k].dims
        assert post[k].shape[2:] == ref[k].shape[2:]
        assert post[k].attrs["units"] == ref[k].attrs["units"]
    assert post.sizes["chain"] == CHAINS and post.sizes["draw"] == DRAWS
    # frame 0 is the identity in every draw
    np.testing.assert_array_equal(post["plate"].isel(frame=0).values, np.broadcast_to([1.0, 0, 0, 0, 1.0, 0], (CHAINS, DRAWS, 6)))
    for g in ("sample_stats", "log_likelihood", "log_prior", "observed_data", "constant_data", "truth",
              "point_estimate", "laplace_sd", "residuals"):
        assert g in toy_nuts.children, g


def test_sample_stats_and_diagnostics(toy_nuts):
    ss = toy_nuts["sample_stats"]
    for k in ("diverging", "tree_depth", "energy", "step_size", "acceptance_rate", "lp", "n_steps"):
        assert ss[k].dims == ("chain", "draw"), k
    a = toy_nuts["posterior"].attrs
    assert a["n_divergent"] == 0 == int(ss["diverging"].sum())
    for k in ("max_rhat", "min_ess_bulk", "min_ess_tail"):
        assert np.isfinite(a[k]) and "[" in a[k + "_param"]
    assert a["max_rhat"] < 1.1  # 2 short chains
    assert a["min_ess_bulk"] > 100  # of 400 draws: the whitened posterior mixes at once
    text = nuts.format_diagnostics(a)
    assert "max R-hat" in text and "pm_eta" in text
    for k, v in ss.data_vars.items():  # every variable says its unit (all pure numbers), as astropy reads it
        assert u.Unit(v.attrs["units"]) == u.dimensionless_unscaled and v.attrs["long_name"], k


def test_map_progress_bar_says_its_unit(toy, capsys):
    """The Gauss-Newton progress bar shows its last step as "step <x> µas" (not an
    identifier such as ``step_uas=``)."""
    tree, card, _ = toy
    fit.solve_map(tree, card, progress=True)
    err = capsys.readouterr().err
    assert re.search(r"step \d\.\d\de[-+]\d+ µas", err) and "step_uas" not in err


def test_sbc_labels_name_stars_by_source_id(toy):
    """SBC's parameter labels name a star by its ``source_id`` (the files' ``source``
    coordinate), and the label's ``.sel`` picks the element its index points at."""
    tree, _, res = toy
    cd = tree["constant_data"]
    ids = cd["source"].values
    assert not np.array_equal(ids, np.arange(ids.size))  # positions and ids differ on this file
    flat = nuts.flat_params(res)
    point = fit.params_dataset(res.params, res.layout, fit._coords(tree, res.layout))
    n_star = 0
    for label, i in sbc.sbc_parameters(res, cd["gmag"].values, ids):
        m = re.fullmatch(r"(\w+)\[source=(\d+)\]", label)
        if m:
            n_star += 1
            assert flat[i] == float(point[m[1]].sel(source=int(m[2]))), label
    assert n_star == 3 * res.layout.ns


def test_nuts_sd_matches_laplace_per_block(toy_nuts):
    """Whitened NUTS reproduces the Laplace sd on a nearly Gaussian toy posterior: the
    block median of NUTS sd / Laplace sd within 0.8..1.25 (the sd of one ratio from
    ~300 effective draws is ~4 %)."""
    a = toy_nuts["posterior"].attrs
    blocks = [k[len("sd_ratio_"):] for k in a if k.startswith("sd_ratio_") and "range" not in k]
    assert set(blocks) == {"eta0", "zeta0", "pm_eta", "pm_zeta", "plate"}
    for b in blocks:
        assert 0.8 <= a[f"sd_ratio_{b}"] <= 1.25, (b, a[f"sd_ratio_{b}"])


def test_arviz_works_without_conversion(toy_nuts):
    s = az.summary(toy_nuts, var_names=["pm_eta", "plate"], coords={"frame": [1, 2]})
    assert {"mean", "sd", "ess_bulk", "ess_tail", "r_hat"} <= set(s.columns)
    assert len(s) == 24 + 2 * 6
    ess = az.ess(toy_nuts, var_names=["eta0"])
    assert ess["eta0"].dims == ("source",) and np.all(ess["eta0"].values > 50)
    rh = az.rhat(toy_nuts, var_names=["zeta0"])
    assert np.all(np.abs(rh["zeta0"].values - 1) < 0.1)


def test_draws_obey_gauge_and_laplace_factor(toy, toy_nuts):
    """Every draw satisfies the gauge constraints (to roundoff, relative to the draws'
    spread), and the whitening factor reproduces the Laplace covariance (1e-8)."""
    _, _, res = toy
    lay = res.layout
    post = toy_nuts["posterior"]
    theta = nuts.pack_draws(lay, {k: post[k].values for k in post.data_vars})
    Cm = nuts.constraint_matrix(res.constraints)
    spread = np.abs(Cm) @ theta.reshape(-1, theta.shape[-1]).std(0)
    assert np.all(np.abs(theta @ Cm.T) < 1e-9 * spread)
    L = nuts.subspace_factor(res)
    var = np.sum(L * L, axis=1)
    sd_ref = np.concatenate([np.sqrt(np.einsum("sii->si", res.cov_s)).ravel(), np.sqrt(np.diag(res.cov_g))])
    np.testing.assert_allclose(np.sqrt(var), sd_ref, rtol=1e-8)
    assert L.shape[1] == lay.n_params - len(res.constraints.names)


def test_log_groups_and_psense(toy_nuts, toy_map_tree):
    for tree in (toy_nuts, toy_map_tree):
        ll, lp = tree["log_likelihood"], tree["log_prior"]
        assert ll["eta"].dims == ("chain", "draw", "obs") == ll["zeta"].dims
        assert ll.sizes["obs"] == tree["observed_data"].sizes["obs"]
        assert set(lp.data_vars) == {"eta0", "zeta0", "pm_eta", "pm_zeta", "plate"}
        assert np.all(np.isfinite(ll["eta"].values))
        ps = az.psense(tree, var_names=["pm_eta"], group="prior")
        assert np.all(np.isfinite(ps["pm_eta"].values))
    assert toy_map_tree["log_likelihood"].sizes["draw"] == 200


def _same_draws(tree):
    """The chain and draw coordinates of posterior, sample_stats, log_likelihood, log_prior agree."""
    post = tree["posterior"]
    for g in ("sample_stats", "log_likelihood", "log_prior"):
        if g in tree.children:
            for d in ("chain", "draw"):
                np.testing.assert_array_equal(tree[g][d].values, post[d].values, err_msg=f"{g}.{d}")


def test_log_groups_lie_on_the_posterior_draws(toy_nuts, toy_map_tree):
    """MAP (Laplace draws) and NUTS fits: log_likelihood and log_prior on exactly the
    posterior's chains and draws (the toy is small, so the default thinning keeps all)."""
    for tree in (toy_nuts, toy_map_tree):
        _same_draws(tree)
    assert toy_nuts["log_likelihood"].sizes["draw"] == DRAWS and toy_nuts["posterior"].attrs["thin"] == 1
    assert toy_map_tree["log_likelihood"].sizes["draw"] == toy_map_tree["posterior"].sizes["draw"] == 200


def _psense_summary(tree):
    with np.errstate(divide="ignore", invalid="ignore"):  # frame 0's plate is fixed: left out
        return az.psense_summary(tree, var_names=["pm_eta", "pm_zeta", "plate"], coords={"frame": np.arange(1, 8)})


def test_psense_summary_on_the_file_equals_the_hand_aligned_tree(tmp_path, toy_nuts):
    """arviz.psense_summary on a NUTS fit file read back as it is gives what it gives on
    a tree whose posterior is selected by hand to the draws that have a log likelihood,
    with a likelihood column (not NaN)."""
    io.write_tree(toy_nuts, tmp_path / "fit.nc")
    tree = io.read_tree(tmp_path / "fit.nc", kinds=("nuts_fit",))
    _same_draws(tree)
    ll = tree["log_likelihood"]
    sel = {"chain": ll["chain"].values, "draw": ll["draw"].values}
    hand = xr.DataTree.from_dict({"posterior": tree["posterior"].to_dataset().sel(sel),
                                  "log_likelihood": ll.to_dataset(),
                                  "log_prior": tree["log_prior"].to_dataset().sel(sel)})
    got, ref = _psense_summary(tree), _psense_summary(hand)
    pd.testing.assert_frame_equal(got, ref)
    assert np.all(np.isfinite(got[["prior", "likelihood"]].to_numpy(float)))


def test_thinning_applies_to_every_draw_group(toy, toy_nuts):
    """thin=3 keeps draws 0, 3, 6, ... of each chain in posterior, sample_stats and both log
    groups (the same draws as the unthinned run of the same seed); the diagnostics in
    the posterior attributes are those of all draws."""
    tree, card, _ = toy
    out = nuts.fit_nuts(tree, card, chains=CHAINS, warmup=WARMUP, draws=DRAWS, thin=3, progress=False, seed=0)
    _same_draws(out)
    np.testing.assert_array_equal(out["posterior"]["draw"].values, np.arange(0, DRAWS, 3))
    np.testing.assert_array_equal(out["posterior"]["pm_eta"].values, toy_nuts["posterior"]["pm_eta"].values[:, ::3])
    np.testing.assert_allclose(out["log_likelihood"]["eta"].values, toy_nuts["log_likelihood"]["eta"].values[:, ::3],
                               rtol=0, atol=1e-6)  # other batch shapes: roundoff of obs - pred (~1e-9 of z)
    np.testing.assert_array_equal(out["sample_stats"]["energy"].values, toy_nuts["sample_stats"]["energy"].values[:, ::3])
    a, ref = out["posterior"].attrs, toy_nuts["posterior"].attrs
    assert a["thin"] == 3 and a["draws"] == DRAWS and a["draws_stored"] == -(-DRAWS // 3)
    for k in ("max_rhat", "min_ess_bulk", "min_ess_tail", "sd_ratio_pm_eta", "n_divergent"):
        assert a[k] == ref[k], k
    np.testing.assert_array_equal(out["residuals"]["eta"].values, toy_nuts["residuals"]["eta"].values)
    card3 = toy_card(nuts={"thin": 3})
    assert nuts.thinning(card3, 4, 500, 20480) == 3 and nuts.thinning(card, 4, 500, 20480) == 10
    assert nuts.thinning(card, CHAINS, DRAWS, tree["observed_data"].sizes["obs"]) == 1


def test_default_thinning_keeps_the_log_likelihood_within_its_budget():
    """The default card's ~20480 observations at 4 chains x 500 draws: 655 MB of log
    likelihood for every draw; the automatic thinning (every 10th) keeps 200 draws, 66 MB."""
    assert model.loglik_bytes(4 * 500, 20480) == 655_360_000
    assert model.auto_thin(4, 500, 20480) == 10
    assert model.loglik_bytes(4 * 50, 20480) <= model.LOGLIK_BYTES < model.loglik_bytes(4 * 56, 20480)
    assert model.auto_thin(2, 200, 192) == 1 and model.auto_thin(1, 5, 10**9) == 5  # at least a draw per chain


def test_psense_summary_flags_a_prior_data_conflict(toy):
    """A proper-motion prior of 0.01 mas/yr against stars moving ~47 mas/yr (rms): the
    summary on the NUTS fit says "potential prior-data conflict" for the proper motions
    (finite prior and likelihood values, not NaN / fine)."""
    tree, _, _ = toy
    card = toy_card(priors={"pm": {"scale": 0.01}})
    out = nuts.fit_nuts(tree, card, chains=CHAINS, warmup=WARMUP, draws=DRAWS, progress=False, seed=1)
    _same_draws(out)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = az.psense_summary(out, var_names=["pm_eta", "pm_zeta"])
    assert np.all(np.isfinite(s[["prior", "likelihood"]].to_numpy(float)))
    assert (s["diagnosis"] == "potential prior-data conflict").mean() > 0.9, s["diagnosis"].value_counts()


def test_with_log_groups_aligns_older_files(toy_nuts):
    """Older files: without log groups they are computed for the posterior draws (equal to
    the fit's own); with the old first-draws-only log likelihood the posterior,
    sample_stats and log_prior are restricted to its draws."""
    from diffastro_bayes.analysis import sensitivity

    assert sensitivity.with_log_groups(toy_nuts) is toy_nuts
    bare = toy_nuts.copy()
    del bare["log_likelihood"], bare["log_prior"]
    filled = sensitivity.with_log_groups(bare)
    _same_draws(filled)
    np.testing.assert_allclose(filled["log_likelihood"]["eta"].values, toy_nuts["log_likelihood"]["eta"].values,
                               rtol=0, atol=1e-6)
    np.testing.assert_allclose(filled["log_prior"]["pm_eta"].values, toy_nuts["log_prior"]["pm_eta"].values, rtol=1e-12)
    thinned = sensitivity.with_log_groups(bare, thin=4)
    _same_draws(thinned)
    assert thinned["posterior"].sizes["draw"] == DRAWS // 4
    old = toy_nuts.copy()  # the old layout: log likelihood of the first 50 draws of each chain, draw 0..49
    old["log_likelihood"] = xr.DataTree(toy_nuts["log_likelihood"].to_dataset().isel(draw=slice(0, 50)))
    fixed = sensitivity.with_log_groups(old)
    _same_draws(fixed)
    assert fixed["posterior"].sizes["draw"] == 50
    np.testing.assert_array_equal(fixed["posterior"]["eta0"].values, toy_nuts["posterior"]["eta0"].values[:, :50])


def test_truth_in_gauge_and_residuals(toy, toy_nuts):
    tree, _, res = toy
    tg = fit.truth_in_gauge(res, tree["truth"].to_dataset())
    np.testing.assert_allclose(toy_nuts["truth"]["pm_eta"].values, np.asarray(tg["pm_eta"]))
    post = toy_nuts["posterior"]
    z = (post["pm_eta"].mean(("chain", "draw")) - toy_nuts["truth"]["pm_eta"]) / post["pm_eta"].std(("chain", "draw"))
    assert np.all(np.abs(z.values) < 5)
    r = toy_nuts["residuals"]["eta"].values / tree["constant_data"]["sigma_eta"].values
    assert 0.7 < np.std(r) < 1.3


def test_cli_solve_nuts(tmp_path, toy, toy_nuts, capsys):
    """diffastro solve --method nuts gives the API's draws and logs the convergence flags
    as exactly one WARNING line (2 x 200 toy draws: tail ESS < 400).  The CLI's handler
    writes the package logger to stderr (and does not propagate), so stderr is checked:
    with --quiet only warnings reach it."""
    tree, _, _ = toy
    io.write_tree(tree, tmp_path / "sim.nc")
    capsys.readouterr()
    rc = cli.main(["solve", str(tmp_path / "sim.nc"), "--method", "nuts", "--chains", str(CHAINS), "--warmup",
                   str(WARMUP), "--draws", str(DRAWS), "--quiet", "--out", str(tmp_path / "fit.nc")])
    assert rc == 0
    out = io.read_tree(tmp_path / "fit.nc")
    assert out["posterior"].attrs["method"] == "nuts"
    np.testing.assert_array_equal(out["posterior"]["eta0"].values, toy_nuts["posterior"]["eta0"].values)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert err == ["MCMC convergence: " + "; ".join(nuts.convergence_flags(out))]
    assert "min tail ESS" in err[0]
    assert "sbc" in build_parser().format_help()


def test_sbc_truth_lies_on_gauge_surface_with_prior_spread(toy):
    """SBC truths: on the constraint surface, prior spread elsewhere, flat blocks kept."""
    tree, _, res = toy
    base = nuts.flat_params(res)
    rng = np.random.default_rng(0)
    th = np.stack([sbc.draw_truth(rng, res, base) for _ in range(400)])
    Cm = nuts.constraint_matrix(res.constraints)
    assert np.max(np.abs(th @ Cm.T)) < 1e-12 * np.max(np.abs(th[:, 2 : res.layout.n_src * 4 : 4]))
    lay = res.layout
    np.testing.assert_array_equal(th[:, 0], base[0])  # eta0: flat prior -> kept
    pm_sd = th[:, 2 : lay.n_src * lay.ns : lay.ns].std(0) / float(res.prior.scale_s[0, 2])
    # 6 of 48 pm directions are constrained: the per-star sd shrinks by ~sqrt(1 - 3/24)
    assert 0.8 < np.median(pm_sd) < 1.05
    bad = toy_card(priors={"pm": {"family": "student_t"}})
    res_bad = fit.solve_map(tree, bad)
    with pytest.raises(errors.SBCError):
        sbc.draw_truth(rng, res_bad, base)


def test_one_chain_reuses_the_compiled_sampler(toy, toy_nuts):
    tree, card, res = toy
    s = nuts.get_sampler(res.layout, card, "whitened", CHAINS, WARMUP, DRAWS)
    out = nuts.fit_nuts(tree, card, chains=1, warmup=WARMUP, draws=DRAWS, progress=False, seed=3)
    assert nuts.get_sampler(res.layout, card, "whitened", 1, WARMUP, DRAWS) is s
    assert out["posterior"].sizes["chain"] == 1 and np.isfinite(out["posterior"].attrs["max_rhat"])


def test_unknown_preconditioner_is_a_card_error(toy):
    tree, card, _ = toy
    with pytest.raises(errors.CardError, match="preconditioner"):
        nuts.fit_nuts(tree, card, preconditioner="diagonal", progress=False)


# --- convergence flags --------------------------------------------------------------------------


def _synthetic_fit(rng, chain_offset=0.0, phi=0.0, energy_phi=0.0, n_div=0, chains=4, draws=500):
    """A NUTS-fit-like tree from synthetic draws with known defects: chain means shifted by
    ``chain_offset`` sd (R-hat), AR(1) draws with coefficient ``phi`` (ESS ~ n (1 - phi) /
    (1 + phi)), energies AR(1) with ``energy_phi`` (E-BFMI ~ 2 (1 - energy_phi)),
    ``n_div`` divergences; diagnostics by nuts.diagnostics as for a real fit."""
    def ar1(shape, a):
        e = rng.normal(size=shape)
        x = np.empty(shape)
        x[:, 0] = e[:, 0]
        for t in range(1, shape[1]):
            x[:, t] = a * x[:, t - 1] + np.sqrt(1 - a * a) * e[:, t]
        return x

    x = ar1((chains, draws, 3), phi) + chain_offset * np.arange(chains)[:, None, None]
    post = xr.Dataset({"pm_eta": (("chain", "draw", "source"), x)},
                      coords={"chain": np.arange(chains), "draw": np.arange(draws), "source": np.arange(3)})
    energy = ar1((chains, draws), energy_phi)
    div = np.zeros((chains, draws), bool)
    div.flat[:n_div] = True
    attrs = {"method": "nuts", "chains": chains, "draws": draws, "n_divergent": int(div.sum()),
             **nuts.diagnostics(post, {"pm_eta": np.ones(3)})}
    post.attrs.update(attrs)
    stats = xr.Dataset({"energy": (("chain", "draw"), energy), "diverging": (("chain", "draw"), div)})
    return xr.DataTree.from_dict({"posterior": post, "sample_stats": stats}), energy


def test_convergence_flags_on_synthetic_draws():
    """Well-mixed independent draws: no flag.  Shifted chains (R-hat ~1.1), sticky AR(1)
    draws (phi 0.9: ESS ~ 2000 x 0.05 = 105 < 400), 3 divergences and a correlated energy
    (phi 0.9: E-BFMI ~ 0.2 < 0.3): each flagged, by name, in one list; E-BFMI as
    arviz.bfmi computes it."""
    rng = np.random.default_rng(1)
    good, energy = _synthetic_fit(rng)
    assert nuts.convergence_flags(good) == []
    np.testing.assert_allclose(nuts.ebfmi(energy), az.bfmi(good)["energy"].values, rtol=1e-12)
    bad, energy = _synthetic_fit(rng, chain_offset=0.3, phi=0.9, energy_phi=0.9, n_div=3)
    flags = nuts.convergence_flags(bad)
    text = "; ".join(flags)
    assert len(flags) == 5, flags
    assert "max R-hat" in text and "pm_eta[source=" in text
    assert "min bulk ESS" in text and "min tail ESS" in text
    assert "3 divergent transitions of 2000" in text
    assert text.count("chain ") == 4 and "E-BFMI < 0.3" in text
    assert np.all(nuts.ebfmi(energy) < 0.3)


def test_convergence_flag_thresholds_are_the_stated_ones(caplog):
    """The thresholds themselves, on the stored diagnostics: R-hat 1.01 passes and 1.0101
    fails; ESS 400 passes and 399.9 fails (bulk and tail alike); one divergence fails;
    E-BFMI 0.3 passes and 0.2999 fails; a NaN R-hat is flagged.  A MAP fit has no flags.
    log_convergence writes all of them as one WARNING line."""
    base = {"method": "nuts", "chains": 4, "draws": 1000, "max_rhat": 1.01, "max_rhat_param": "eta0[source=1]",
            "min_ess_bulk": 400.0, "min_ess_bulk_param": "eta0[source=2]", "min_ess_tail": 400.0,
            "min_ess_tail_param": "pm_eta[source=3]", "n_divergent": 0, "bfmi": np.array([0.3, 0.9])}

    def flags(**kw):
        return nuts.convergence_flags(xr.DataTree.from_dict({"posterior": xr.Dataset(attrs={**base, **kw})}))

    assert flags() == []
    assert flags(max_rhat=1.0101) == ["max R-hat 1.0101 > 1.01 (eta0[source=1])"]
    assert flags(max_rhat=float("nan"))[0].startswith("max R-hat nan")
    assert flags(min_ess_bulk=399.9) == ["min bulk ESS 400 < 400 (eta0[source=2])"]
    assert flags(min_ess_tail=399.9) == ["min tail ESS 400 < 400 (pm_eta[source=3])"]
    assert flags(n_divergent=1) == ["1 divergent transition of 4000"]
    assert flags(bfmi=np.array([0.9, 0.2999])) == ["E-BFMI < 0.3 (chain 1: 0.30)"]
    map_tree = xr.DataTree.from_dict({"posterior": xr.Dataset(attrs={**base, "method": "map", "max_rhat": 2.0})})
    assert nuts.convergence_flags(map_tree) == []
    bad = xr.DataTree.from_dict({"posterior": xr.Dataset(attrs={**base, "max_rhat": 1.2, "n_divergent": 2})})
    with caplog.at_level("WARNING", logger="diffastro_bayes.infer.nuts"):
        assert len(nuts.log_convergence(bad)) == 2
    recs = [r for r in caplog.records if r.name == "diffastro_bayes.infer.nuts"]
    assert len(recs) == 1 and recs[0].levelname == "WARNING" and "\n" not in recs[0].getMessage()
    assert recs[0].getMessage() == "MCMC convergence: max R-hat 1.2000 > 1.01 (eta0[source=1]); 2 divergent transitions of 4000"


def test_nuts_fit_records_ebfmi_on_all_draws(toy_nuts):
    a, ss = toy_nuts["posterior"].attrs, toy_nuts["sample_stats"]
    np.testing.assert_allclose(a["bfmi"], az.bfmi(toy_nuts)["energy"].values, rtol=1e-12)  # thin = 1 here
    assert a["min_bfmi"] == a["bfmi"].min() > 0.3
    nc = toy_card()["nuts"]
    assert a["kernel"] == "HMC" and a["jitter"] == nc["jitter"] and a["trajectory_length"] == nc["trajectory_length"]
    assert ss["step_size"].dims == ("chain", "draw")


def test_jitter_varies_the_trajectory_or_the_step(toy, toy_nuts):
    """Whitened HMC (the default kernel): each draw integrates for trajectory_length x
    U(1 - j, 1 + j), so its leapfrog count lies in ceil((1 -+ j) T / eps) and varies (j = 0:
    the one count ceil(T / eps)); j > 0 is the module's shared run (the card's default
    j = 0.2, both chains).  NUTS (nuts.whitened_kernel = "nuts"): after warm-up every draw's
    step size lies within 1 -+ j of the adapted one and varies; j = 0: one step size."""
    tree, _, _ = toy
    T = toy_card()["nuts"]["trajectory_length"]
    j_default = toy_card()["nuts"]["jitter"]
    a = toy_nuts["posterior"].attrs
    assert j_default > 0 and a["jitter"] == j_default and a["kernel"] == "HMC"
    for j in (0.0, j_default):
        if j == 0:
            out = nuts.fit_nuts(tree, toy_card(nuts={"jitter": j}), chains=1, warmup=WARMUP, draws=100,
                                progress=False, seed=2)
        else:
            out = toy_nuts
        ss = out["sample_stats"]
        for c in range(ss.sizes["chain"]):
            eps, n = ss["step_size"].values[c], ss["n_steps"].values[c]
            assert np.ptp(eps) == 0  # HMC: the adapted step size, fixed after warm-up
            lo, hi = np.ceil((1 - j) * T / eps[0] - 1e-9), np.ceil((1 + j) * T / eps[0] + 1e-9)
            assert np.all((n >= lo) & (n <= hi)), (n.min(), n.max(), lo, hi)
            assert (np.ptp(n) == 0) if j == 0 else (hi > lo and np.ptp(n) >= 0.5 * (hi - lo))
    for j in (0.0, 0.5):
        out = nuts.fit_nuts(tree, toy_card(nuts={"jitter": j, "whitened_kernel": "nuts"}), chains=1, warmup=WARMUP,
                            draws=100, progress=False, seed=2)
        assert out["posterior"].attrs["kernel"] == "NUTS"
        eps = out["sample_stats"]["step_size"].values[0]
        if j == 0:
            assert np.ptp(eps) == 0
        else:  # U(0.5, 1.5) x nominal: the extremes of 100 draws span a ratio near 3
            mid = 0.5 * (eps.max() + eps.min())
            assert 2.0 < eps.max() / eps.min() < 3.0 and np.all(np.abs(eps / mid - 1) <= 0.5 + 0.05)
    for bad in ({"jitter": 1.0}, {"whitened_kernel": "mala"}, {"trajectory_length": 0.0}):
        with pytest.raises(errors.CardError, match=next(iter(bad))):
            toy_card(nuts=bad)


def test_report_nuts_section(tmp_path, toy_nuts, toy_map_tree):
    """The report's NUTS section for a NUTS fit (none for the MAP fit): the flag line (the
    toy's 2 x 200 draws have a tail ESS below 400), the diagnostics table, and rank, trace
    and ESS figures drawn by arviz_plots (PNG; warnings are errors in the tests)."""
    from diffastro_bayes.report import nuts as report_nuts
    from diffastro_bayes.report import page

    parts, files = page.nuts_sections({"toy NUTS": toy_nuts, "toy MAP": toy_map_tree}, tmp_path)
    assert sorted(files) == ["nuts_toy_NUTS_ess.png", "nuts_toy_NUTS_rank.png", "nuts_toy_NUTS_trace.png"]
    for name in files:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = "\n".join(parts)
    flags = nuts.convergence_flags(toy_nuts)
    assert flags and "Convergence warning" in text and all(html.escape(f) in text for f in flags)
    assert "toy MAP" not in text and text.count("<h3>") == 1
    small = report_nuts.worst_parameters(toy_nuts)
    a = toy_nuts["posterior"].attrs
    assert any(a["min_ess_tail_param"] in k for k in small["posterior"].data_vars)
    var, sel = report_nuts.parse_param(toy_nuts["posterior"].to_dataset(), a["min_ess_tail_param"])
    v = toy_nuts["posterior"][var].sel(sel)
    tail = az.ess(v.to_dataset(name="x"), method="tail")["x"].item()
    assert tail == pytest.approx(a["min_ess_tail"], rel=1e-9)  # the named parameter holds the minimum


# --- SBC power -----------------------------------------------------------------------------------


def test_rank_bin_probs_match_simulated_ranks():
    """The binomial-mixture rank distribution of a miscalibrated posterior against ranks
    counted from simulated draws (truth ~ N(0, 1), 99 draws ~ N(0.3, 0.7^2)): each of 10
    bins within 5 binomial sd of 20000 simulations."""
    rng = np.random.default_rng(3)
    n, L = 20000, 99
    x = rng.normal(size=n)
    ranks = np.sum(rng.normal(0.3, 0.7, size=(n, L)) < x[:, None], axis=1)
    freq = np.bincount(ranks * 10 // (L + 1), minlength=10) / n
    p = sbc.rank_bin_probs(L, 10, sd_ratio=0.7, bias=0.3)
    assert abs(p.sum() - 1) < 1e-9
    np.testing.assert_array_less(np.abs(freq - p), 5 * np.sqrt(p * (1 - p) / n))
    np.testing.assert_allclose(sbc.rank_bin_probs(L, 20), np.full(20, 0.05), atol=1e-9)


@pytest.mark.parametrize("n_sims, kw", [(100, {"sd_ratio": 0.7}), (50, {"bias": 0.7}), (25, {"sd_ratio": 2.5})])
def test_sbc_power_matches_monte_carlo(n_sims, kw):
    """The power of one parameter's rank test (Bonferroni share of 0.01 over 30 parameters)
    against the rejection rate of 4000 SBC runs simulated independently with that
    miscalibration (truths, binomial ranks, scipy's chi-square test): within 0.04 (the
    Monte Carlo sd of each is <= 0.008; the noncentral chi-square misses the (50, bias)
    case by 0.06)."""
    from scipy import stats as sps

    rng = np.random.default_rng(4)
    L, P, reps = 99, 30, 4000
    b = sbc.n_bins_for(n_sims, L)
    x = rng.normal(size=(reps, n_sims))
    u = sps.norm.cdf((x - kw.get("bias", 0.0)) / kw.get("sd_ratio", 1.0))
    ranks = rng.binomial(L, u)
    counts = np.stack([np.bincount(r * b // (L + 1), minlength=b) for r in ranks])
    rate = np.mean(sps.chisquare(counts, axis=1).pvalue <= 0.01 / P)
    power = sbc.sbc_power(n_sims, L, P, **kw)
    assert 0.1 < power < 0.99 and abs(rate - power) < 0.04, (rate, power)


def test_sbc_verdict_needs_power_to_pass():
    """4 simulations (the issue's example) cannot PASS: INCONCLUSIVE, with the power
    stated; PASS needs n_sims_needed (the test then detects an sd off by x2 either way at
    80 % power, and one simulation fewer does not); a rejection is a FAIL at any N."""
    v4 = sbc.verdict(4, 99, 30, p_bonferroni=1.0)
    assert v4["verdict"] == "INCONCLUSIVE" and v4["passed"] == 0 and v4["uniform"] == 1
    assert not np.isfinite(v4["detectable_sd_narrow"])  # 2 bins see no width error at all
    need = v4["n_sims_needed"]
    assert 20 < need <= 100  # the default --n-sims 100 can PASS
    ok = sbc.verdict(need, 99, 30, p_bonferroni=0.5)
    assert ok["verdict"] == "PASS" and ok["passed"] == 1
    assert ok["detectable_sd_narrow"] <= 2.0 and ok["detectable_sd_wide"] <= 2.0
    assert min(sbc.sbc_power(need, 99, 30, sd_ratio=0.5), sbc.sbc_power(need, 99, 30, sd_ratio=2.0)) >= 0.8
    assert sbc.verdict(need - 1, 99, 30, p_bonferroni=0.5)["verdict"] == "INCONCLUSIVE"
    assert sbc.verdict(4, 99, 30, p_bonferroni=0.001)["verdict"] == "FAIL"
    line = sbc.power_statement({"n_sims": 4, **v4})
    assert "with 4 simulations" in line and f">= {need} simulations" in line and "none" in line


# --- slow checks --------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.calibration
def test_done_when_reduced_scenario(small_sim, small_card):
    """The issue's "done when" on the reduced full model (conftest.SMALL: ~150 stars,
    ~1400 parameters, calibration on), 4 chains x 1000 draws after 200 warm-up:
    max R-hat <= 1.01, min bulk ESS >= 400, no divergences, every block's median NUTS sd
    / Laplace sd in 0.9..1.1; z-scores of the free parameters against the gauge-projected
    truth as the MAP's: |mean| < 0.15, sd in 0.85..1.15 (one seed, ~1400 correlated
    values), and within 0.02 (mean) and 3 % (sd) of the Laplace z-scores.

    1000 draws per chain, not the card's 500: NUTS on a ~1400-dimensional near-isotropic
    Gaussian mixes |z|^2 more slowly than z (tail ESS ~ draws / 2), and with 4 x 500
    draws the maximum folded R-hat over 1400 parameters is ~1.015 even for an exactly
    Gaussian target (checked with a standard normal potential)."""
    tree = nuts.fit_nuts(small_sim, small_card, chains=4, warmup=200, draws=1000, progress=False, seed=0)
    a = tree["posterior"].attrs
    assert a["max_rhat"] <= 1.01, a["max_rhat_param"]
    assert a["min_ess_bulk"] >= 400, a["min_ess_bulk_param"]
    assert a["n_divergent"] == 0
    for k, v in a.items():
        if k.startswith("sd_ratio_") and "range" not in k:
            assert 0.9 <= v <= 1.1, (k, v)
    post, truth, mp, lsd = tree["posterior"], tree["truth"], tree["point_estimate"], tree["laplace_sd"]
    z, zl = [], []
    for k in post.data_vars:
        sd = post[k].std(("chain", "draw"))
        m = np.asarray(sd.values) > 0
        z.append(((post[k].mean(("chain", "draw")) - truth[k]) / sd).values[m])
        zl.append(((mp[k] - truth[k]) / lsd[k]).values[m])
    z, zl = np.concatenate(z), np.concatenate(zl)
    assert abs(z.mean()) < 0.15 and 0.85 < z.std() < 1.15, (z.mean(), z.std())
    assert abs(z.mean() - zl.mean()) < 0.02 and abs(z.std() / zl.std() - 1) < 0.03, (z.mean(), zl.mean(), z.std(), zl.std())


@pytest.mark.slow
def test_student_t_likelihood_with_nuts():
    """Robust likelihood: Student-t NUTS runs on toy data with 2 % 20-sigma outliers, mixes,
    and its sd stays within 0.7..1.4 of the (Fisher-information) Laplace sd."""
    tree = toy_tree(seed=5)
    rng = np.random.default_rng(5)
    od = tree["observed_data"].to_dataset()
    bad = rng.random(od.sizes["obs"]) < 0.02
    od["eta"] = od["eta"] + bad * 20 * tree["constant_data"]["sigma_eta"]
    tree["observed_data"] = od
    card = toy_card(model={"likelihood": "student_t"})
    out = nuts.fit_nuts(tree, card, chains=2, warmup=150, draws=300, progress=False, seed=1)
    a = out["posterior"].attrs
    assert a["likelihood"] == "student_t" and a["n_divergent"] == 0 and a["max_rhat"] < 1.05
    for k, v in a.items():
        if k.startswith("sd_ratio_") and "range" not in k:
            assert 0.7 <= v <= 1.4, (k, v)


@pytest.mark.slow
def test_preconditioners_agree_on_toy(toy):
    """dense_mass and plain NUTS run and give the same names; dense_mass agrees with the
    Laplace sd within 0.8..1.25 per block (plain NUTS without constraints samples the
    prior-regularised gauge directions, so only its finiteness is checked)."""
    tree, card, _ = toy
    for pre in ("dense_mass", "plain"):
        out = nuts.fit_nuts(tree, card, chains=1, warmup=200, draws=200, preconditioner=pre, progress=False)
        a = out["posterior"].attrs
        assert a["preconditioner"] == pre and np.isfinite(a["min_ess_bulk"])
        if pre == "dense_mass":
            assert all(0.8 <= v <= 1.25 for k, v in a.items() if k.startswith("sd_ratio_") and "range" not in k)


@pytest.mark.slow
def test_parallel_chains_on_several_devices(tmp_path):
    """With a device per chain the chains run in parallel (pmap) and give valid output."""
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_model import toy_tree, toy_card
        from diffastro_bayes.infer import nuts
        out = nuts.fit_nuts(toy_tree(), toy_card(), chains=2, warmup=100, draws=100, progress=False)
        a = out["posterior"].attrs
        assert a["chain_method"] == "parallel" and a["n_divergent"] == 0, a
        print("ok", a["max_rhat"])
    """)
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu",
           "PATH": "/usr/bin:/bin", "DIFFASTRO_JAX_CACHE": os.environ["DIFFASTRO_JAX_CACHE"]}  # conftest's folder
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900, check=False)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-3000:]


@pytest.mark.slow
@pytest.mark.calibration
def test_sbc_reduced(tmp_path):
    """SBC on the small SBC scenario (full model with calibration, ~95 stars), 25
    simulations of whitened NUTS: every parameter's rank chi-square passes at the
    Bonferroni-corrected p > 0.01 (uniform; too few simulations for a PASS), and the
    ECDF-PIT plot is written."""
    tree = sbc.run_sbc(sbc.sbc_card(), 25, seed=0, progress=False)
    assert tree.attrs["n_sims"] >= 23
    assert tree.attrs["uniform"] == 1, sbc.format_sbc(tree)
    # 25 simulations are too few to call a PASS (sbc.verdict): uniform, but INCONCLUSIVE
    assert tree.attrs["verdict"] == "INCONCLUSIVE" and "power:" in sbc.format_sbc(tree)
    assert report_sbc.plot_sbc(tree, tmp_path / "sbc.png") in ("arviz_plots.plot_ecdf_pit", "matplotlib")
    assert (tmp_path / "sbc.png").stat().st_size > 1000
