"""The forecast figure: Fisher forecast vs Laplace sd vs actual error."""

from __future__ import annotations

import numpy as np
import pandas as pd

from diffastro_bayes.report.figures import KIND_STYLE, plt

PLOT_BLOCKS = ["eta0", "zeta0", "pm_eta", "plate_cf", "cal_al_deg0", "cal_ac_deg0"]


def figure_forecast(df: pd.DataFrame, blocks=PLOT_BLOCKS):
    """Forecast (lines) vs Laplace sd (circles) vs MAP error rms (crosses) per block against
    the magnitude limit, one colour per model; last panels: measurements per free unknown
    with the paper's rule of thumb (3), and the fewest stars on one CCD (the full model's
    576 calibration unknowns need 3 per CCD), with the under-determined cards marked."""
    blocks = [b for b in blocks if b in set(df.block)]
    n = len(blocks) + 2
    ncol = 3
    nrow = int(np.ceil(n / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(12, 3.5 * nrow), constrained_layout=True, squeeze=False)
    colors = {"perfect": "tab:red", "linear_pm": "tab:orange", "full": "tab:green"}
    for ax, b in zip(axes.flat, blocks):
        sub = df[df.block == b]
        for kind, d in sub.groupby("model"):
            d = d.sort_values("gmag_max")
            c = colors.get(kind, "k")
            ax.plot(d.gmag_max, d.forecast_rms_sd, ls=KIND_STYLE[kind]["ls"], marker=".", ms=6, color=c, lw=1.5)
            ax.plot(d.gmag_max, d.laplace_rms_sd, "o", mfc="none", color=c, ms=9)
            if "error_rms" in d:
                ax.plot(d.gmag_max, d.error_rms, "x", color=c, ms=7)
        ax.set_yscale("log")
        ax.set_xlabel("magnitude limit G < [mag]")
        ax.set_ylabel(f"rms over the block [{sub.unit.iloc[0]}]")
        ax.set_title(b)
        ax.grid(True, which="both", color="0.92", lw=0.5)
    cnt = df.drop_duplicates("card")
    unsolved = df.attrs.get("unsolved", [])
    panels = [("measurements_per_free_unknown", 2, 3.0, "measurements (AL + AC) per free unknown [1]",
               "data per unknown", "rule of thumb: 3 per unknown")]
    if "min_stars_per_ccd" in cnt and cnt["min_stars_per_ccd"].notna().any():
        panels.append(("min_stars_per_ccd", 3, 3.0, "fewest stars crossing one CCD [1]",
                       "calibration coverage (full model)", "3 coefficients per CCD: >= 3 stars"))
    for ax, (col, j, line, ylabel, title, line_label) in zip(list(axes.flat)[len(blocks):], panels):
        for kind, d in cnt.groupby("model"):
            d = d.sort_values("gmag_max").dropna(subset=[col])
            if len(d):
                ax.plot(d.gmag_max, d[col], marker="o", ls=KIND_STYLE[kind]["ls"], color=colors.get(kind, "k"),
                        label=KIND_STYLE[kind]["label"])
        for u in unsolved:
            if len(u) > j and u[j] is not None:
                ax.plot([u[1]], [u[j]], marker="X", color=colors.get(u[0], "k"), ms=11, ls="none",
                        label=f"{KIND_STYLE[u[0]]['label']}: under-determined")
        ax.axhline(line, color="k", ls=":", lw=1, label=line_label)
        ax.set_yscale("log")
        ax.set_xlabel("magnitude limit G < [mag]")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(True, which="both", color="0.92", lw=0.5)
        ax.legend(fontsize=7)
    for a in list(axes.flat)[len(blocks) + len(panels):]:
        a.set_visible(False)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color="0.3", marker=".", label="Fisher forecast sd (no fit)"),
               Line2D([], [], color="0.3", marker="o", mfc="none", ls="none", ms=9, label="Laplace sd of the fit"),
               Line2D([], [], color="0.3", marker="x", ls="none", label="rms (MAP - truth)")]
    handles += [Line2D([], [], color=colors[k], ls=KIND_STYLE[k]["ls"], label=KIND_STYLE[k]["label"])
                for k in ("perfect", "linear_pm", "full") if k in set(df.model)]
    axes.flat[0].legend(handles=handles, fontsize=7)
    fig.suptitle("Fisher forecast vs fitted posterior sd and actual error, against the magnitude limit")
    return fig


