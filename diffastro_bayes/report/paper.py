"""The paper study: the twelve experiments of Abbas et al. (2017) and their findings."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd
import xarray as xr

from diffastro_bayes import cards, errors, io, simulate
from diffastro_bayes.analysis import diagnostics, forecast
from diffastro_bayes.analysis import target_study as ts
from diffastro_bayes.errors import ReportError
from diffastro_bayes.infer import fit
from diffastro_bayes.io.atomic import make_output_dir, write_csv, write_text
from diffastro_bayes.plate import layout_from
from diffastro_bayes.report.figures import card_kind, save_figure
from diffastro_bayes.report.page import make_report, stability_all

# --- the paper study -------------------------------------------------------------------------------

PAPER_CARDS = [f"{m}_g{g}" for m in ("perfect", "linear_pm", "full") for g in (13, 14, 15, 16)]
"""The paper's experiments, as shipped cards (``models/``)."""

QUICK_CARDS = [f"{m}_g{g}" for m in ("perfect", "linear_pm", "full") for g in (13, 14)]
QUICK_OVERRIDES = {"scan": {"n_transits": 4}, "solver": {"n_draws": 100}}
"""``--quick``: G < 13 and 14 only, 4 transits (12 h) instead of 8, 100 Laplace draws."""

PAPER_SEED = 3
"""Default seed of the study: its synthetic field holds 38 stars with G < 13 in the window,
the closest to the paper's 37 among seeds 0..11 (seed 0: 50, seed 1: 41, seed 5: 35)."""

PAPER_OVERRIDES = {"solver": {"n_draws": 200}}
"""Full-size study: the cards as shipped, with 200 Laplace draws per fit file (the Laplace
sd does not depend on the number of draws; the files stay small)."""

# the target tests keep the 1000 mas/yr pm prior they were measured with (the default card's
# is the population since issue 12: priors.pm.population)
_TARGET_PRIORS = {"cal": {"family": "flat"}, "pm": {"population": False}}
TARGET_TESTS = {"card": "default", "overrides": {"targets": {"gmag": 13.0}, "priors": _TARGET_PRIORS,
                                                 "observations": {"model": "all_2d"}},
                "scales": (0.5, 1.0, 2.0, 4.0), "seeds_noise": range(1), "seeds_distance": range(41),
                "n_targets": 50, "n_bins": 5, "seeds_redraw": (0, 6), "n_redraws": (140, 750)}
"""The paper's two target tests (:func:`report.targets.run_target_tests`): the default card
with a flat calibration prior, G = 13 targets on a line along scan to 0.24 deg, held out;
(a) 4 noise scales x 1 seed (the same noise, scaled), (b) 41 seeds x 50 targets in 5
distance bins, (c) the Laplace check at fixed fields: ``n_redraws`` noise redraws of each of
the fields ``seeds_redraw`` (seed 0: a well-determined frame; seed 6: one with a weak frame
direction, ~90 % of the targets' variance), the size behind the README's figures
(README "The paper's two target tests").  The flat calibration prior: in about
a third of the seeds a frame direction that the data barely determine is left free by the
gauge; the default card's normal 2 mas prior then pulls the MAP along it, away from the truth by up to 3.6 Laplace sd for targets on the line (seed 6,
``tests/test_targets.py::test_frame_part_of_target_errors_against_the_laplace``)."""

QUICK_TARGET_TESTS = {"card": "default", "overrides": {"scan": {"n_transits": 4, "n_columns": 4},
                                                       "scenario": {"gmag_max": 14.0}, "targets": {"gmag": 13.0},
                                                       "priors": _TARGET_PRIORS, "observations": {"model": "all_2d"}},
                      "scales": (0.5, 1.0, 2.0), "seeds_noise": range(1), "seeds_distance": range(2), "n_targets": 20,
                      "n_bins": 2, "seeds_redraw": (0,), "n_redraws": 4}
"""``--quick``: the target tests on the tiny field (4 transits x 4 columns, G < 14), 20 targets."""


