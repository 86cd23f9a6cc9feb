"""Prior sensitivity: power-scaling diagnostics on a fit, and refits over prior scales.

:func:`psense_blocks` runs ``arviz_stats.psense`` (Kallioinen et al. 2024: power-scale the
prior or the likelihood by ``alpha`` in 0.99..1.01 with Pareto-smoothed importance
weights and measure how far the posterior moves, as a cumulative Jensen-Shannon
distance per unit log alpha) directly on a fit file's ``posterior``, ``log_prior`` (one
variable per latent block, on chain, draw) and ``log_likelihood`` (``eta``, ``zeta`` on
chain, draw, obs; on the same chains and draws as the posterior) groups, and summarises it
per parameter block:

* prior sensitivity >= threshold and likelihood sensitivity < threshold:
  **prior-sensitive** (strong prior / weak likelihood);
* both >= threshold: **prior-data conflict**;
* likelihood >= threshold, prior < threshold: **likelihood-dominated** (what a
  well-determined reference frame should show);
* both below: **weakly informed by both** (e.g. a gauge-fixed combination).

The power-scaling weights are computed on the posterior draws that have a
``log_likelihood`` (all of them in files written now; :func:`with_log_groups` aligns
older files), so prior and likelihood sensitivities use the same draws.  For a MAP fit those are draws from the Laplace
approximation; for the plate model, linear to ~1e-6, that is the posterior.

:func:`prior_sweep` refits (MAP) over a grid of card values, by default the scales of
the calibration, proper-motion and plate-constant priors, and tabulates the shift of
the reference positions against the baseline fit and the stability table of each refit.

``diffastro sensitivity fit.nc [--sweep KEY=v1,v2,...]`` prints both.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd
import xarray as xr

from diffastro_bayes import cards
from diffastro_bayes.physics import constants as C

THRESHOLD = 0.05
"""Kallioinen et al. (2024): sensitivities above 0.05 are worth a look."""

DEFAULT_SWEEP = {"priors.cal.scale": (0.1, 10.0), "priors.pm.scale": (0.1, 10.0),
                 "priors.plate_linear.scale": (0.1, 10.0)}
"""Default sweep: each scale times 0.1 and 10 (the card's own value is the baseline)."""

STAR_BLOCKS = ("eta0", "zeta0", "pm_eta", "pm_zeta", "parallax")


# --- power-scaling sensitivity ------------------------------------------------------------------


def _need_groups(tree: xr.DataTree):
    from diffastro_bayes.errors import FileFormatError

    missing = [g for g in ("posterior", "log_prior", "log_likelihood") if g not in tree.children]
    if missing:
        raise FileFormatError(
            f"the fit file lacks the group(s) {', '.join(missing)} that power-scaling needs (fits written by "
            "this version of diffastro solve/run store them; refit the observations to get them)")


def psense_view(tree: xr.DataTree, permute_seed: int | None = None) -> xr.DataTree:
    """The fit's posterior, log_prior and log_likelihood restricted to their common
    draws (the ones with a pointwise log likelihood), with frame 0's fixed plate left
    out: what :func:`arviz_stats.psense` is given.

    With ``permute_seed``, the draws of the log groups are shuffled (one permutation for
    both) against the posterior draws: the power-scaling weights keep their spread but
    lose any relation to the parameters, so psense then measures its own noise floor."""
    _need_groups(tree)
    post = tree["posterior"].to_dataset()
    ll = tree["log_likelihood"].to_dataset()
    lp = tree["log_prior"].to_dataset()
    chains = np.intersect1d(np.intersect1d(post.chain.values, ll.chain.values), lp.chain.values)
    draws = np.intersect1d(np.intersect1d(post.draw.values, ll.draw.values), lp.draw.values)
    sel = {"chain": chains, "draw": draws}
    post, ll, lp = post.sel(sel), ll.sel(sel), lp.sel(sel)
    if "frame" in post.dims:
        post = post.isel(frame=slice(1, None))
    if permute_seed is not None:
        perm = np.random.default_rng(permute_seed).permutation(len(draws))
        ll = ll.isel(draw=perm).assign_coords(draw=draws)
        lp = lp.isel(draw=perm).assign_coords(draw=draws)
    return xr.DataTree.from_dict({"posterior": post, "log_prior": lp, "log_likelihood": ll})


def psense_values(tree: xr.DataTree, group: str = "prior", *, group_var_names=None, var_names=None,
                  permute_seed: int | None = None) -> xr.Dataset:
    """Per-element power-scaling sensitivity of the fit's posterior (``group`` prior or
    likelihood), straight from :func:`arviz_stats.psense` on :func:`psense_view`."""
    from arviz_stats import psense

    view = psense_view(tree, permute_seed)
    with np.errstate(divide="ignore", invalid="ignore"):
        with warnings.catch_warnings():  # arviz_stats' own use of DataTree.ds (theirs, not ours)
            warnings.filterwarnings("ignore", message="DataTree.ds is deprecated", category=FutureWarning)
            return psense(view, group=group, var_names=var_names, group_var_names=group_var_names)


def _medians(ds: xr.Dataset) -> dict:
    out = {}
    for name, da in ds.data_vars.items():
        v = np.asarray(da.values, float).ravel()
        v = v[np.isfinite(v)]
        out[name] = (float(np.median(v)) if v.size else np.nan, float(np.max(v)) if v.size else np.nan)
    return out


def _corrected(raw: float, noise: float) -> float:
    """Sensitivity above the noise floor: the distance-like psense value adds in quadrature
    with its sampling noise (checked on Gaussian toys: 1000 parameters and 200 draws give
    raw 0.49 and noise 0.47 where the exact value is 0.09; the correction returns 0.12)."""
    return float(np.sqrt(max(raw * raw - noise * noise, 0.0))) if np.isfinite(raw) and np.isfinite(noise) else np.nan


def diagnose(prior: float, likelihood: float, threshold: float = THRESHOLD) -> str:
    if not (np.isfinite(prior) and np.isfinite(likelihood)):
        return "undetermined (no spread)"
    if prior >= threshold and likelihood >= threshold:
        return "prior-data conflict"
    if prior >= threshold:
        return "prior-sensitive (strong prior / weak likelihood)"
    if likelihood >= threshold:
        return "likelihood-dominated"
    return "weakly informed by both"


def prior_share(tree: xr.DataTree) -> dict:
    """Fraction of each parameter's posterior precision that its prior supplies, under the
    Laplace approximation: ``F_prior * sd^2`` (``F_prior`` the prior's Fisher curvature,
    ``1/scale^2`` for a normal prior, 0 for a flat one; ``sd`` the fit's Laplace sd).  Near
    0: the data determine the parameter; near 1: the prior does.  Named arrays; frame 0's
    fixed plate is 0."""
    from diffastro_bayes import solver
    from diffastro_bayes.infer import fit
    from diffastro_bayes.plate import layout_from, pack, unpack

    card = fit.recorded_card(tree)
    lay = layout_from(tree, card)
    prior = solver.prior_vectors(card, lay)
    pe = {k: tree["point_estimate"][k].values for k in tree["point_estimate"].data_vars}
    sd = {k: tree["laplace_sd"][k].values for k in tree["laplace_sd"].data_vars}
    ts, tg = pack(lay, pe)
    ss, sg = pack(lay, sd)
    fs = solver.prior_terms(ts, prior.kind_s, prior.loc_s, prior.scale_s, prior.df_s)[2]
    fg = solver.prior_terms(tg, prior.kind_g, prior.loc_g, prior.scale_g, prior.df_g)[2]
    out = {k: np.array(v) for k, v in unpack(lay, fs * ss**2, fg * sg**2).items()}
    out["plate"][0] = 0.0
    if "plate_quad" in out:
        out["plate_quad"][0] = 0.0
    return out


N_NOISE = 3
"""Shuffles of the log groups used to measure psense's noise floor."""


def psense_blocks(tree: xr.DataTree, threshold: float = THRESHOLD, own_prior: bool = True,
                  noise_seed: int = 0, n_noise: int = N_NOISE) -> pd.DataFrame:
    """Power-scaling sensitivity per parameter block, with its noise floor and the Laplace
    prior share.

    In a posterior of ~1000-2000 parameters with ~200 draws, psense values of single
    parameters are dominated by sampling noise (the weights of scaling the whole
    likelihood vary by ~30 % from draw to draw; on a Gaussian toy with 1000 parameters
    and 200 draws psense reads 0.49 where the exact value is 0.09).  So each block's
    median over its elements is compared with the same median when the log groups are
    shuffled against the draws (``n_noise`` shuffles: the noise floor's mean and
    spread).  A value counts as resolved when it exceeds the floor by 2.5 spreads; its
    excess is ``sqrt(raw^2 - floor^2)`` (the distance-like value adds in quadrature with
    its noise; the toy gives back 0.12).

    Columns: ``block``, ``n``; ``prior`` / ``likelihood``: noise-corrected median psense
    for scaling all priors / the likelihood (NaN where not resolved); ``own_prior``: for
    scaling only the block's own prior (0 for a flat prior); ``*_raw`` and ``*_noise``;
    ``prior_share_median`` / ``prior_share_max`` (:func:`prior_share`); ``diagnosis``:
    from psense where it resolves the block, else from the prior share (prior-informed
    when the largest share reaches ``threshold``)."""
    n_noise = max(2, int(n_noise))
    post = psense_view(tree)["posterior"]
    lp = tree["log_prior"]
    share = prior_share(tree)

    def stats(grp, **kw):
        raw = _medians(psense_values(tree, grp, **kw))
        noise = [_medians(psense_values(tree, grp, permute_seed=noise_seed + i, **kw)) for i in range(n_noise)]
        return raw, noise

    res = {grp: stats(grp) for grp in ("prior", "likelihood")}
    rows = []
    for name in post.data_vars:
        n = int(np.prod([post.sizes[d] for d in post[name].dims if d not in ("chain", "draw")]))
        row = {"block": name, "n": n}
        resolved = {}
        for grp in ("prior", "likelihood"):
            raw, noise = res[grp][0][name][0], np.array([z[name][0] for z in res[grp][1]])
            floor, spread = float(np.mean(noise)), float(np.std(noise, ddof=1)) if noise.size > 1 else 0.0
            resolved[grp] = bool(np.isfinite(raw) and raw > floor + 2.5 * spread)
            row[grp] = _corrected(raw, floor) if resolved[grp] else np.nan
            row[f"{grp}_raw"], row[f"{grp}_noise"] = raw, floor
        if own_prior:
            if name in lp.data_vars and float(np.ptp(lp[name].values)) > 0:
                raw, noise = stats("prior", group_var_names=name, var_names=[name])
                raw = raw[name][0]
                noise = np.array([z[name][0] for z in noise])
                ok = raw > noise.mean() + 2.5 * noise.std(ddof=1)
                row["own_prior"] = _corrected(raw, float(noise.mean())) if ok else np.nan
            else:
                row["own_prior"] = 0.0  # flat (or constant) prior: scaling it changes nothing
        v = np.asarray(share.get(name, np.full(1, np.nan))).ravel()
        if name in ("plate", "plate_quad"):
            v = np.asarray(share[name])[1:].ravel()
        row["prior_share_median"], row["prior_share_max"] = float(np.median(v)), float(np.max(v))
        if resolved["prior"] and resolved["likelihood"]:
            row["diagnosis"] = diagnose(row["prior"], row["likelihood"], threshold)
        elif row["prior_share_max"] >= threshold:
            row["diagnosis"] = (f"prior-informed (prior supplies up to {100 * row['prior_share_max']:.0f} % of the "
                                "precision)")
        else:
            row["diagnosis"] = (f"likelihood-dominated (prior share <= {100 * row['prior_share_max']:.2g} %)")
        rows.append(row)
    cols = ["block", "n", "diagnosis", "prior_share_median", "prior_share_max", "prior", "own_prior", "likelihood",
            "prior_raw", "prior_noise", "likelihood_raw", "likelihood_noise"]
    return pd.DataFrame(rows)[[c for c in cols if own_prior or c != "own_prior"]]


# --- log groups for older fit files -------------------------------------------------------------


def _aligned(tree: xr.DataTree) -> bool:
    """Whether ``log_prior`` and ``log_likelihood`` lie on the posterior's chains and draws."""
    post = tree["posterior"]
    return all(g in tree.children and all(np.array_equal(tree[g][d].values, post[d].values) for d in ("chain", "draw"))
               for g in ("log_prior", "log_likelihood"))


def with_log_groups(tree: xr.DataTree, thin: int | None = None) -> xr.DataTree:
    """The fit with ``log_prior`` and ``log_likelihood`` groups on exactly the posterior's
    chains and draws (same coordinate values), as fit files written now have them.

    * Groups present and aligned: ``tree`` is returned unchanged.
    * Groups present but on fewer draws (files written before the groups were aligned
      kept a log likelihood for the first ``ceil(200 / chains)`` draws of each chain
      only): ``posterior``, ``sample_stats`` and ``log_prior`` are restricted to the
      draws that have a log likelihood (by coordinate value).
    * Groups missing (older files): computed with :func:`model.log_prior_blocks` /
      :func:`model.pointwise_log_likelihood` for the posterior's draws, thinned first
      by ``thin`` (every ``thin``-th draw of each chain, in ``posterior`` and
      ``sample_stats`` too; ``None``: the smallest thinning that keeps the log
      likelihood within :data:`model.LOGLIK_BYTES`, as a NUTS fit's default ``nuts.thin
      = 0``).
    """
    has = "log_prior" in tree.children and "log_likelihood" in tree.children
    if has and _aligned(tree):
        return tree
    draw_groups = [g for g in ("posterior", "sample_stats", "log_prior", "log_likelihood") if g in tree.children]
    out = tree.copy()
    if has:  # misaligned (older files): keep the draws every group has
        sel = {}
        for d in ("chain", "draw"):
            common = tree["posterior"][d].values
            for g in draw_groups:
                common = np.intersect1d(common, tree[g][d].values)
            sel[d] = common
        for g in draw_groups:
            ds = tree[g].to_dataset().sel(sel)
            ds.attrs = {**ds.attrs, "aligned_note": "restricted to the draws with a pointwise log likelihood"}
            out[g] = xr.DataTree(ds)
        return out
    import jax.numpy as jnp

    from diffastro_bayes import solver
    from diffastro_bayes.infer import fit, model
    from diffastro_bayes.plate import data_from, layout_from

    card = fit.recorded_card(tree)
    lay, data = layout_from(tree, card), data_from(tree, card)
    prior = solver.prior_vectors(card, lay)
    t_df = cards.likelihood_df(card)
    post = tree["posterior"].to_dataset()
    n_obs = tree["observed_data"].sizes["obs"]
    k = model.auto_thin(post.sizes["chain"], post.sizes["draw"], n_obs) if thin in (None, 0) else int(thin)
    if k > 1:
        for g in ("posterior", "sample_stats"):
            if g in tree.children:
                ds = tree[g].to_dataset().isel(draw=slice(None, None, k))
                ds.attrs = {**ds.attrs, "thin_note": f"every {k}-th draw of each chain kept (log groups added later)"}
                out[g] = xr.DataTree(ds)
        post = out["posterior"].to_dataset()
    draws = {name: jnp.asarray(post[name].values) for name in post.data_vars}
    log_lik, log_prior = model.log_groups(draws, lay, prior, data, t_df, tree["observed_data"]["obs"].values,
                                          chain=post.chain.values, draw=post.draw.values)
    out["log_prior"] = xr.DataTree(log_prior)
    out["log_likelihood"] = xr.DataTree(log_lik)
    return out


# --- the prior-scale sweep --------------------------------------------------------------------------


@dataclass
class SweepResult:
    """``shifts``: one row per refit (key, value, rms / max shift of eta0, zeta0 [µas] and
    pm [µas/yr] against the baseline, max |shift| / Laplace sd, rms change of the AL / AC
    residuals [µas], std(r/sigma)); ``stability``: the
    stability table of every refit (key, value, gmag_bin, direction, ..., and
    ``delta_stability_uas`` against the baseline); ``baseline``: the baseline's table;
    ``result``: the baseline's :class:`fit.MapResult`."""

    shifts: pd.DataFrame
    stability: pd.DataFrame
    baseline: pd.DataFrame
    result: object = None  # the baseline fit.MapResult (reusable as the next sweep's baseline)


def _light_tree(tree, res):
    from diffastro_bayes.plate import residuals

    re, rz = residuals(res.params, res.data, res.layout.plate_coordinates)
    resid = xr.Dataset({"eta": ("obs", np.asarray(re)), "zeta": ("obs", np.asarray(rz))},
                       coords={"obs": tree["observed_data"]["obs"].values})
    return xr.DataTree.from_dict({"constant_data": tree["constant_data"].to_dataset(), "residuals": resid})


def prior_sweep(tree: xr.DataTree, card: dict | None = None, grid: dict | None = None, *,
                relative: bool | None = None, baseline=None, progress: bool = False, log=None) -> SweepResult:
    """Refit the observations of ``tree`` (a simulation or fit file) over a grid of card values.

    Parameters
    ----------
    tree : DataTree
        Observations (``observed_data``, ``constant_data``); the truth is not read.
    card : dict, optional
        Baseline card (default: the one recorded in ``tree``).
    grid : dict, optional
        ``"section.key" -> values``; default :data:`DEFAULT_SWEEP`.  Any card entry may be
        swept, e.g. ``{"gauge.mode": ["prior"]}`` for the prior-only gauge.
    relative : bool, optional
        Numeric values are factors on the baseline card's value (default: true for the
        default grid, false otherwise); other values (``"prior"``) are taken as they are.
    baseline : fit.MapResult, optional
        The MAP of ``tree`` with ``card``, if already computed (else it is refitted).

    Returns
    -------
    SweepResult
    """
    from diffastro_bayes.analysis import diagnostics
    from diffastro_bayes.infer import fit

    card = card if card is not None else fit.recorded_card(tree)
    if grid is None:
        grid, relative = DEFAULT_SWEEP, True if relative is None else relative
    relative = bool(relative)
    for key in grid:  # an unknown key is refused before the baseline fit
        cards.get_key(card, key)
    t0 = time.perf_counter()
    base = baseline if baseline is not None else fit.solve_map(tree, card, progress=progress)
    base_p = {k: np.asarray(v) for k, v in base.params.items()}
    base_sd = {k: np.asarray(v) for k, v in base.sd().items()}
    base_light = _light_tree(tree, base)
    base_tab = diagnostics.stability_table(base_light)
    if log:
        log(f"baseline fit in {time.perf_counter() - t0:.1f} s")
    shifts, stabs = [], []
    for key, values in grid.items():
        for v in values:
            # the effective pm scale (priors.pm.population: the scenario's rms, cards.prior_scale)
            ref = cards.prior_scale(card, "pm") if key == "priors.pm.scale" else cards.get_key(card, key)
            numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (v, ref))
            value = v * ref if (relative and numeric) else v
            c = cards.override(card, {key: value})
            t1 = time.perf_counter()
            res = fit.solve_map(tree, c, progress=progress)
            p = {k: np.asarray(x) for k, x in res.params.items()}
            row = {"key": key, "value": value, "factor": v if (relative and numeric) else np.nan}
            for name, unit_f in (("eta0", C.RAD2UAS), ("zeta0", C.RAD2UAS), ("pm_eta", C.RAD2UAS * C.JULIAN_YEAR_DAYS),
                                 ("pm_zeta", C.RAD2UAS * C.JULIAN_YEAR_DAYS)):
                if name not in p or name not in base_p:
                    continue
                d = p[name] - base_p[name]
                row[f"rms_shift_{name}"] = float(np.sqrt(np.mean(d**2))) * unit_f
                row[f"max_shift_{name}"] = float(np.max(np.abs(d))) * unit_f
                sd = base_sd[name]
                row[f"max_shift_over_sd_{name}"] = float(np.max(np.abs(d) / np.where(sd > 0, sd, np.inf)))
            light = _light_tree(tree, res)
            for d, v in (("al", "eta"), ("ac", "zeta")):
                dr = np.asarray(light["residuals"][v].values) - np.asarray(base_light["residuals"][v].values)
                row[f"rms_residual_change_{d}_uas"] = float(np.sqrt(np.mean(dr**2))) * C.RAD2UAS
            al, ac = diagnostics.normalized_residual_std(light)
            row["norm_std_al"], row["norm_std_ac"] = al, ac
            row["gauge_constraints"] = len(res.constraints.names)
            row["t_fit_s"] = time.perf_counter() - t1
            shifts.append(row)
            tab = diagnostics.stability_table(_light_tree(tree, res))
            tab.insert(0, "key", key)
            tab.insert(1, "value", value)
            merged = tab.merge(base_tab[["gmag_bin", "direction", "stability_uas"]], on=["gmag_bin", "direction"],
                               suffixes=("", "_baseline"))
            merged["delta_stability_uas"] = merged["stability_uas"] - merged["stability_uas_baseline"]
            stabs.append(merged)
            if log:
                shown = f"{value:.6g}" if isinstance(value, float) else value  # 0.01, not 0.010000000000000002
                log(f"{key} = {shown}: max |d eta0| {row.get('max_shift_eta0', np.nan):.3g} µas "
                    f"({row.get('max_shift_over_sd_eta0', np.nan):.2g} sd) in {row['t_fit_s']:.1f} s")
    return SweepResult(pd.DataFrame(shifts), pd.concat(stabs, ignore_index=True) if stabs else pd.DataFrame(), base_tab,
                       base)


