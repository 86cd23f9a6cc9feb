"""The paper's two target tests (issue 14, item 3): the line fit against numpy's, the
study tables on a tiny problem, and (slow) the full-size run behind the README's table."""

from __future__ import annotations

import os

import numpy as np
import pytest
from conftest import TINY

from diffastro_bayes import cards
from diffastro_bayes.analysis import target_study as ts
from diffastro_bayes.physics import constants as C

FLAT = {"priors": {k: {"family": "flat"} for k in ("positions", "pm", "plate_linear", "plate_offset", "cal")}}


def test_linear_fit_matches_numpy_polyfit():
    rng = np.random.default_rng(0)
    x = np.linspace(0.0, 3.0, 9)
    err = 0.1 + 0.2 * rng.random(9)
    y = 1.5 + 2.5 * x + err * rng.standard_normal(9)
    f = ts.linear_fit(x, y, err)
    (b, a), cov = np.polyfit(x, y, 1, w=1 / err, cov="unscaled")
    np.testing.assert_allclose([f["slope"], f["intercept"]], [b, a], rtol=1e-10)
    np.testing.assert_allclose([f["slope_err"], f["intercept_err"]], np.sqrt(np.diag(cov)), rtol=1e-10)
    np.testing.assert_allclose(f["chi2_dof"] * 7, np.sum(((y - a - b * x) / err) ** 2), rtol=1e-10)


def test_study_tables_on_a_tiny_field():
    d = {k: dict(v) for k, v in TINY.items()}
    card = cards.card_from_dict({**d, **FLAT, "targets": {"n": 6, "gmag": 13.0}})
    a = ts.noise_scale_study(card, scales=(1.0, 2.0), seeds=[0])
    one, two = (a[a.noise_scale == s].reset_index(drop=True) for s in (1.0, 2.0))
    # flat priors: the estimator is linear in the noise, so the Laplace sd doubles (to 1e-6)
    # and the errors (the same noise realisation, doubled) follow
    np.testing.assert_allclose(two.sd_uas / one.sd_uas, 2.0, rtol=1e-6)
    assert np.corrcoef(one.error_uas, two.error_uas)[0, 1] > 0.99
    b = ts.distance_study(card, seeds=[0], n_targets=6, n_bins=2)
    s = ts.summarise(b, ["distance_bin", "axis"])
    assert set(s.axis) == {"eta0", "zeta0"} and s.n.sum() == 12
    assert np.all(s.sd_frame_uas < s.sd_laplace_uas) and np.all(np.isfinite(s.ratio))
    assert b.radius_deg.max() > 0.2  # the line runs beyond the field's edge (0.2 deg)


def test_redraw_noise_keeps_the_field_and_draws_new_noise(tiny_sim):
    """Only the noise changes: observed - noise is the same to the bit's rounding (1e-9 uas),
    the new noise has the file's sigmas (sd of noise / sigma 1 within 4 / sqrt(2 n)), the
    unmeasured coordinates stay NaN, and the input tree is untouched."""
    od0 = tiny_sim["observed_data"]["eta"].values.copy()
    new = ts.redraw_noise(tiny_sim, np.random.default_rng(0))
    np.testing.assert_array_equal(tiny_sim["observed_data"]["eta"].values, od0)
    for k in ("eta", "zeta"):
        old_clean = tiny_sim["observed_data"][k].values - tiny_sim["truth/effects"][f"noise_{k}"].values
        new_clean = new["observed_data"][k].values - new["truth/effects"][f"noise_{k}"].values
        np.testing.assert_allclose(new_clean, old_clean, rtol=0, atol=1e-9 * C.UAS2RAD, equal_nan=True)
        np.testing.assert_array_equal(np.isnan(new["observed_data"][k].values),
                                      np.isnan(tiny_sim["observed_data"][k].values))
        z = new["truth/effects"][f"noise_{k}"].values / tiny_sim["constant_data"][f"sigma_{k}"].values
        z0 = tiny_sim["truth/effects"][f"noise_{k}"].values / tiny_sim["constant_data"][f"sigma_{k}"].values
        z, z0 = z[np.isfinite(z)], z0[np.isfinite(z0)]
        assert abs(z.std() - 1) < 4 / np.sqrt(2 * z.size) and abs(z.mean()) < 4 / np.sqrt(z.size)
        assert abs(np.corrcoef(z, z0)[0, 1]) < 4 / np.sqrt(z.size)  # a new draw, not the old one