def run_card(name: str, overrides: dict | None = None, seed: int = 0, *, progress: bool = False,
             fit_path=None, reuse: bool = False) -> dict:
    """Simulate and MAP-solve one card; returns a record with the fit tree or the reason it failed.

    An under-determined card (:class:`errors.UnderdeterminedError`) is a result, not a
    failure: it is recorded with its message and the rule-of-thumb counts.  With
    ``reuse``, an existing ``fit_path`` is read instead of simulating and solving again."""
    card = cards.load_card(name, overrides or None)
    rec = {"card": name, "model": card_kind(card), "gmag_max": card["scenario"]["gmag_max"], "seed": seed,
           "status": "ok", "message": "", "tree": None}
    if reuse and fit_path is not None and Path(fit_path).exists():
        tree = io.read_tree(fit_path, kinds=("map_fit",), command="paper --reuse")
        if tree.attrs.get("card") != cards.dumps(card) or int(tree.attrs.get("seed", -1)) != seed:
            raise ReportError(f"{fit_path} was made with another card or seed than requested; remove it or "
                              "run without --reuse")
        rec = record_from_fit(name, tree, seed)
        rec.update(t_simulate_s=np.nan, t_map_s=np.nan)
        return rec
    t0 = time.perf_counter()
    sim = simulate.simulate(card, seed=seed)
    rec["t_simulate_s"] = time.perf_counter() - t0
    _counts_into(rec, sim, card)
    try:
        t1 = time.perf_counter()
        res = fit.solve_map(sim, card, progress=progress)
        rec["t_map_s"] = time.perf_counter() - t1
    except errors.UnderdeterminedError as err:
        rec["status"] = "under-determined"
        rec["message"] = str(err)
        counts = forecast.counts_only(sim, card)
        rec["measurements_per_free_unknown"] = counts["measurements_per_free_unknown"]
        rec["min_stars_per_ccd"] = counts.get("min_stars_per_ccd")
        return rec
    rec["n_constraints"] = len(res.constraints.names)
    tree = fit.fit_tree(sim, res, seed=seed)
    rec["tree"] = tree
    if fit_path is not None:
        io.write_tree(tree, fit_path)
    _summarise(rec, tree)
    return rec


def record_from_fit(name: str, tree: xr.DataTree, seed: int | None = None) -> dict:
    """A :func:`run_card` record for an existing fit tree (its recorded card)."""
    card = fit.recorded_card(tree)
    rec = {"card": name, "model": card_kind(card), "gmag_max": card["scenario"]["gmag_max"],
           "seed": int(tree.attrs.get("seed", -1)) if seed is None else seed, "status": "ok", "message": "",
           "tree": tree}
    _counts_into(rec, tree, card)
    g = tree["posterior"].attrs.get("gauge_constraints", "")
    rec["n_constraints"] = 0 if g.startswith("none") or not g else g.count(";") + 1
    _summarise(rec, tree)
    return rec


def _counts_into(rec, tree, card):
    cd = tree["constant_data"]
    lay = layout_from(tree, card)
    rec["n_stars"] = int(cd.sizes["source"])
    rec["n_stars_g13"] = int(np.sum(np.asarray(cd["gmag"].values) < 13.0))
    rec["n_obs"] = int(cd.sizes["obs"])
    rec["n_unknowns"] = int(lay.n_params)
    rec["n_cal_unknowns"] = int(lay.n_cal)


def _summarise(rec: dict, tree: xr.DataTree) -> None:
    """Residual statistics of a fit and its Fisher forecast, into a run record."""
    al, ac = diagnostics.normalized_residual_std(tree)
    rec["norm_std_al"], rec["norm_std_ac"] = al, ac
    fc = forecast.forecast(tree)
    rec["forecast"] = fc
    h = fc.leverage
    ok = io.observed_mask(tree["constant_data"])
    # residual / sigma keeps the variance 1 - h (leverage h): the degrees-of-freedom expectation,
    # over the measurements that exist (a 1-D window's AC has h = 0 and no residual)
    rec["expected_norm_std_al"] = float(np.sqrt(np.mean(1.0 - h[ok[:, 0], 0])))
    rec["expected_norm_std_ac"] = float(np.sqrt(np.mean(1.0 - h[ok[:, 1], 1])))
    rec["effective_parameters"] = fc.effective_parameters
    rec["measurements_per_free_unknown"] = fc.counts["measurements_per_free_unknown"]
    rec["min_stars_per_ccd"] = fc.counts.get("min_stars_per_ccd")
    rec["min_stars_per_ccd_ac"] = fc.counts.get("min_stars_per_ccd_ac")
    tab = diagnostics.stability_table(tree)
    for d in ("AL", "AC"):
        t = tab[tab.direction == d]
        rec[f"max_stability_{d.lower()}_uas"] = float(t.stability_uas.max())
        rec[f"median_stability_{d.lower()}_uas"] = float(t.stability_uas.median())
        rec[f"max_stability_over_err_{d.lower()}"] = float((t.stability_uas / t.poisson_err_uas).max())
        rec[f"median_stability_over_sigma_{d.lower()}"] = float((t.stability_uas / t.sigma_input_uas).median())


