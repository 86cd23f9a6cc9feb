"""The paper's two unshown robustness tests, with target stars (issue 14, item 3).

Abbas et al. (2017) state that "two additional tests ... confirmed a direct linear
dependence of the standard deviation of reconstructed test positions with increasing
input standard uncertainties and increasing distances from the center of the reference
star sample".  Here:

(a) :func:`noise_scale_study`: the sd of the reconstructed target positions against
    ``truth.noise_scale`` (every star's Table 1 sigma multiplied by it; the same seeds, so
    the same noise realisations scaled);
(b) :func:`distance_study`: against the distance of the target from the reference stars'
    centroid, targets on a line from the centre to beyond the field's edge.

Each collects, over seeds, every target's error against its truth in the fit's gauge and
its Laplace sd (:func:`diffastro_bayes.analysis.targets.map_targets`, held out by
default); :func:`summarise` gives per group the scatter of the actual errors (with its
standard error ``sd / sqrt(2 (n - 1))``) next to the Laplace prediction (rms of the sd),
and :func:`linear_fit` the weighted straight line ``sd = a + b x`` with the uncertainties
of ``a`` and ``b`` and the chi-square per degree of freedom that says whether the
dependence is linear.  Positions: ``eta0`` (AL) and ``zeta0`` (AC) separately.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from diffastro_bayes import cards, errors, simulate
from diffastro_bayes.analysis import targets
from diffastro_bayes.physics import constants as C

AXES = ("eta0", "zeta0")


def _rows(r: dict, **labels) -> pd.DataFrame:
    """The :func:`collect` rows of one :func:`targets.map_targets` result ``r``."""
    var = np.diagonal(r["cov"], axis1=1, axis2=2)
    own = np.diagonal(r["cov_own"], axis1=1, axis2=2)
    return pd.concat([pd.DataFrame({
        **labels, "source_id": r["source_id"], "axis": axis, "radius_deg": r["radius"] / C.DEG2RAD,
        "error_uas": (r["estimate"][:, i] - r["truth"][:, i]) / C.UAS2RAD,
        "sd_uas": np.sqrt(var[:, i]) / C.UAS2RAD, "sd_own_uas": np.sqrt(own[:, i]) / C.UAS2RAD,
        "sd_frame_uas": np.sqrt(np.maximum(var[:, i] - own[:, i], 0.0)) / C.UAS2RAD})
        for i, axis in enumerate(AXES)], ignore_index=True)


def collect(card: dict, seeds, mode: str | None = None, **labels) -> pd.DataFrame:
    """One row per seed, target and position axis: ``error_uas`` (estimate - truth in the
    fit's gauge), ``sd_uas`` (Laplace), ``sd_own_uas`` (given the frame), ``sd_frame_uas``
    (what the frame adds, in quadrature), ``radius_deg``; ``labels`` become columns."""
    return pd.concat([_rows(targets.map_targets(simulate.simulate(card, seed=int(seed)), card, mode), **labels,
                            seed=int(seed)) for seed in seeds], ignore_index=True)


def noise_scale_study(card: dict, scales=(0.5, 1.0, 2.0, 4.0), seeds=range(5), mode=None) -> pd.DataFrame:
    """Test (a): :func:`collect` for each ``truth.noise_scale`` (column ``noise_scale``)."""
    return pd.concat([collect(cards.override(card, {"truth.noise_scale": float(s)}), seeds, mode, noise_scale=s)
                      for s in scales], ignore_index=True)


def distance_study(card: dict, seeds=range(10), n_targets: int = 25, radius_max_deg: float = 0.24,
                   n_bins: int = 5, mode=None) -> pd.DataFrame:
    """Test (b): targets on a line (along scan) from the window centre to ``radius_max_deg``;
    :func:`collect` with a ``distance_bin`` column (``n_bins`` equal bins in radius; the
    bin's centre in ``bin_deg``)."""
    card = cards.override(card, {"targets.n": n_targets, "targets.pattern": "line",
                                 "targets.radius_max_deg": radius_max_deg})
    return bin_distances(collect(card, seeds, mode), n_bins)


def bin_distances(df: pd.DataFrame, n_bins: int = 5) -> pd.DataFrame:
    """``df`` with ``distance_bin`` (``n_bins`` equal bins in ``radius_deg`` from 0 to its
    largest value) and ``bin_deg`` (the bin's centre)."""
    df = df.copy()
    edges = np.linspace(0.0, df.radius_deg.max() * (1 + 1e-9), n_bins + 1)
    k = np.clip(np.digitize(df.radius_deg, edges) - 1, 0, n_bins - 1)
    df["distance_bin"] = k
    df["bin_deg"] = 0.5 * (edges[k] + edges[k + 1])
    return df


def summarise(df: pd.DataFrame, by) -> pd.DataFrame:
    """Per group: ``n``, the actual errors' scatter ``sd_actual_uas`` (rms about zero: the
    truth is known) with ``sd_actual_err_uas``, the Laplace prediction ``sd_laplace_uas``
    (rms of the sd) and its own / frame parts, ``ratio`` = actual / Laplace with
    ``ratio_err`` (the larger of the seed-clustered and the independent standard error:
    the clustered one alone is itself noisy with few seeds), ``z_sd`` = rms of error / sd
    (1 where every Laplace sd is right; unlike ``ratio`` not dominated by the seeds whose
    frame happens to be least determined) with ``z_sd_err`` (the same way), ``radius_deg`` the mean of the
    group's radius.  ``sd_actual_err_uas`` treats every
    error as independent; ``sd_actual_err_seeds_uas`` (from the scatter of the per-seed
    mean squared error) also counts that targets of one seed share the frame's errors,
    the honest one where the frame dominates."""
    out = []
    for key, g in df.groupby(list(by)):
        n = len(g)
        sd = float(np.sqrt(np.mean(g.error_uas**2)))
        lap = float(np.sqrt(np.mean(g.sd_uas**2)))
        per_seed = g.groupby("seed").error_uas.apply(lambda e: float(np.mean(e**2)))
        k = len(per_seed)
        se_seeds = float(per_seed.std(ddof=1) / np.sqrt(k) / (2.0 * sd)) if k > 1 else np.nan
        z2 = (g.error_uas / g.sd_uas) ** 2
        z_sd = float(np.sqrt(z2.mean()))
        z_seed = z2.groupby(g.seed).mean()
        z_sd_err = max(float(z_seed.std(ddof=1) / np.sqrt(k) / (2.0 * z_sd)) if k > 1 and z_sd > 0 else 0.0,
                       z_sd / np.sqrt(2.0 * max(n - 1, 1)))
        out.append({**dict(zip(by, key if isinstance(key, tuple) else (key,))), "n": n, "n_seeds": k,
                    "sd_actual_uas": sd, "sd_actual_err_uas": sd / np.sqrt(2.0 * max(n - 1, 1)),
                    "sd_actual_err_seeds_uas": se_seeds, "sd_laplace_uas": lap,
                    "sd_own_uas": float(np.sqrt(np.mean(g.sd_own_uas**2))),
                    "sd_frame_uas": float(np.sqrt(np.mean(g.sd_frame_uas**2))),
                    "ratio": sd / lap, "ratio_err": sd / lap * max(se_seeds / sd if k > 1 and sd > 0 else 0.0,
                                                                   1.0 / np.sqrt(2.0 * max(n - 1, 1))),
                    "z_sd": z_sd, "z_sd_err": z_sd_err, "radius_deg": float(g.radius_deg.mean())})
    return pd.DataFrame(out)


def linear_fit(x, y, yerr) -> dict:
    """Weighted least-squares line ``y = a + b x``: ``slope``, ``slope_err``, ``intercept``,
    ``intercept_err`` (from the weights), ``chi2_dof`` (a straight line describes the
    points if it is ~1) and ``n``."""
    x, y, w = np.asarray(x, float), np.asarray(y, float), 1.0 / np.asarray(yerr, float) ** 2
    A = np.stack([np.ones_like(x), x], 1)
    F = A.T @ (A * w[:, None])
    cov = np.linalg.inv(F)
    a, b = cov @ (A.T @ (w * y))
    chi2 = float(np.sum(w * (y - a - b * x) ** 2))
    dof = max(len(x) - 2, 1)
    return {"slope": float(b), "slope_err": float(np.sqrt(cov[1, 1])), "intercept": float(a),
            "intercept_err": float(np.sqrt(cov[0, 0])), "chi2_dof": chi2 / dof, "n": len(x)}


def slopes(summary: pd.DataFrame, x: str, y: str = "sd_actual_uas", yerr: str = "sd_actual_err_uas") -> pd.DataFrame:
    """:func:`linear_fit` of ``y`` against column ``x`` per position axis."""
    return pd.DataFrame([{"axis": axis, "x": x, "y": y, **linear_fit(g[x], g[y], g[yerr])}
                         for axis, g in summary.groupby("axis")])


def fits_table(noise: pd.DataFrame, distance: pd.DataFrame) -> pd.DataFrame:
    """The slopes of both tests (:func:`summarise` tables): column ``test`` = "a: noise
    scale", "b: distance" (independent errors) and "b: distance, seed-clustered errors"."""
    return pd.concat([slopes(noise, "noise_scale").assign(test="a: noise scale"),
                      slopes(distance, "radius_deg").assign(test="b: distance"),
                      slopes(distance, "radius_deg", yerr="sd_actual_err_seeds_uas").assign(
                          test="b: distance, seed-clustered errors")], ignore_index=True)


def weak_frame_seeds(df: pd.DataFrame, factor: float = 3.0) -> list:
    """Seeds of a :func:`collect` table whose frame is weak for the targets: the mean AL
    Laplace frame sd ``sd_frame_uas`` over their targets above ``factor`` times the median
    over seeds (about a third of the default card's seeds: a calibration direction near the
    gauge's null threshold left to the data; README "The paper's two target tests")."""
    w = df[df.axis == AXES[0]].groupby("seed").sd_frame_uas.mean()
    return sorted(int(k) for k in w[w > factor * w.median()].index)


# --- the Laplace sd against the scatter of the actual errors, at fixed fields -----------------------------


def redraw_noise(sim, rng: np.random.Generator):
    """``sim`` with only the observation noise drawn again: the noise-free observations
    (observed minus ``truth/effects`` noise) plus Gaussian noise of the file's sigmas
    (``constant_data/sigma_eta``, ``sigma_zeta``; NaN where a coordinate is not measured);
    the field, the truth and everything else unchanged.  The AC pixel ``mu`` (where the
    calibration polynomials are evaluated) keeps the first draw's: it moves by the AC noise,
    1e-3..1e-2 of a 1966-pixel line, which moves a 2 mas calibration term by < 0.1 µas (the
    simulated file itself evaluates the model at the noisy ``mu`` too)."""
    od, cd, ef = sim["observed_data"], sim["constant_data"], sim["truth/effects"]
    if "outlier" in ef and bool(np.any(ef["outlier"].values)):
        raise errors.SimulationError("the noise of a simulation with outliers (truth.outlier_fraction > 0) "
                                     "cannot be redrawn: the redraw would drop them")
    obs, eff = od.to_dataset().copy(), ef.to_dataset().copy()
    for k in ("eta", "zeta"):
        sig = np.asarray(cd[f"sigma_{k}"].values)
        new = sig * rng.standard_normal(sig.size)
        obs[k] = obs[k].copy(data=np.asarray(od[k].values) - np.asarray(ef[f"noise_{k}"].values) + new)
        eff[f"noise_{k}"] = eff[f"noise_{k}"].copy(data=new)
    out = sim.copy()
    out["observed_data"] = obs
    out["truth/effects"] = eff
    return out


def redraw_study(card: dict, seeds=range(2), n_redraws: int = 100, n_targets: int = 50,
                 radius_max_deg: float = 0.24, n_bins: int = 5, mode=None, rng_seed: int = 0,
                 log=None, first_redraw: int = 0) -> pd.DataFrame:
    """The Laplace check at fixed fields: for each seed (a field: stars, calibration,
    truth) ``n_redraws`` noise redraws (an int, or one count per seed) (:func:`redraw_noise`), the frame and the targets
    (on a line along scan to ``radius_max_deg``) solved again each time (``solve_map`` and
    the target fit: nothing of the Laplace goes into the errors).  :func:`collect` rows
    with a ``redraw`` column, binned (:func:`bin_distances`, on each target's mean radius
    over the redraws).  Redraw ``k`` of field ``seed`` draws its noise from
    ``default_rng([rng_seed, seed, k])``: runs in pieces (``first_redraw``) give the same
    rows as one run.  ``log(str)`` is called after every field."""
    card = cards.override(card, {"targets.n": n_targets, "targets.pattern": "line",
                                 "targets.radius_max_deg": radius_max_deg})
    seeds = list(seeds)
    counts = [int(n_redraws)] * len(seeds) if np.ndim(n_redraws) == 0 else [int(n) for n in n_redraws]
    rows = []
    for seed, n in zip(seeds, counts, strict=True):
        sim = simulate.simulate(card, seed=int(seed))
        for k in range(first_redraw, first_redraw + n):
            rng = np.random.default_rng([int(rng_seed), int(seed), k])
            r = targets.map_targets(redraw_noise(sim, rng), card, mode)
            rows.append(_rows(r, seed=int(seed), redraw=k))
        if log is not None:
            log(f"redraw study: seed {seed} done ({n} noise redraws)")
    return bin_redraws(pd.concat(rows, ignore_index=True), n_bins)


def bin_redraws(df: pd.DataFrame, n_bins: int = 5) -> pd.DataFrame:
    """:func:`bin_distances` of :func:`redraw_study` rows, on each target's mean radius over
    its redraws (a target stays in one bin)."""
    df = df.copy()
    df["radius_deg"] = df.groupby(["seed", "source_id"]).radius_deg.transform("mean")
    return bin_distances(df, n_bins)


def redraw_summary(df: pd.DataFrame, by=("distance_bin", "axis"), n_boot: int = 2000, boot_seed: int = 0) -> pd.DataFrame:
    """Per group of a :func:`redraw_study` table: ``ratio`` = sqrt of the mean over the
    fields of (mean squared actual error over the redraws and the group's targets) / (mean
    squared Laplace sd): the scatter of the actual errors over the Laplace-predicted sd,
    each field against its own prediction (at a fixed field the Laplace sd is fixed, so
    this is a clean variance ratio; equal weights keep a weak frame's 4-40x larger sd from
    deciding alone).  ``ratio_err``: its bootstrap sd, redraws resampled within each field
    (the targets of one redraw share its frame error, so they are resampled together);
    ``ratio_lo`` / ``ratio_hi``: the bootstrap's 2.5 / 97.5 % points.  Also ``mean_z``
    (mean error / sd: the bias, 0 for an unbiased MAP) with its bootstrap ``mean_z_err``,
    ``sd_actual_uas`` and ``sd_laplace_uas`` (rms over everything), ``n_fields``,
    ``n_redraws`` (per field, the median), ``n_solves`` (redraws of all fields), ``n_targets`` (per field), ``radius_deg`` (mean), ``bin_deg``."""
    by = list(by)
    d = df.assign(e2=df.error_uas**2, l2=df.sd_uas**2, z=df.error_uas / df.sd_uas)
    per = d.groupby(list(dict.fromkeys([*by, "seed", "redraw"])))[["e2", "l2", "z"]].mean().reset_index()
    seeds = sorted(per.seed.unique())
    rng = np.random.default_rng(boot_seed)
    n_red = {s: int(per[per.seed == s].redraw.nunique()) for s in seeds}
    boot = {s: rng.integers(0, n_red[s], size=(n_boot, n_red[s])) for s in seeds}
    raw_groups = dict(iter(d.groupby(by)))
    out = []
    for key, g in per.groupby(by):
        e2, z, eb, zb = [], [], [], []
        for s in seeds:
            h = g[g.seed == s].sort_values("redraw")
            if h.empty:
                continue
            E, L, Z = (h[c].to_numpy() for c in ("e2", "l2", "z"))
            e2.append(E.mean() / L.mean())
            z.append(Z.mean())
            eb.append(E[boot[s]].mean(1) / L.mean())
            zb.append(Z[boot[s]].mean(1))
        ratio_b = np.sqrt(np.mean(eb, 0))
        raw = raw_groups[key]
        present = sorted(g.seed.unique())
        out.append({**dict(zip(by, key)), "n_fields": len(e2), "n_redraws": int(np.median([n_red[s] for s in present])),
                    "n_solves": int(sum(n_red[s] for s in present)),
                    "n_targets": int(raw.groupby("seed").source_id.nunique().median()),
                    "sd_actual_uas": float(np.sqrt(raw.e2.mean())), "sd_laplace_uas": float(np.sqrt(raw.l2.mean())),
                    "ratio": float(np.sqrt(np.mean(e2))), "ratio_err": float(ratio_b.std(ddof=1)),
                    "ratio_lo": float(np.quantile(ratio_b, 0.025)), "ratio_hi": float(np.quantile(ratio_b, 0.975)),
                    "mean_z": float(np.mean(z)), "mean_z_err": float(np.mean(zb, 0).std(ddof=1)),
                    "radius_deg": float(raw.radius_deg.mean()),
                    **({"bin_deg": float(raw.bin_deg.mean())} if "bin_deg" in raw else {})})
    return pd.DataFrame(out)


def verdict(value, err, tol: float = 0.10, target: float = 1.0) -> str:
    """"yes" if every ``value`` is within ``tol`` of ``target`` with two of its standard
    errors to spare (|value - target| + 2 err <= tol: 10 % *shown*), "no" if one is more than
    ``tol`` away by more than two standard errors, else "inconclusive"."""
    off = np.abs(np.asarray(value, float) - target)
    err = np.asarray(err, float)
    if np.any(off - 2 * err > tol):
        return "no"
    return "yes" if np.all(off + 2 * err <= tol) else "inconclusive"


def ratio_error_per_redraw(cov_bin) -> float:
    """The standard error of :func:`redraw_summary`'s ``ratio`` for one field and one
    redraw, from the joint covariance ``cov_bin`` (n, n) of the bin's target errors (one
    axis): ``sqrt(tr(C^2) / 2) / tr(C)`` (``1/sqrt(2)`` when one frame error moves every
    target of the bin together, ``1/sqrt(2 n)`` when they are independent); divide by
    ``sqrt(K F)`` for K redraws of F such fields."""
    c = np.asarray(cov_bin, float)
    return float(np.sqrt(np.sum(c * c) / 2.0) / np.trace(c))