def test_redraw_noise_refuses_outliers(tiny_sim):
    from diffastro_bayes import errors

    s = tiny_sim.copy()
    eff = s["truth/effects"].to_dataset().copy()
    eff["outlier"] = eff["outlier"].copy(data=np.r_[1, np.zeros(eff.sizes["obs"] - 1)].astype(np.int8))
    s["truth/effects"] = eff
    with pytest.raises(errors.SimulationError, match="outliers"):
        ts.redraw_noise(s, np.random.default_rng(0))


@pytest.mark.slow
def test_paper_target_tests(tmp_path):
    """The target tests at the size ``diffastro paper`` runs them (``report.paper.TARGET_TESTS``:
    the default card, 50 targets of G = 13 on a line along scan to 0.24 deg, held out;
    (a) 4 noise scales, one seed (the same noise, scaled), (b) 41 seeds in 5 distance bins,
    (c) the fixed-field Laplace check, ``seeds_redraw`` x ``n_redraws`` noise redraws).
    The sd grows with the noise scale with a significant slope (> 5 of its sd) and an
    intercept within 3 sd of 0 (a direct proportionality); the Laplace sd's frame part is
    larger in the outermost distance bin than in the innermost (seeds without a weak frame
    mode, ``target_study.weak_frame_seeds``); the Laplace sd against the
    actual scatter per bin (c) is not refuted at 10 % (``report.paper.target_findings``).  ``pytest -m slow
    tests/test_target_study.py -s -k paper`` (``DIFFASTRO_TARGET_TESTS_OUT=DIR`` keeps the
    tables and the figure; ~30 min for (a) and (b) and ~15 s per redraw of (c) on 2 cores under load)."""
    import pandas as pd

    from diffastro_bayes.report.paper import TARGET_TESTS as S
    from diffastro_bayes.report.paper import target_findings
    from diffastro_bayes.report.targets import run_target_tests

    out = os.environ.get("DIFFASTRO_TARGET_TESTS_OUT", str(tmp_path))
    card = cards.load_card(S["card"], S["overrides"])
    r = run_target_tests(card, out, scales=S["scales"], seeds_noise=S["seeds_noise"],
                         seeds_distance=S["seeds_distance"], n_targets=S["n_targets"], n_bins=S["n_bins"],
                         seeds_redraw=S["seeds_redraw"], n_redraws=S["n_redraws"])
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        for k in ("noise", "distance", "fits", "redraw"):
            print(f"\n{k}:\n{r[k].to_string(index=False, float_format=lambda v: f'{v:.4g}')}")
    f = r["fits"]
    for _, row in f[f.test == "a: noise scale"].iterrows():
        assert row.slope > 5 * row.slope_err and abs(row.intercept) < 3 * row.intercept_err + 1e-9
    # the Laplace sd's frame part is larger at the edge than at the centre, in the seeds without a weak
    # frame mode (those, a third or more, are flat in distance and dominate the pooled rms: README)
    rows = ts.bin_distances(pd.read_csv(os.path.join(out, "target_tests_distance_rows.csv")), S["n_bins"])
    normal = ts.summarise(rows[~rows.seed.isin(ts.weak_frame_seeds(rows))], ["distance_bin", "axis"])
    for _, g in normal.groupby("axis"):
        g = g.sort_values("radius_deg")
        assert g.sd_frame_uas.iloc[-1] > g.sd_frame_uas.iloc[0]
    assert target_findings(r).iloc[2]["reproduced"] != "no"