def _fmt(v, spec=".2f"):
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def paper_findings(records: dict) -> pd.DataFrame:
    """Our numbers next to the findings of Abbas et al. (2017), with the criterion used.

    ``records``: card name -> :func:`run_card` record.  Only the cards present are judged."""
    ok = {k: r for k, r in records.items() if r["status"] == "ok"}
    rows = []

    def add(finding, paper, ours, criterion, verdict):
        rows.append({"finding": finding, "paper": paper, "this package": ours, "criterion": criterion,
                     "reproduced": verdict})

    perfect13 = [k for k in ok if k.startswith("perfect_g13")]
    if perfect13:
        r = ok[perfect13[0]]
        add("perfect instrument (relativistic effects only), G < 13",
            "µas AL stability with ~37 stars",
            f"{r['n_stars']} stars; AL |std - σ| ≤ {r['max_stability_al_uas']:.1f} µas per G bin "
            f"(≤ {r['max_stability_over_err_al']:.2f} Poisson errors); std(r/σ) AL {r['norm_std_al']:.3f}",
            "every AL bin within 2 Poisson errors of σ", "yes" if r["max_stability_over_err_al"] < 2 else "no")
    full = sorted(k for k in records if k.startswith("full_g"))
    if full:
        status = "; ".join(
            f"G<{records[k]['gmag_max']:g}: {records[k]['n_stars']} stars, "
            + ("solved" if records[k]["status"] == "ok" else "UNDER-DETERMINED")
            for k in full)
        first_ok = next((records[k]["gmag_max"] for k in full if records[k]["status"] == "ok"), None)
        bad = [records[k]["gmag_max"] for k in full if records[k]["status"] != "ok"]
        n_cal = next((records[k]["n_cal_unknowns"] for k in full if records[k]["status"] == "ok"), None)
        ours = f"{status}; {n_cal} calibration unknowns" if n_cal is not None else status
        verdict = "yes" if (13.0 in bad and first_ok == 14.0 and all(b < 14 for b in bad)) else (
            "partly" if (bad and first_ok is not None) else "no")
        add("full linear model, 576 calibration unknowns: minimum sample",
            "needs ≥ ~50 stars / as many stars as CCDs: well posed only from G < 14 on",
            ours, "G < 13 under-determined, G < 14.. solved", verdict)
        fulls = [k for k in full if records[k]["status"] == "ok"]
        if fulls:
            worst = max(ok[k]["max_stability_over_err_al"] for k in fulls)
            amax = max(ok[k]["max_stability_al_uas"] for k in fulls)
            add("full linear model stays stable in AL", "µas AL stability at G < 14, 15, 16 with 576 more unknowns",
                f"AL |std - σ| ≤ {amax:.1f} µas per G bin (≤ {worst:.2f} Poisson errors) in "
                + ", ".join(f"G<{ok[k]['gmag_max']:g}" for k in fulls),
                "every AL bin within 2 Poisson errors of σ", "yes" if worst < 2 else "no")
            ratio = [ok[k]["median_stability_ac_uas"] / max(ok[k]["median_stability_al_uas"], 1e-12) for k in fulls]
            rel = [(ok[k]["median_stability_over_sigma_ac"], ok[k]["median_stability_over_sigma_al"]) for k in fulls]
            add("AC less stable than AL (full model)", "AC less stable, less precise AC positions",
                "median AC/AL stability " + ", ".join(f"{x:.1f}x" for x in ratio)
                + " (relative to σ: " + ", ".join(f"{a:.3f} vs {b:.3f}" for a, b in rel) + ")",
                "median AC stability > median AL stability [µas] in every full fit",
                "yes" if all(x > 1 for x in ratio) else "no")
            k16 = fulls[-1]
            r = ok[k16]
            tol = 3.0 / np.sqrt(2.0 * r["n_obs"])
            dev = max(abs(r[f"norm_std_{d}"] - r[f"expected_norm_std_{d}"]) for d in ("al", "ac"))
            add(f"fully linear model is sufficient (Figs. 5, 6), G < {r['gmag_max']:g}",
                "residual std per G bin agrees with the input σ; normalised residuals Gaussian",
                f"std(r/σ) AL {r['norm_std_al']:.3f}, AC {r['norm_std_ac']:.3f}; expected from the degrees of "
                f"freedom (mean leverage) {r['expected_norm_std_al']:.3f}, {r['expected_norm_std_ac']:.3f}",
                f"within 3/sqrt(2 n_obs) = {tol:.3f} of the expectation in AL and AC",
                "yes" if dev < tol else "no")
    lin = sorted(k for k in ok if k.startswith("linear_pm"))
    if lin:
        worst = max(ok[k]["max_stability_over_err_al"] for k in lin)
        add("linear model with proper motions (perfect instrument)", "(not tabulated; Fig. 5-type agreement)",
            ", ".join(f"G<{ok[k]['gmag_max']:g}: std(r/σ) AL {ok[k]['norm_std_al']:.3f}" for k in lin)
            + f"; AL bins ≤ {worst:.2f} Poisson errors", "every AL bin within 2 Poisson errors of σ",
            "yes" if worst < 2 else "no")
    return pd.DataFrame(rows)


