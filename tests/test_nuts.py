"""NUTS fits: format (ArviZ-native, MAP-fit names), geometry, diagnostics, SBC.

Fast tests share one whitened run on the toy problem of ``test_model`` (24 stars, 8
frames, no calibration; 2 chains x 200 draws); the slow ones check the issue's "done
when" numbers on the reduced full-model scenario of ``conftest.SMALL`` and run a
reduced SBC.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import arviz as az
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


def test_cli_solve_nuts(tmp_path, toy, toy_nuts):
    tree, _, _ = toy
    io.write_tree(tree, tmp_path / "sim.nc")
    rc = cli.main(["solve", str(tmp_path / "sim.nc"), "--method", "nuts", "--chains", str(CHAINS), "--warmup",
                   str(WARMUP), "--draws", str(DRAWS), "--quiet", "--out", str(tmp_path / "fit.nc")])
    assert rc == 0
    out = io.read_tree(tmp_path / "fit.nc")
    assert out["posterior"].attrs["method"] == "nuts"
    np.testing.assert_array_equal(out["posterior"]["eta0"].values, toy_nuts["posterior"]["eta0"].values)
    assert "sbc" in build_parser().format_help()


def test_sbc_truth_lies_on_gauge_surface_with_prior_spread(toy):
    """SBC truths: on the constraint surface, prior spread elsewhere, flat blocks kept."""
    tree, card, res = toy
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
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-3000:]


@pytest.mark.slow
@pytest.mark.calibration
def test_sbc_reduced(tmp_path):
    """SBC on the small SBC scenario (full model with calibration, ~95 stars), 25
    simulations of whitened NUTS: every parameter's rank chi-square passes at the
    Bonferroni-corrected p > 0.01, and the ECDF-PIT plot is written."""
    tree = sbc.run_sbc(sbc.sbc_card(), 25, seed=0, progress=False)
    assert tree.attrs["n_sims"] >= 23
    assert tree.attrs["passed"] == 1, sbc.format_sbc(tree)
    assert report_sbc.plot_sbc(tree, tmp_path / "sbc.png") in ("arviz_plots.plot_ecdf_pit", "matplotlib")
    assert (tmp_path / "sbc.png").stat().st_size > 1000
