"""The figure of the paper's two target tests (:mod:`diffastro_bayes.analysis.target_study`)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from diffastro_bayes.report.figures import AC_COLOR, AL_COLOR, plt

_COLOR = {"eta0": AL_COLOR, "zeta0": AC_COLOR}
_LABEL = {"eta0": "AL (eta0)", "zeta0": "AC (zeta0)"}


def figure_target_tests(noise: pd.DataFrame, distance: pd.DataFrame, fits_noise: pd.DataFrame | None = None,
                        fits_distance: pd.DataFrame | None = None, redraw: pd.DataFrame | None = None,
                        redraw_fields: pd.DataFrame | None = None, tol: float = 0.10):
    """Two panels: the sd of the reconstructed target positions against the input noise
    scale (a) and against the distance from the reference stars' centroid (b): the actual
    errors' scatter over seeds (points with their standard errors), the Laplace prediction
    (open circles; dotted: the frame's part alone) and the fitted straight lines.
    ``noise``, ``distance``: :func:`target_study.summarise` tables (columns ``axis`` and
    ``noise_scale``, resp. ``radius_deg``).  With ``redraw`` (a
    :func:`target_study.redraw_summary` table per distance bin and axis) a third panel (c):
    the scatter of the actual errors over noise redraws at fixed fields over the Laplace sd,
    per bin, with two bootstrap standard errors and the +-``tol`` band; ``redraw_fields``
    (the same per field) adds each field's ratio as small markers."""
    fig, axes = plt.subplots(1, 3 if redraw is not None else 2, figsize=(16 if redraw is not None else 11, 4.2),
                             constrained_layout=True)
    if redraw is not None:
        _ratio_panel(axes[2], redraw, redraw_fields, tol)
    for ax, df, x, fits, xlabel, title in (
            (axes[0], noise, "noise_scale", fits_noise, "input noise scale (x Table 1 sigma)", "(a) input noise"),
            (axes[1], distance, "radius_deg", fits_distance, "distance from the reference centroid [deg]",
             "(b) distance")):
        for axis, g in df.groupby("axis"):
            g = g.sort_values(x)
            c = _COLOR.get(axis, "k")
            ax.errorbar(g[x], g.sd_actual_uas, yerr=g.sd_actual_err_uas, fmt="s", color=c, ms=5,
                        label=f"{_LABEL.get(axis, axis)}: actual errors")
            ax.plot(g[x], g.sd_laplace_uas, "o", mfc="none", color=c, ms=9, label="Laplace sd")
            ax.plot(g[x], g.sd_frame_uas, ":", color=c, lw=1, label="frame's part")
            if fits is not None and axis in set(fits.axis):
                f = fits[fits.axis == axis].iloc[0]
                xx = np.linspace(0, float(g[x].max()) * 1.05, 50)
                ax.plot(xx, f.intercept + f.slope * xx, "-", color=c, lw=1,
                        label=f"slope {f.slope:.3g} +- {f.slope_err:.2g} (chi2/dof {f.chi2_dof:.2g})")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("sd of the reconstructed position [µas]")
        ax.set_yscale("log")
        ax.set_title(title)
        ax.grid(True, which="both", color="0.92", lw=0.5)
        ax.legend(fontsize=7)
    return fig


def figure_laplace_check(redraw: pd.DataFrame, fields: pd.DataFrame | None = None, tol: float = 0.10):
    """Panel (c) of :func:`figure_target_tests` alone (the README's figure of the check)."""
    fig, ax = plt.subplots(figsize=(6.5, 4.2), constrained_layout=True)
    _ratio_panel(ax, redraw, fields, tol)
    return fig


def _ratio_panel(ax, redraw: pd.DataFrame, fields: pd.DataFrame | None, tol: float):
    ax.axhspan(1 - tol, 1 + tol, color="0.9", label=f"±{tol:.0%}")
    ax.axhline(1.0, color="0.5", lw=0.8)
    dx = 0.01 * float(redraw.bin_deg.max())
    for j, (axis, g) in enumerate(redraw.groupby("axis")):
        g = g.sort_values("bin_deg")
        c = _COLOR.get(axis, "k")
        off = (j - 0.5) * 2 * dx
        ax.errorbar(g.bin_deg + off, g.ratio, yerr=2 * g.ratio_err, fmt="s", color=c, ms=5, capsize=3,
                    label=f"{_LABEL.get(axis, axis)} ({int(g.n_fields.iloc[0])} fields, {int(g.n_solves.iloc[0])} "
                          "noise redraws; ±2 se)")
        if fields is not None:
            for i, (_, h) in enumerate(fields[fields.axis == axis].groupby("seed")):
                ax.plot(h.bin_deg + 2 * off, h.ratio, ".", color=c, ms=4, alpha=0.6,
                        label="each field" if i == 0 and j == 0 else None)
    ax.set_xlabel("distance from the reference centroid [deg]")
    ax.set_ylabel("rms actual error / rms Laplace sd")
    ax.set_title("(c) Laplace sd vs the scatter of actual errors")
    ax.grid(True, color="0.92", lw=0.5)
    ax.legend(fontsize=7)


def run_target_tests(card: dict, out, *, scales=(0.5, 1.0, 2.0, 4.0), seeds_noise=range(4), seeds_distance=range(10),
                     n_targets: int = 25, radius_max_deg: float = 0.24, n_bins: int = 5, mode=None, log=print,
                     seeds_redraw=(), n_redraws: int = 0) -> dict:
    """Run both tests for ``card`` (targets on a line along scan to ``radius_max_deg``; the
    card's ``targets.gmag``), write ``target_tests_noise.csv``, ``target_tests_distance.csv``
    (and its rows, ``target_tests_distance_rows.csv``),
    ``target_tests_slopes.csv`` and ``fig_targets.png`` into the folder ``out``; returns the
    summary tables and fits.  With ``n_redraws`` also the Laplace check at the fixed fields
    ``seeds_redraw`` (:func:`target_study.redraw_study`): ``target_tests_redraw.csv`` (per
    distance bin and axis), ``target_tests_redraw_fields.csv`` (per field too) and
    ``target_tests_redraw_rows.csv``; returned as ``redraw`` and ``redraw_fields``."""
    from pathlib import Path

    from diffastro_bayes import cards, io
    from diffastro_bayes.analysis import target_study as ts
    from diffastro_bayes.report.figures import save_figure

    out = Path(out)
    line = cards.override(card, {"targets.n": n_targets, "targets.pattern": "line",
                                 "targets.radius_max_deg": radius_max_deg})
    log(f"target tests: (a) noise scales {list(scales)} x {len(list(seeds_noise))} seeds; "
        f"(b) {len(list(seeds_distance))} seeds; {n_targets} targets of G = {card['targets']['gmag']}")
    a = ts.summarise(ts.noise_scale_study(line, scales, seeds_noise, mode), ["noise_scale", "axis"])
    rows = ts.distance_study(line, seeds_distance, n_targets, radius_max_deg, n_bins, mode)
    io.write_csv(out / "target_tests_distance_rows.csv", rows)  # every target and seed (ts.weak_frame_seeds)
    b = ts.summarise(rows, ["distance_bin", "axis"])
    fits = ts.fits_table(a, b)
    fa, fb = (fits[fits.test == t] for t in ("a: noise scale", "b: distance"))
    io.write_csv(out / "target_tests_noise.csv", a)
    io.write_csv(out / "target_tests_distance.csv", b)
    io.write_csv(out / "target_tests_slopes.csv", fits)
    result = {"noise": a, "distance": b, "fits": fits}
    if np.any(np.asarray(n_redraws)) and len(list(seeds_redraw)):
        log(f"target tests: (c) fixed fields {list(seeds_redraw)}, {n_redraws} noise redraws")
        rr = ts.redraw_study(card, seeds_redraw, n_redraws, n_targets, radius_max_deg, n_bins, mode, log=log)
        io.write_csv(out / "target_tests_redraw_rows.csv", rr)
        result["redraw"] = ts.redraw_summary(rr)
        result["redraw_fields"] = ts.redraw_summary(rr, ("seed", "distance_bin", "axis"))
        io.write_csv(out / "target_tests_redraw.csv", result["redraw"])
        io.write_csv(out / "target_tests_redraw_fields.csv", result["redraw_fields"])
    save_figure(figure_target_tests(a, b, fa, fb, result.get("redraw"), result.get("redraw_fields")),
                out / "fig_targets.png")
    return result