RUN_COLUMNS = ["card", "model", "gmag_max", "seed", "status", "n_stars", "n_stars_g13", "n_obs", "n_unknowns",
               "n_cal_unknowns", "n_constraints", "measurements_per_free_unknown", "min_stars_per_ccd",
               "effective_parameters",
               "norm_std_al", "norm_std_ac", "expected_norm_std_al", "expected_norm_std_ac", "max_stability_al_uas",
               "max_stability_ac_uas", "max_stability_over_err_al", "max_stability_over_err_ac",
               "t_simulate_s", "t_map_s", "message"]


def plate_coordinates_table(records: dict) -> pd.DataFrame:
    """Per run (card x ``model.plate_coordinates``): normalised residual sd and the AL/AC
    proper-motion errors against the truth in the fit's gauge, in posterior sd (rms), where
    the field-angle floor goes (docs/physics.md sec. 8)."""
    rows = []
    for (name, coords), rec in records.items():
        row = {"card": name, "plate_coordinates": coords, "status": rec["status"],
               "norm_std_al": rec.get("norm_std_al"), "norm_std_ac": rec.get("norm_std_ac")}
        tree = rec.get("tree")
        if tree is not None and "truth" in tree.children and "pm_eta" in tree["point_estimate"]:
            for ax, k in (("al", "pm_eta"), ("ac", "pm_zeta")):
                z = ((tree["point_estimate"][k] - tree["truth"][k]) / tree["laplace_sd"][k]).values
                row[f"pm_error_over_sd_rms_{ax}"] = float(np.sqrt(np.mean(z[np.isfinite(z)] ** 2)))
        rows.append(row)
    return pd.DataFrame(rows)