@pytest.mark.slow
def test_laplace_sd_matches_the_scatter_of_actual_errors_per_distance_bin():
    """The fixed-field check of ``diffastro paper`` (c) at a reduced size: the study's card on
    the tiny field (``report.paper.QUICK_TARGET_TESTS``: 4 transits x 4 columns, G < 14, flat
    calibration prior, 1000 mas/yr pm prior), 20 G = 13 targets on the line to 0.24 deg in 5
    distance bins, fields (seeds) 0 and 1, 60 noise redraws each; the frame and the targets
    solved again for every redraw.  The weak pm prior matters: with the package default's 47
    mas/yr (``conftest.TINY``) it, not the data, decides a target's pm on this 12 h field, and
    at a fixed truth a prior's pull makes the MAP's scatter smaller than the posterior sd and
    biased (innermost AL bin 0.90 +- 0.03, per-bin mean error up to +0.5 sd): this check
    compares the Laplace sd with the noise's scatter only where the priors are weak.
    Power: the bootstrap se of the ratio is ~4 % per bin here (4 targets a bin; their frame
    error is shared), so this size cannot *show* 10 % (that needs se <= ~2.5 %: the full-size
    run in the README) but it refutes a Laplace sd 20 % off in any bin.  Asserted: the verdict
    is not "no" (no bin more than 10 % off by more than 2 se), at that power.
    ``pytest -m slow tests/test_target_study.py -s -k scatter_of_actual`` (~6 min under load)."""
    import pandas as pd

    from diffastro_bayes.report.paper import QUICK_TARGET_TESTS as Q

    card = cards.load_card(Q["card"], Q["overrides"])
    rows = ts.redraw_study(card, seeds=(0, 1), n_redraws=60, n_targets=20, n_bins=5)
    s = ts.redraw_summary(rows)
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print("\n" + s.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
        print(ts.redraw_summary(rows, ("seed", "distance_bin", "axis"))[
            ["seed", "distance_bin", "axis", "ratio", "ratio_err", "mean_z", "mean_z_err"]].to_string(index=False))
    assert len(s) == 10 and s.n_fields.eq(2).all() and s.n_redraws.eq(60).all()
    assert s.ratio_err.max() < 0.06  # the power stated above
    assert ts.verdict(s.ratio, s.ratio_err) != "no"


def _synthetic_study(rng, n_seeds, inflate=1.0):
    """Study tables from errors drawn with a known sd (sd = 10 + 20 r uas, r in deg), the
    Laplace sd stated as that sd and the actual errors ``inflate`` times wider."""
    import pandas as pd

    r = np.linspace(0.0, 0.24, 50)
    rows = []
    for scale in (1.0, 2.0):
        sd = np.tile(scale * (10.0 + 20.0 * r), n_seeds * 2)
        rows.append(pd.DataFrame({"noise_scale": scale, "seed": np.repeat(np.arange(n_seeds), 100),
                                  "axis": np.tile(np.repeat(ts.AXES, 50), n_seeds), "radius_deg": np.tile(r, 2 * n_seeds),
                                  "sd_uas": sd, "sd_own_uas": sd, "sd_frame_uas": 0.0 * sd,
                                  "error_uas": inflate * sd * rng.standard_normal(sd.size)}))
    df = pd.concat(rows, ignore_index=True)
    one = df[df.noise_scale == 1.0].copy()
    one["distance_bin"] = np.minimum((one.radius_deg / 0.24 * 5).astype(int), 4)
    a, b = ts.summarise(df, ["noise_scale", "axis"]), ts.summarise(one, ["distance_bin", "axis"])
    return {"noise": a, "distance": b, "fits": ts.fits_table(a, b)}


def _synthetic_redraws(rng, n_fields=3, n_redraws=60, inflate=1.0, frame_share=0.6):
    """A :func:`ts.redraw_study` table with known truth: 5 bins x 10 targets per field and
    axis; each redraw's error = a frame part common to the bin's targets (variance share
    ``frame_share``) + independent own noise; the Laplace sd states the total, the actual
    errors are ``inflate`` times wider.  Also the bin's joint covariance (per unit sd)."""
    import pandas as pd

    n_t = 50
    r = np.linspace(0.0, 0.24, n_t)
    k = np.minimum((r / 0.24 * 5).astype(int), 4)
    sd = 10.0 + 20.0 * r
    rows = []
    for f in range(n_fields):
        scale = 4.0 ** f  # fields with very different sd (a weak frame): each against its own
        for axis in ts.AXES:
            common = rng.standard_normal((n_redraws, 5))[:, k]
            e = inflate * sd * scale * (np.sqrt(frame_share) * common
                                        + np.sqrt(1 - frame_share) * rng.standard_normal((n_redraws, n_t)))
            rows.append(pd.DataFrame({"seed": f, "redraw": np.repeat(np.arange(n_redraws), n_t), "axis": axis,
                                      "source_id": np.tile(np.arange(n_t), n_redraws),
                                      "radius_deg": np.tile(r, n_redraws), "error_uas": e.ravel(),
                                      "sd_uas": np.tile(sd * scale, n_redraws), "distance_bin": np.tile(k, n_redraws),
                                      "bin_deg": np.tile((k + 0.5) * 0.048, n_redraws)}))
    cov = frame_share + (1 - frame_share) * np.eye(10)
    return pd.concat(rows, ignore_index=True), cov


def test_redraw_summary_ratio_and_its_bootstrap_error():
    """The fixed-field ratio on synthetic redraws of known sd: it recovers the inflation
    (to 4 of its standard errors), and its bootstrap error (redraws resampled within each
    field, targets of a redraw together) matches the replication scatter of the ratio over
    30 replications (to 30 %: the sd of 30 values is known to ~13 %) and the closed form
    ``ratio_error_per_redraw / sqrt(K F)`` (to 25 %).  Independent errors would understate it
    ~2x here (frame share 0.6, 10 targets a bin)."""
    rng = np.random.default_rng(3)
    ratios, errs = [], []
    for _ in range(30):
        df, cov = _synthetic_redraws(rng, n_fields=3, n_redraws=40, inflate=1.2)
        s = ts.redraw_summary(df, n_boot=300)
        ratios.append(s.ratio.to_numpy())
        errs.append(s.ratio_err.to_numpy())
    ratios, errs = np.asarray(ratios), np.asarray(errs)
    scatter = ratios.std(0, ddof=1)
    assert np.all(np.abs(ratios.mean(0) - 1.2) < 4 * scatter / np.sqrt(30))
    np.testing.assert_allclose(errs.mean(0), scatter, rtol=0.3)
    closed = 1.2 * ts.ratio_error_per_redraw(cov) / np.sqrt(40 * 3)
    np.testing.assert_allclose(errs.mean(0), closed, rtol=0.25)
    assert closed > 1.8 * 1.2 / np.sqrt(2 * 40 * 3 * 10)  # what independent targets would give
    assert set(s.columns) >= {"ratio_lo", "ratio_hi", "mean_z", "mean_z_err", "n_fields", "n_redraws", "n_solves", "n_targets"}
    assert s.n_fields.eq(3).all() and s.n_redraws.eq(40).all() and s.n_solves.eq(120).all() and s.n_targets.eq(10).all()
    np.testing.assert_allclose(ts.ratio_error_per_redraw(np.eye(10)), 1 / np.sqrt(20))
    np.testing.assert_allclose(ts.ratio_error_per_redraw(np.ones((10, 10))), 1 / np.sqrt(2))


def test_verdict_shows_refutes_or_leaves_open():
    assert ts.verdict([1.02, 0.97], [0.02, 0.015]) == "yes"  # |off| + 2 se <= 0.10 everywhere
    assert ts.verdict([1.02, 0.93], [0.02, 0.02]) == "inconclusive"  # 0.07 + 0.04 > 0.10
    assert ts.verdict([1.02, 0.80], [0.02, 0.03]) == "no"  # 0.20 - 0.06 > 0.10
    assert ts.verdict([1.0], [0.06]) == "inconclusive"  # not known well enough to show 10 %


def test_target_findings_follow_their_criteria():
    """The paper's target-test verdicts (report.paper.target_findings) on synthetic errors of
    known sd: over seeds, Laplace right -> "yes" (160 seeds: known to ~1.8 %), 30 % too small
    -> "no", 2 seeds -> "inconclusive"; with the fixed-field check (``redraw``) that decides:
    right -> "yes", 30 % off -> "no", too few redraws -> "inconclusive"."""
    from diffastro_bayes.report.paper import target_findings

    rng = np.random.default_rng(1)
    study = _synthetic_study(rng, 160)
    good = target_findings(study).set_index("finding")["reproduced"]
    assert list(good) == ["yes", "yes", "yes"]
    d = study["distance"]
    assert np.all(np.abs(d.ratio - 1) < 4 * d.ratio_err) and np.all(np.abs(d.z_sd - 1) < 4 * d.z_sd_err)
    wide = _synthetic_study(rng, 40, inflate=1.3)
    assert target_findings(wide).iloc[2]["reproduced"] == "no"
    assert np.all(np.abs(wide["distance"].z_sd - 1.3) < 4 * wide["distance"].z_sd_err)
    few = _synthetic_study(rng, 2)
    assert np.all(few["distance"].ratio_err > 0.05)
    assert target_findings(few).iloc[2]["reproduced"] == "inconclusive"
    for inflate, n_redraws, expect in ((1.0, 400, "yes"), (1.3, 100, "no"), (1.0, 10, "inconclusive")):
        df, _ = _synthetic_redraws(rng, n_fields=2, n_redraws=n_redraws, inflate=inflate)
        row = target_findings({**few, "redraw": ts.redraw_summary(df, n_boot=300)}).iloc[2]
        assert row["reproduced"] == expect, (inflate, n_redraws, row["this package"])
        assert "fixed fields" in row["this package"]


def test_weak_frame_seeds_are_those_far_above_the_median():
    import pandas as pd

    frame = [10.0, 11.0, 9.0, 100.0, 10.0, 29.0, 31.0]  # AL frame sd per seed [uas]; the median is 11
    df = pd.concat([pd.DataFrame({"seed": k, "axis": axis, "sd_frame_uas": [f, f]})
                    for k, f in enumerate(frame) for axis in ts.AXES], ignore_index=True)
    assert ts.weak_frame_seeds(df) == [3] and ts.weak_frame_seeds(df, factor=2.5) == [3, 5, 6]