def target_findings(tt: dict, tol: float = 0.10) -> pd.DataFrame:
    """The paper's two target-test findings from :func:`report.targets.run_target_tests`'
    output ``tt``: (a) sd proportional to the input noise (slope > 5 of its sd, intercept
    within 3 sd of 0, per axis); (b) sd growing with the distance (slope > 2 of its
    seed-clustered sd), and the Laplace sd within ``tol`` of the actual scatter in every
    distance bin (:func:`target_study.verdict`: "yes" only if every bin is within ``tol`` of 1
    with two standard errors to spare, "no" if one is more than ``tol`` off by more than two).
    The decision is the fixed-field check ``tt["redraw"]`` where it was run (each field's
    scatter of the actual errors over noise redraws against its own Laplace sd, bootstrap
    errors); without it, the seed study's ``ratio`` and ``z_sd`` (each ~one frame error per
    seed: 41 seeds know them to only 8-30 %)."""
    f = tt["fits"]
    a = f[f.test == "a: noise scale"]
    b = f[f.test == "b: distance, seed-clustered errors"]
    d = tt["distance"]
    rows = []
    lin_a = all(r.slope > 5 * r.slope_err and abs(r.intercept) < 3 * r.intercept_err + 1e-9 for r in a.itertuples())
    rows.append({"finding": "target positions: sd linear in the input noise (test a)",
                 "paper": "a direct linear dependence of the sd of reconstructed test positions on the input "
                          "standard uncertainties",
                 "this package": "; ".join(f"{_AX[r.axis]} slope {r.slope:.3g} ± {r.slope_err:.2g} µas per unit "
                                           f"scale, intercept {r.intercept:.2g} ± {r.intercept_err:.2g}, chi2/dof "
                                           f"{r.chi2_dof:.2g}" for r in a.itertuples()),
                 "criterion": "slope > 5 sd, intercept within 3 sd of 0 (AL and AC)",
                 "reproduced": "yes" if lin_a else "no"})
    grow = {r.axis: r.slope > 2 * r.slope_err for r in b.itertuples()}
    rows.append({"finding": "target positions: sd grows linearly with the distance from the reference centre (test b)",
                 "paper": "a direct linear dependence on increasing distances from the center of the reference "
                          "star sample",
                 "this package": "; ".join(f"{_AX[r.axis]} slope {r.slope:.3g} ± {r.slope_err:.2g} µas/deg, "
                                           f"chi2/dof {r.chi2_dof:.2g}" for r in b.itertuples()),
                 "criterion": "slope > 2 sd (seed-clustered errors) in AL and AC",
                 "reproduced": "yes" if grow and all(grow.values()) else ("partly" if any(grow.values()) else "no")})
    per_axis = d.sort_values("radius_deg").groupby("axis")
    seeds_text = "rms actual error / rms Laplace sd per distance bin over seeds: " + "; ".join(
        f"{_AX[ax]} " + ", ".join(f"{r.ratio:.2f} ± {r.ratio_err:.2f}" for r in g.itertuples())
        for ax, g in per_axis) + ". sd of error / Laplace sd: " + "; ".join(
        f"{_AX[ax]} " + ", ".join(f"{r.z_sd:.2f} ± {r.z_sd_err:.2f}" for r in g.itertuples()) for ax, g in per_axis)
    rd = tt.get("redraw")
    if rd is not None and len(rd):
        # the decision: each field's scatter over noise redraws against its own (fixed) Laplace sd
        verdict = ts.verdict(rd.ratio, rd.ratio_err, tol)
        text = (f"scatter of the actual errors over {int(rd.n_solves.iloc[0])} noise redraws at "
                f"{int(rd.n_fields.iloc[0])} fixed fields / Laplace sd, per distance bin (± bootstrap se): " + "; ".join(
                    f"{_AX[ax]} " + ", ".join(f"{r.ratio:.3f} ± {r.ratio_err:.3f}" for r in g.itertuples())
                    for ax, g in rd.sort_values("bin_deg").groupby("axis"))
                + ". Mean error / sd (bias): " + "; ".join(
                    f"{_AX[ax]} " + ", ".join(f"{r.mean_z:+.2f}" for r in g.itertuples())
                    for ax, g in rd.sort_values("bin_deg").groupby("axis")) + ". Over seeds: " + seeds_text)
        crit = (f"at fixed fields, every bin within {tol:.0%} of 1 with two bootstrap standard errors to spare "
                f"(|ratio - 1| + 2 se <= {tol:.2f}); no: one bin more than {tol:.0%} off by more than 2 se")
    else:
        verdict = ts.verdict(pd.concat([d.ratio, d.z_sd]), pd.concat([d.ratio_err, d.z_sd_err]), tol)
        text = seeds_text
        crit = f"ratio and z_sd within {tol:.0%} of 1 in every bin with two standard errors to spare"
    rows.append({"finding": "target positions: the Laplace sd predicts the actual scatter (issue 14)",
                 "paper": "(not in the paper)", "this package": text, "criterion": crit, "reproduced": verdict})
    return pd.DataFrame(rows)


_AX = {"eta0": "AL", "zeta0": "AC"}


def _dotted(d: dict, head: str = ""):
    """(dotted key, value) pairs of a nested override dict."""
    for k, v in d.items():
        yield from (_dotted(v, f"{head}{k}.") if isinstance(v, dict) else [(f"{head}{k}", v)])


def _target_tests(out, quick, ov_user, log):
    """Run the target tests at the study's size; their tables, findings, HTML and Markdown."""
    from diffastro_bayes.report.targets import run_target_tests

    spec = QUICK_TARGET_TESTS if quick else TARGET_TESTS
    card = cards.load_card(spec["card"], _deep_merge(spec["overrides"], ov_user) or None)
    tt = run_target_tests(card, out, scales=spec["scales"], seeds_noise=spec["seeds_noise"],
                          seeds_distance=spec["seeds_distance"], n_targets=spec["n_targets"], n_bins=spec["n_bins"],
                          seeds_redraw=spec["seeds_redraw"], n_redraws=spec["n_redraws"],
                          log=log or (lambda *_: None))
    size = (f"card `{spec['card']}` with " + ", ".join(f"{k}={v}" for k, v in _dotted(spec["overrides"]))
            + f"; {spec['n_targets']} targets on a line along scan to 0.24 deg, held out; (a) noise scales "
            f"{list(spec['scales'])} x {len(spec['seeds_noise'])} seed(s), (b) {len(spec['seeds_distance'])} seeds in "
            f"{spec['n_bins']} distance bins, (c) fixed field(s) (seeds {list(spec['seeds_redraw'])}) with "
            f"{spec['n_redraws']} noise redraws")
    cols = ["noise_scale", "axis", "n", "sd_actual_uas", "sd_laplace_uas", "ratio", "ratio_err"]
    dcols = ["bin_deg", "axis", "n", "n_seeds", "sd_actual_uas", "sd_actual_err_seeds_uas", "sd_laplace_uas",
             "sd_own_uas", "sd_frame_uas", "ratio", "ratio_err", "z_sd", "z_sd_err"]
    rcols = ["bin_deg", "axis", "n_fields", "n_solves", "n_targets", "sd_actual_uas", "sd_laplace_uas", "ratio",
             "ratio_err", "ratio_lo", "ratio_hi", "mean_z", "mean_z_err"]
    d = tt["distance"].copy()
    d["bin_deg"] = d["radius_deg"]
    def fmt(df):
        return df.map(lambda v: _fmt(v, ".3g") if isinstance(v, float) else v)

    fits = tt["fits"][["test", "axis", "slope", "slope_err", "intercept", "intercept_err", "chi2_dof", "n"]]
    redraw_md, redraw_html = "", []
    if "redraw" in tt:
        rd = fmt(tt["redraw"].sort_values(["axis", "bin_deg"])[rcols])
        redraw_md = ("\n\n### (c) the Laplace sd against the scatter of the actual errors, at fixed fields\n\n"
                     "ratio = sqrt(mean over the fields of the mean squared actual error over the redraws / the mean "
                     "squared Laplace sd), per distance bin; ratio_err, ratio_lo..ratio_hi: bootstrap over the redraws "
                     "(sd; 2.5..97.5 %); mean_z: mean error / sd (bias).\n\n" + _md_table(rd))
        redraw_html = ["<h3>(c) the Laplace sd against the scatter of the actual errors, at fixed fields</h3>",
                       rd.to_html(index=False, border=0, escape=True)]
    md = ("\n## Target stars: the paper's two tests\n\n" + size + ". sd = rms of the actual errors against the "
          "truth in the fit's gauge; Laplace = rms of the predicted sd (own noise + frame); slopes in µas per unit "
          "noise scale and µas/deg (README \"The paper's two target tests\").\n\n### Slopes\n\n"
          + _md_table(fmt(fits)) + "\n\n### (a) input noise\n\n" + _md_table(fmt(tt["noise"][cols]))
          + "\n\n### (b) distance from the reference centroid\n\n" + _md_table(fmt(d[dcols].rename(
              columns={"bin_deg": "radius_deg"}))) + redraw_md + "\n\n![fig_targets.png](fig_targets.png)\n")
    html = ["<h2>Target stars: the paper's two tests</h2>", f"<p>{size}.</p>",
            fmt(fits).to_html(index=False, border=0, escape=True), *redraw_html,
            ("<figure><img src='fig_targets.png' alt='fig_targets.png'><figcaption>sd of reconstructed target "
             "positions against the input noise scale (a) and the distance from the reference centroid (b): actual "
             "errors and the Laplace prediction; (c) the scatter of the actual errors over noise redraws at fixed "
             "fields over the Laplace sd, per distance bin.</figcaption></figure>")]
    return target_findings(tt), md, html


OBSERVATION_COLUMNS = ["card", "observations", "status", "n_stars", "measurements_per_free_unknown",
                       "min_stars_per_ccd_ac", "n_constraints", "norm_std_al", "norm_std_ac", "expected_norm_std_ac",
                       "median_stability_al_uas", "median_stability_ac_uas", "max_stability_ac_uas", "message"]


def observation_models_table(records: dict) -> pd.DataFrame:
    """Per run (card x ``observations.model``): whether it is well posed, the data per unknown,
    the calibration coverage and the AL / AC stabilities (the issue-12 comparison)."""
    return pd.DataFrame([{"card": name, "observations": obs, **{c: rec.get(c) for c in OBSERVATION_COLUMNS[2:]}}
                         for (name, obs), rec in records.items()])


def run_paper(out_dir, *, quick: bool = False, seed: int = PAPER_SEED, cards_list=None,
              overrides: list | None = None, progress: bool = False, write_fits: bool = True, reuse: bool = False,
              log=print, plate_coordinates: tuple = (), target_tests: bool = True,
              observation_models: tuple = ()) -> dict:
    """Run the paper's experiments and write the comparison table and the figures.

    Writes ``paper.md`` (table + figures), ``paper_findings.csv``, ``paper_runs.csv``,
    ``stability.csv`` (all fits), the report figures (Figs. 5 and 7 overlay the faintest
    perfect-instrument and full-model fits, as the paper; Figs. 3, 4 and 6 show the
    faintest full-model fit), ``fig_forecast.png``, ``index.html`` and, unless
    ``write_fits`` is false, ``fits/<card>.nc``.  Each of ``plate_coordinates`` (e.g.
    ``("field_angles",)``) other than the cards' own is run as well (``fits/<card>@<choice>.nc``)
    and compared in ``paper_plate_coordinates.csv`` and paper.md; likewise each of
    ``observation_models`` (``observations.model``, e.g. ``("all_2d",)``: ``fits/<card>@<model>.nc``,
    ``paper_observation_models.csv``).  With ``target_tests`` the paper's two target tests
    (:data:`TARGET_TESTS`, ``--quick``: :data:`QUICK_TARGET_TESTS`) add ``target_tests_*.csv``,
    ``fig_targets.png``, three findings and a section.  Returns the records."""
    names = list(cards_list or (QUICK_CARDS if quick else PAPER_CARDS))
    base = QUICK_OVERRIDES if quick else PAPER_OVERRIDES
    ov_user = cards.parse_set(overrides) if overrides else {}
    ov = _deep_merge(base, ov_user)
    for name in names:  # a wrong card name or override is refused before anything is written
        cards.load_card(name, ov or None)
    out = make_output_dir(out_dir)
    if write_fits:
        make_output_dir(out / "fits")
    records = {}
    for name in names:
        t0 = time.perf_counter()
        rec = run_card(name, ov, seed, progress=progress,
                       fit_path=(out / "fits" / f"{name}.nc") if (write_fits or reuse) else None, reuse=reuse)
        records[name] = rec
        if log:
            extra_txt = (f"std(r/σ) AL {rec['norm_std_al']:.3f} AC {rec['norm_std_ac']:.3f}" if rec["status"] == "ok"
                         else rec["message"].split(":")[0])
            log(f"{name}: {rec['n_stars']} stars, {rec['status']} ({extra_txt}) in {time.perf_counter() - t0:.0f} s")
    def variants(section: str, key: str, choices) -> dict:
        """Every card refitted with ``section.key`` set to each of ``choices`` (besides the
        card's own): records by (card, value), the card's own run included."""
        out_records = {}
        for choice in choices:
            for name in names:
                own = cards.load_card(name, ov or None)[section][key]
                out_records[(name, own)] = records[name]
                if choice == own:
                    continue
                ov_v = _deep_merge(ov, {section: {**ov.get(section, {}), key: choice}})
                rec = run_card(name, ov_v, seed, progress=progress,
                               fit_path=(out / "fits" / f"{name}@{choice}.nc") if write_fits else None)
                out_records[(name, choice)] = rec
                if log:
                    log(f"{name} with {section}.{key} = {choice}: {rec['status']}")
        return out_records

    coord_records = variants("model", "plate_coordinates", plate_coordinates)
    obs_records = variants("observations", "model", observation_models)
    obs_table = observation_models_table(obs_records) if obs_records else None
    if obs_table is not None:
        write_csv(out / "paper_observation_models.csv", obs_table)
    coord_table = plate_coordinates_table(coord_records) if coord_records else None
    if coord_table is not None:
        write_csv(out / "paper_plate_coordinates.csv", coord_table)
    runs = pd.DataFrame([{c: r.get(c) for c in RUN_COLUMNS} for r in records.values()])
    findings = paper_findings(records)
    target_md, target_html = "", []
    if target_tests:
        tf, target_md, target_html = _target_tests(out, quick, ov_user, log)
        findings = pd.concat([findings, tf], ignore_index=True)
    write_csv(out / "paper_runs.csv", runs)
    write_csv(out / "paper_findings.csv", findings)
    ok = {k: r["tree"] for k, r in records.items() if r["status"] == "ok"}
    written = {}
    forecast_fig = None
    if ok:
        faintest = {}
        for k, t in ok.items():
            kind = records[k]["model"]
            if kind not in faintest or records[k]["gmag_max"] > records[faintest[kind]]["gmag_max"]:
                faintest[kind] = k
        # Figs. 5 and 7 of the paper overlay the perfect instrument and the full model
        kinds = ("perfect", "full") if {"perfect", "full"} <= set(faintest) else ("perfect", "linear_pm", "full")
        order = [faintest[k] for k in kinds if k in faintest]
        overlay = [ok[k] for k in order]
        full_key = faintest.get("full", order[-1])
        fits_all = stability_all(ok)
        from diffastro_bayes.analysis import forecast

        fc = forecast.forecast_vs_fits({k: records[k] for k in ok})
        fc.attrs["unsolved"] = [(r["model"], r["gmag_max"], r["measurements_per_free_unknown"],
                                 r.get("min_stars_per_ccd")) for r in records.values() if r["status"] != "ok"]
        write_csv(out / "forecast_vs_fit.csv", fc)
        from diffastro_bayes.report.forecast import figure_forecast  # not analysis.forecast's

        forecast_fig = save_figure(figure_forecast(fc), out / "fig_forecast.png")
        extra_html = ["<h2>The paper's findings</h2>", findings.to_html(index=False, border=0, escape=True),
                      "<p>Runs: <a href='paper_runs.csv'>paper_runs.csv</a>; Markdown: <a href='paper.md'>paper.md"
                      "</a>.</p>",
                      "<figure><img src='fig_forecast.png' alt='fig_forecast.png'><figcaption>Fisher forecast (no fit) "
                      "against the Laplace sd of the fits and the rms MAP error, over the magnitude limits; data per "
                      "unknown and calibration coverage with the under-determined cards.</figcaption></figure>",
                      *target_html]
        written = make_report(overlay, out, labels=order, field_fit=full_key, effects_fit=full_key,
                              extra_sections=extra_html)
        # stability.csv of make_report holds the overlaid fits; the study's holds all of them
        write_csv(out / "stability.csv", fits_all)
    md = _paper_md(findings, runs, written, quick, seed, ov, forecast_fig) + target_md
    if coord_table is not None:
        md += ("\n## Plate coordinates\n\nEq. 6 in gnomonic coordinates with the intra-frame rotation (default) and the "
               "paper's literal field angles (`model.plate_coordinates`): residual sd and proper-motion errors against "
               "the truth, in posterior sd (docs/physics.md sec. 8).\n\n" + _md_table(coord_table.map(
                   lambda v: _fmt(v, ".3f") if isinstance(v, float) else v)) + "\n")
    if obs_table is not None:
        md += ("\n## Observation models\n\n`observations.model`: \"gaia\" (1-D AF windows at G >= 13, Sky Mapper AC, "
               "the default) and \"all_2d\" (every AF window 2-D, no SM): well posed or not, data per unknown, stars per "
               "CCD and the AL / AC stabilities (README \"Files\").\n\n"
               + _md_table(obs_table.drop(columns="message").map(lambda v: _fmt(v, ".3f") if isinstance(v, float)
                                                                   else v)) + "\n")
    write_text(out / "paper.md", md)
    return records


def _deep_merge(a: dict, b: dict) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in a.items()}
    for k, v in b.items():
        out[k] = _deep_merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def _md_table(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    esc = lambda v: str(v).replace("|", "\\|").replace("\n", " ")  # noqa: E731
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(esc(row[c]) for c in cols) + " |")
    return "\n".join(lines)


def _paper_md(findings, runs, written, quick, seed, overrides, forecast_fig) -> str:
    short = runs[["card", "status", "n_stars", "n_obs", "n_unknowns", "norm_std_al", "norm_std_ac",
                  "max_stability_al_uas", "max_stability_ac_uas"]].copy()
    for c in ("norm_std_al", "norm_std_ac"):
        short[c] = short[c].map(lambda v: _fmt(v, ".3f"))
    for c in ("max_stability_al_uas", "max_stability_ac_uas"):
        short[c] = short[c].map(lambda v: _fmt(v, ".1f"))
    for c in ("n_unknowns",):
        short[c] = short[c].map(lambda v: "—" if v is None or (isinstance(v, float) and np.isnan(v)) else int(v))
    size = ("**quick** (reduced: " + ", ".join(f"{k}.{kk}={vv}" for k, v in overrides.items() for kk, vv in v.items())
            + ")") if quick else "full size (" + ", ".join(
                f"{k}.{kk}={vv}" for k, v in overrides.items() for kk, vv in v.items()) + ")"
    parts = ["# Abbas et al. (2017) reproduced with diffastro_bayes\n",
             f"Produced by `diffastro paper{' --quick' if quick else ''} --seed {seed}`; {size}. "
             "MAP + Laplace fits of the shipped cards; stabilities |std(residual) − σ| in µas per G bin, "
             "Poisson errors std/√n_stars.\n",
             "## Findings\n", _md_table(findings), "\n",
             "## Runs\n", _md_table(short), "\n"]
    figs = [n for n in written if n.endswith(".png")]
    if forecast_fig is not None:
        figs.append(Path(forecast_fig).name)
    if figs:
        parts.append("## Figures\n")
        for n in figs:
            parts.append(f"![{n}]({n})\n")
    return "\n".join(parts)


