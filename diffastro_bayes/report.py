"""Figures, tables and the paper study: what a person looks at to judge a reference frame.

:func:`make_report` turns one or more fit files into ``stability.csv``, PNG figures
modelled on Abbas et al. (2017) and a one-page ``index.html``:

========================  ==========================================================
file                      content (paper figure)
========================  ==========================================================
``fig3_field.png``        the star field on the astrometric focal plane, coloured by G (Fig. 3)
``fig4_effects.png``      time dependence over 24 h of aberration, deflection, proper
                          motion and calibration, averaged over the stars, differential
                          with respect to the reference frame (Fig. 4)
``fig5_std.png``          residual std per G bin against the input sigma, Poisson error
                          bars, several fits overlaid (Fig. 5)
``fig6_residuals*.png``   normalised-residual histograms with a Gaussian fit, and
                          residual vs magnitude (Fig. 6), one per fit
``fig7_stability.png``    stability ``|std - sigma|`` per G bin, AL and AC, dashed
                          perfect instrument, solid full model (Fig. 7)
========================  ==========================================================

:func:`run_paper` runs the paper's twelve experiments (``models/``: perfect,
linear_pm and full at G < 13..16) and writes our numbers next to the paper's findings
(``paper.md``, ``paper_findings.csv``, ``paper_runs.csv``) with the figures.

Every file is written atomically (a temporary file in the target directory, then
``os.replace``).  The commands draw with matplotlib's Agg backend (the figure functions
return pyplot figures, so notebooks show them inline); angles in the figures are in
mas or micro-arcseconds as labelled, times in hours since the reference frame.
"""

from __future__ import annotations

import html
import os
import tempfile
import time
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import xarray as xr

from . import constants as C
from . import diagnostics, instrument
from .io import FileFormatError

RAD2MAS = 1.0 / C.MAS2RAD
RAD2UAS = C.RAD2UAS
RAD2DEG = 1.0 / C.DEG2RAD
AL_COLOR, AC_COLOR = "tab:red", "tab:blue"  # the paper's Fig. 7 colours


class ReportError(FileFormatError):
    """A fit file that lacks what a report needs (one-line message; a user error on the CLI)."""


# --- atomic output --------------------------------------------------------------------------


def _atomic(path: Path, write) -> Path:
    """Call ``write(tmp_path)`` then move the result over ``path`` in one step."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text(path, text: str) -> Path:
    """Write a text file atomically."""
    return _atomic(Path(path), lambda tmp: Path(tmp).write_text(text))


def write_csv(path, df: pd.DataFrame) -> Path:
    """Write a DataFrame as CSV atomically."""
    return _atomic(Path(path), lambda tmp: df.to_csv(tmp, index=False))


def save_figure(fig, path, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG atomically and close it."""
    try:
        return _atomic(Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
    finally:
        plt.close(fig)


# --- reading fits ----------------------------------------------------------------------------


def _tree(fit) -> xr.DataTree:
    if isinstance(fit, xr.DataTree):
        return fit
    from . import io

    return io.read_tree(fit)


def fit_label(tree: xr.DataTree, default: str = "fit") -> str:
    """A short label for a fit: the name of its card."""
    name = tree.attrs.get("card_name")
    if name:
        return str(name)
    try:
        from . import fit as fitmod

        return fitmod.recorded_card(tree)["name"]
    except Exception:  # noqa: BLE001 - a label is cosmetic
        return default


def model_kind(tree: xr.DataTree) -> str:
    """``"perfect"`` (no calibration, no proper motion in data and model), ``"linear_pm"``
    (proper motions, no calibration) or ``"full"`` (calibration fitted)."""
    from . import fit as fitmod

    try:
        card = fitmod.recorded_card(tree)
    except Exception:  # noqa: BLE001
        return "full"
    return card_kind(card)


def card_kind(card: dict) -> str:
    """The model kind of a card (see :func:`model_kind`)."""
    m, e = card["model"], card["effects"]
    if m["calibration"] or e["calibration"]:
        return "full"
    if m["proper_motion"] or e["proper_motion"]:
        return "linear_pm"
    return "perfect"


KIND_STYLE = {"perfect": dict(ls="--", label="perfect instrument"),
              "linear_pm": dict(ls="-.", label="linear + proper motions"),
              "full": dict(ls="-", label="full linear model")}


def _need(tree, groups, what):
    missing = [g for g in groups if g not in tree.children]
    if missing:
        raise ReportError(f"{what} needs the group(s) {', '.join(missing)}, which this file lacks")


def _gmax(tree, g) -> float:
    from . import fit as fitmod

    try:
        return float(fitmod.recorded_card(tree)["scenario"]["gmag_max"])
    except Exception:  # noqa: BLE001 - only a title
        return float(np.ceil(np.max(g)))


# --- Fig. 3: the field on the focal plane ------------------------------------------------


def figure_field(tree: xr.DataTree, title: str | None = None):
    """Star field on the astrometric focal plane at the moment the field centre crosses
    AF5 (transit 1), coloured by G magnitude (paper Fig. 3)."""
    _need(tree, ["observed_data", "constant_data"], "the field figure")
    cd, od = tree["constant_data"], tree["observed_data"]
    fcol, ftr = np.asarray(cd["frame_col"].values), np.asarray(cd["frame_transit"].values)
    n_cols = int(fcol.max()) + 1
    centre_col = min(4, n_cols - 1)
    k = int(np.flatnonzero((ftr == ftr.min()) & (fcol == centre_col))[0])
    m = np.asarray(cd["frame_idx"].values) == k
    src = np.asarray(cd["source_idx"].values)[m]
    g = np.asarray(cd["gmag"].values)[src]
    eta = np.asarray(od["eta"].values)[m] * RAD2DEG
    zeta = np.asarray(od["zeta"].values)[m] * RAD2DEG
    eta_ref = np.asarray(cd["frame_eta_ref"].values)
    pitch = float(eta_ref[0] - eta_ref[1]) if n_cols > 1 else C.CCD_AL_PIXELS * C.PIXEL_AL_RAD
    col0 = float(eta_ref[k]) + centre_col * pitch  # AL angle of AF1 at this frame's geometry
    w_al = C.CCD_AL_PIXELS * C.PIXEL_AL_RAD * RAD2DEG
    h_ac = C.CCD_AC_PIXELS * C.PIXEL_AC_RAD * RAD2DEG
    rows_cal = set(np.asarray(cd["ccd_row"].values).tolist())

    fig, ax = plt.subplots(figsize=(8.4, 7.4), constrained_layout=True)
    for n in range(C.N_AF_COLUMNS):
        ec = (col0 - n * pitch) * RAD2DEG
        for r in range(1, C.N_CCD_ROWS + 1):
            zc = float(instrument.row_zeta(r)) * RAD2DEG
            wfs = n == 8 and r == 4
            used = n < n_cols and r in rows_cal
            ax.add_patch(plt.Rectangle((ec - w_al / 2, zc - h_ac / 2), w_al, h_ac,
                                       fc="0.93" if used else "white", ec="0.55", lw=0.8, zorder=0,
                                       hatch="//" if wfs else None))
            if wfs:
                ax.text(ec, zc, "WFS", ha="center", va="center", fontsize=7, color="0.4")
        ax.text(ec, (float(instrument.row_zeta(C.N_CCD_ROWS)) * RAD2DEG + h_ac / 2) + 0.01, f"AF{n + 1}",
                ha="center", va="bottom", fontsize=8)
    for r in range(1, C.N_CCD_ROWS + 1):
        zc = float(instrument.row_zeta(r)) * RAD2DEG
        ax.text((col0 - (C.N_AF_COLUMNS - 0.5) * pitch) * RAD2DEG - 0.008, zc, f"row {r}", ha="left",
                va="center", fontsize=8, rotation=90)
    size = 6.0 + 40.0 * np.clip((16.5 - g) / 6.5, 0, 1) ** 2
    sc = ax.scatter(eta, zeta, c=g, s=size, cmap="viridis_r", edgecolor="k", linewidths=0.3, zorder=3)
    ax.plot([eta_ref[k] * RAD2DEG], [0.0], marker="+", color="red", ms=14, mew=2, zorder=4,
            label="field centre (NEP) at the frame epoch")
    cb = fig.colorbar(sc, ax=ax, location="left", pad=0.01, shrink=0.85)
    cb.set_label("G [mag]")
    cb.ax.invert_yaxis()
    ax.set_xlim((col0 + 0.6 * pitch) * RAD2DEG, (col0 - (C.N_AF_COLUMNS - 0.5) * pitch) * RAD2DEG - 0.035)
    ax.set_ylim(float(instrument.row_zeta(1)) * RAD2DEG - 0.07, float(instrument.row_zeta(7)) * RAD2DEG + 0.085)
    ax.set_aspect("equal")
    ax.xaxis.set_major_locator(matplotlib.ticker.MultipleLocator(0.1))
    ax.yaxis.set_major_locator(matplotlib.ticker.MultipleLocator(0.05))
    ax.grid(True, color="0.8", lw=0.4, zorder=-1)
    ax.set_xlabel(r"AL field angle $\eta$ [deg]  (images move to the right, AF1 $\rightarrow$ AF9)")
    ax.set_ylabel(r"AC field angle $\zeta$ [deg]")
    fov = ["preceding", "following"][int(np.asarray(cd["frame_fov"].values)[k])]
    ax.set_title(title or f"{len(src)} stars with G < {_gmax(tree, g):g} on the astrometric field\n"
                          f"({fov} FoV, transit {ftr[k] + 1}, field centre on AF{centre_col + 1})", fontsize=11)
    ax.legend(loc="lower right", fontsize=8, framealpha=0.9)
    return fig


# --- Fig. 4: time dependence of the effects ----------------------------------------------------


EFFECT_PANELS = [("aberration", "aberration"), ("deflection", "solar light deflection"),
                 ("proper_motion", "proper motion"), ("calibration", "geometric calibration"),
                 ("parallax", "parallax")]


def effects_table(tree: xr.DataTree) -> pd.DataFrame:
    """Each effect per frame, differential with respect to the reference frame and averaged
    over the stars seen in both: columns ``effect``, ``direction``, ``frame``, ``t_h``
    (hours since frame 0), ``mean_uas``, ``std_uas``, ``n_stars``."""
    _need(tree, ["constant_data", "truth"], "the effects figure")
    if "effects" not in tree["truth"].children:
        raise ReportError("the effects figure needs the group truth/effects, which this file lacks")
    eff, cd = tree["truth/effects"], tree["constant_data"]
    frame = np.asarray(cd["frame_idx"].values)
    src = np.asarray(cd["source_idx"].values)
    n_src, n_frame = cd.sizes["source"], cd.sizes["frame"]
    t_h = (np.asarray(cd["frame_t"].values) - float(cd["frame_t"].values[0])) * 24.0
    rows = []
    for name, _ in EFFECT_PANELS:
        for direction, ax in (("AL", "eta"), ("AC", "zeta")):
            var = f"{name}_{ax}"
            if var not in eff.data_vars:
                continue
            grid = np.full((n_frame, n_src), np.nan)
            grid[frame, src] = np.asarray(eff[var].values)
            diff = (grid - grid[0][None]) * RAD2UAS
            for k in range(n_frame):
                d = diff[k][np.isfinite(diff[k])]
                rows.append({"effect": name, "direction": direction, "frame": k, "t_h": t_h[k],
                             "mean_uas": float(np.mean(d)) if d.size else np.nan,
                             "std_uas": float(np.std(d)) if d.size else np.nan, "n_stars": int(d.size)})
    return pd.DataFrame(rows)


def figure_effects(tree: xr.DataTree, title: str | None = None):
    """Time dependence of each effect over the scenario, averaged over all stars and
    differential with respect to the reference frame (paper Fig. 4); the error bars are
    the star-to-star standard deviation, one point per frame."""
    tab = effects_table(tree)
    present = [(n, lab) for n, lab in EFFECT_PANELS
               if n in set(tab["effect"]) and (n != "parallax" or np.nanmax(np.abs(tab[tab.effect == n].mean_uas)) > 0)]
    ncol = 2
    nrow = int(np.ceil(len(present) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(11, 3.6 * nrow), constrained_layout=True, squeeze=False)
    for ax, (name, label) in zip(axes.flat, present):
        sub = tab[tab.effect == name]
        peak = np.nanmax(np.abs(sub.mean_uas) + sub.std_uas)
        unit, f = ("mas", 1e-3) if peak >= 1000 else ("µas", 1.0)
        for j, (direction, color) in enumerate((("AL", AL_COLOR), ("AC", AC_COLOR))):
            d = sub[sub.direction == direction].sort_values("frame")
            # the 8 frames of a transit lie within ~30 s: a small offset keeps AL and AC apart
            x = d.t_h + (j - 0.5) * 0.12
            ax.errorbar(x, d.mean_uas * f, yerr=d.std_uas * f, fmt="o", ms=3, color=color, elinewidth=0.7,
                        capsize=0, alpha=0.85, label=f"{direction}: mean over stars ± star-to-star std")
        ax.axhline(0, color="0.6", lw=0.6)
        ax.set_title(f"differential {label}")
        ax.set_xlabel("time since the reference frame [h]")
        ax.set_ylabel(f"effect - effect in frame 0 [{unit}]")
        ax.legend(fontsize=7, loc="best")
    for ax in list(axes.flat)[len(present):]:
        ax.set_visible(False)
    n = int(tab[tab.frame == 0].n_stars.iloc[0]) if len(tab) else 0
    fig.suptitle(title or f"Time dependence of the astrometric effects, averaged over {n} stars ({fit_label(tree)})")
    return fig


# --- Fig. 5: residual std vs input sigma -----------------------------------------------------


def _bin_centres(df):
    return np.array([float(s.split("-")[0]) + 0.5 for s in df["gmag_bin"]])


def figure_std(fits: dict, title: str | None = None):
    """Standard deviation of the residuals per G bin (AL and AC) against the input
    sigma, with Poisson error bars, several fits overlaid (paper Fig. 5)."""
    fig, ax = plt.subplots(figsize=(8.5, 5.6), constrained_layout=True)
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    sigma = []
    for i, (label, tree) in enumerate(fits.items()):
        tab = diagnostics.stability_table(tree)
        sigma.append(tab[["gmag_bin", "direction", "sigma_input_uas"]])
        kind = model_kind(tree)
        style = KIND_STYLE[kind]
        # the paper's colours (red dashed perfect, green solid full) when each fit is its own kind
        kinds = [model_kind(t) for t in fits.values()]
        distinct = len(set(kinds)) == len(kinds) and set(kinds) <= {"perfect", "full"}
        color = {"perfect": "tab:red", "full": "tab:green"}.get(kind) if distinct else None
        color = color or palette[i % len(palette)]
        off = (i - 0.5 * (len(fits) - 1)) * 0.06
        for direction, marker in (("AL", "o"), ("AC", "s")):
            d = tab[tab.direction == direction]
            ax.errorbar(_bin_centres(d) + off, d.std_residual_uas * 1e-3, yerr=d.poisson_err_uas * 1e-3,
                        ls=style["ls"], marker=marker, ms=4.5, color=color, capsize=2.5, lw=1.3,
                        label=f"{label} {direction}")
    # the input sigma: rms of the Table 1 sigmas of the stars in each bin (mean over the fits)
    sig = pd.concat(sigma).groupby(["direction", "gmag_bin"], as_index=False)["sigma_input_uas"].mean()
    for direction in ("AL", "AC"):
        d = sig[sig.direction == direction]
        ax.plot(_bin_centres(d), d.sigma_input_uas * 1e-3, ls=":", marker="x", color="k", ms=6, lw=1,
                label=f"input sigma {direction}")
    ax.set_yscale("log")
    ax.set_xlabel("G magnitude bin (centre) [mag]")
    ax.set_ylabel("standard deviation of the residuals [mas]")
    ax.grid(True, which="both", color="0.9", lw=0.5)
    ax.text(0.02, 0.97, "upper curves: AC     lower curves: AL", transform=ax.transAxes, va="top", fontsize=8)
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    ax.set_title(title or "Residual standard deviation per magnitude bin vs input uncertainty (Poisson error bars)")
    return fig


# --- Fig. 6: normalised residuals --------------------------------------------------------------


def figure_residuals(tree: xr.DataTree, title: str | None = None):
    """Histograms of residual / input sigma with a fitted Gaussian (left) and residuals
    against magnitude with the input +-sigma (right), AL top, AC bottom (paper Fig. 6)."""
    from scipy import stats

    _need(tree, ["residuals", "constant_data"], "the residual figure")
    cd, res = tree["constant_data"], tree["residuals"]
    g = np.asarray(cd["gmag"].values)[np.asarray(cd["source_idx"].values)]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    gg = np.linspace(float(np.floor(g.min())), float(np.ceil(g.max())), 200)
    gg = gg[(gg >= instrument.TABLE1_G[0]) & (gg <= instrument.TABLE1_G[-1])]
    s_al, s_ac = instrument.noise_sigma(gg) if gg.size else (np.array([]), np.array([]))
    for row, (direction, rv, sv, sig_curve, color) in enumerate(
            (("AL", "eta", "sigma_eta", s_al, AL_COLOR), ("AC", "zeta", "sigma_zeta", s_ac, AC_COLOR))):
        r = np.asarray(res[rv].values)
        s = np.asarray(cd[sv].values)
        z = r / s
        mu, sd = stats.norm.fit(z)
        ax = axes[row, 0]
        lim = max(5.0, float(np.ceil(np.percentile(np.abs(z), 99.9))))
        bins = np.linspace(-lim, lim, 81)
        ax.hist(z, bins=bins, density=True, color=color, alpha=0.45, label=f"{direction}: {len(z)} observations")
        x = np.linspace(-lim, lim, 400)
        ax.plot(x, stats.norm.pdf(x, mu, sd), color="k", lw=1.4, label=f"Gaussian fit: mean {mu:+.3f}, sd {sd:.3f}")
        ax.plot(x, stats.norm.pdf(x), color="0.5", ls="--", lw=1, label="N(0, 1)")
        ax.set_xlabel(f"{direction} residual / input sigma [1]")
        ax.set_ylabel("probability density [1]")
        ax.legend(fontsize=7.5, loc="upper left")
        ax = axes[row, 1]
        ax.scatter(g, r * RAD2MAS, s=1.5, alpha=0.25, color=color, rasterized=True)
        if gg.size:
            for sign in (1, -1):
                ax.plot(gg, sign * sig_curve * RAD2MAS, color="k", lw=1, ls="--",
                        label="input ±1 sigma (Table 1)" if sign == 1 else None)
                ax.plot(gg, sign * 3 * sig_curve * RAD2MAS, color="0.4", lw=0.8, ls=":",
                        label="input ±3 sigma" if sign == 1 else None)
        ax.set_xlabel("G [mag]")
        ax.set_ylabel(f"{direction} residual (observed - fitted) [mas]")
        ax.legend(fontsize=7.5, loc="upper left")
    fig.suptitle(title or f"Residuals of the {KIND_STYLE[model_kind(tree)]['label']} fit ({fit_label(tree)}, "
                          f"{cd.sizes['source']} stars, G < {_gmax(tree, g):g})")
    return fig


# --- Fig. 7: stability ---------------------------------------------------------------------------


def figure_stability(fits: dict, title: str | None = None):
    """Stability ``|std(residual) - sigma_input|`` per G bin with Poisson error bars (upward,
    log axis), AL (red) and AC (blue); dashed: perfect instrument, solid: full linear model
    (Fig. 7)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), constrained_layout=True)
    n = len(fits)
    shades = np.linspace(1.0, 0.45, max(n, 1))
    counts: dict = {}
    for i, (label, tree) in enumerate(fits.items()):
        tab = diagnostics.stability_table(tree)
        kind = model_kind(tree)
        j = counts.setdefault(kind, 0)
        counts[kind] += 1
        style = KIND_STYLE[kind]
        off = (i - 0.5 * (n - 1)) * 0.05
        for ax, direction, base in ((axes[0], "AL", AL_COLOR), (axes[1], "AC", AC_COLOR)):
            d = tab[tab.direction == direction]
            color = matplotlib.colors.to_rgba(base, alpha=float(shades[min(j, n - 1)]))
            # upper Poisson bars only: on the log axis a bar reaching below zero cannot be drawn
            yerr = np.vstack([np.zeros(len(d)), d.poisson_err_uas.to_numpy()])
            eb = ax.errorbar(_bin_centres(d) + off, d.stability_uas, yerr=yerr, ls=style["ls"],
                             marker="o", ms=4, lw=1.6, capsize=2.5, elinewidth=0.8, color=color,
                             label=f"{label} ({style['label']})")
            for bar in eb[2]:
                bar.set_alpha(0.45)
    for ax, direction in zip(axes, ("AL", "AC")):
        ax.set_xlabel("G magnitude bin (centre) [mag]")
        ax.set_ylabel(f"{direction} stability |std - sigma| [µas]")
        ax.set_yscale("log")
        ax.grid(True, color="0.9", lw=0.5)
        ax.legend(fontsize=7)
        ax.set_title(f"{direction}")
    fig.suptitle(title or "Stability of the differential reference frame (dashed: perfect instrument, "
                          "solid: full linear model; bars: + Poisson error)")
    return fig


# --- the report ----------------------------------------------------------------------------------


def _unique_labels(trees, labels=None):
    out = {}
    for i, t in enumerate(trees):
        base = labels[i] if labels and i < len(labels) else fit_label(t, f"fit{i + 1}")
        name, k = base, 2
        while name in out:
            name, k = f"{base}#{k}", k + 1
        out[name] = t
    return out


def stability_all(fits: dict) -> pd.DataFrame:
    """The stability tables of several fits, with a trailing ``fit`` column."""
    parts = []
    for label, tree in fits.items():
        t = diagnostics.stability_table(tree)
        t["fit"] = label
        parts.append(t)
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in label)


def make_report(fits, out_dir, labels=None, *, field_fit=None, effects_fit=None, extra_sections=None) -> dict:
    """Write ``stability.csv``, the figures and ``index.html`` for one or more fits.

    Parameters
    ----------
    fits : sequence of DataTree or path
        Fit files (``diffastro solve``/``run``); the first one gives Figs. 3, 4 and 6 unless
        ``field_fit``/``effects_fit`` name another label.
    out_dir : path
        Output directory (created).
    labels : list of str, optional
        Legend labels (default: the card names).

    Returns
    -------
    dict of name -> Path of every file written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trees = [_tree(f) for f in fits]
    if not trees:
        raise ReportError("no fit files given")
    for i, t in enumerate(trees):
        _need(t, ["residuals", "constant_data"], f"fit {i + 1}")
    fd = _unique_labels(trees, labels)
    first = next(iter(fd))
    written: dict = {}
    notes: list[str] = []
    table = stability_all(fd)
    written["stability.csv"] = write_csv(out / "stability.csv", table)
    ftree = fd.get(field_fit or first, fd[first])
    written["fig3_field.png"] = save_figure(figure_field(ftree), out / "fig3_field.png")
    etree = fd.get(effects_fit or first, fd[first])
    try:
        written["fig4_effects.png"] = save_figure(figure_effects(etree), out / "fig4_effects.png")
    except ReportError as err:
        notes.append(f"Fig. 4 not drawn: {err}")
    written["fig5_std.png"] = save_figure(figure_std(fd), out / "fig5_std.png")
    main = effects_fit if effects_fit in fd else first
    written["fig6_residuals.png"] = save_figure(figure_residuals(fd[main]), out / "fig6_residuals.png")
    for label, tree in fd.items():
        if label != main:
            name = f"fig6_residuals_{_slug(label)}.png"
            written[name] = save_figure(figure_residuals(tree), out / name)
    written["fig7_stability.png"] = save_figure(figure_stability(fd), out / "fig7_stability.png")
    written["index.html"] = write_text(out / "index.html", _index_html(fd, table, written, notes, extra_sections))
    return written


FIG_CAPTIONS = {
    "fig3_field.png": "Fig. 3 — the star field on the astrometric focal plane when the field centre crosses AF5, "
                      "coloured by G magnitude (shaded CCDs carry calibration unknowns).",
    "fig4_effects.png": "Fig. 4 — time dependence of the astrometric effects, averaged over the stars, differential "
                        "with respect to the reference frame (transit 1, AF1); bands: star-to-star scatter.",
    "fig5_std.png": "Fig. 5 — standard deviation of the residuals per magnitude bin against the input sigma "
                    "(Table 1), Poisson error bars (std / sqrt(n_stars)).",
    "fig6_residuals.png": "Fig. 6 — normalised residuals with a Gaussian fit (left) and residuals against magnitude "
                          "(right), AL top and AC bottom.",
    "fig7_stability.png": "Fig. 7 — stability |std - sigma| per magnitude bin, AL (red) and AC (blue); dashed: "
                          "perfect instrument, solid: full linear model.",
}


def _index_html(fits, table, written, notes, extra_sections=None) -> str:
    rows = []
    for label, tree in fits.items():
        al, ac = diagnostics.normalized_residual_std(tree)
        cd = tree["constant_data"]
        post = tree["posterior"].attrs if "posterior" in tree.children else {}
        rows.append(f"<tr><td>{html.escape(label)}</td><td>{html.escape(KIND_STYLE[model_kind(tree)]['label'])}</td>"
                    f"<td>{cd.sizes['source']}</td><td>{cd.sizes['obs']}</td><td>{al:.3f}</td><td>{ac:.3f}</td>"
                    f"<td>{html.escape(str(post.get('method', '?')))}</td></tr>")
    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>diffastro report</title>",
             "<style>body{font-family:sans-serif;max-width:1150px;margin:auto;padding:1em}"
             "table{border-collapse:collapse;font-size:0.85em;margin-bottom:1em}td,th{border:1px solid #bbb;"
             "padding:2px 6px;text-align:right}img{max-width:100%;border:1px solid #ddd}"
             "figure{margin:1.5em 0}</style></head><body>",
             "<h1>Differential reference frame report</h1>",
             "<p>Residual statistics of overlapping-frame plate solutions (Abbas et al. 2017, Figs. 3–7). "
             "Angles in micro-arcseconds (µas) unless stated.</p>",
             "<h2>Fits</h2><table><tr><th>fit</th><th>model</th><th>stars</th><th>observations</th>"
             "<th>std(r/σ) AL</th><th>std(r/σ) AC</th><th>method</th></tr>", *rows, "</table>",
             *(extra_sections or []),
             "<h2>Stability table</h2><p>One row per G bin and direction: <code>stability_uas</code> = "
             "|std_residual − sigma_input|, <code>poisson_err_uas</code> = std / √n_stars "
             "(also in <a href='stability.csv'>stability.csv</a>).</p>",
             table.to_html(index=False, float_format=lambda v: f"{v:.2f}", border=0)]
    for note in notes:
        parts.append(f"<p><em>{html.escape(note)}</em></p>")
    parts.append("<h2>Figures</h2>")
    for name in written:
        if not name.endswith(".png"):
            continue
        cap = FIG_CAPTIONS.get(name) or FIG_CAPTIONS["fig6_residuals.png"] + f" ({name[15:-4]})"
        parts.append(f"<figure><img src='{html.escape(name)}' alt='{html.escape(name)}'>"
                     f"<figcaption>{html.escape(cap)}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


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


def run_card(name: str, overrides: dict | None = None, seed: int = 0, *, progress: bool = False,
             fit_path=None, reuse: bool = False) -> dict:
    """Simulate and MAP-solve one card; returns a record with the fit tree or the reason it failed.

    An under-determined card (:class:`solver.UnderdeterminedError`) is a result, not a
    failure: it is recorded with its message and the rule-of-thumb counts.  With
    ``reuse``, an existing ``fit_path`` is read instead of simulating and solving again."""
    from . import cards, fit, forecast, io, simulate, solver

    card = cards.load_card(name, overrides or None)
    rec = {"card": name, "model": card_kind(card), "gmag_max": card["scenario"]["gmag_max"], "seed": seed,
           "status": "ok", "message": "", "tree": None}
    if reuse and fit_path is not None and Path(fit_path).exists():
        tree = io.read_tree(fit_path)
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
    except solver.UnderdeterminedError as err:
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
    from . import fit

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
    from .plate import layout_from

    cd = tree["constant_data"]
    lay = layout_from(tree, card)
    rec["n_stars"] = int(cd.sizes["source"])
    rec["n_stars_g13"] = int(np.sum(np.asarray(cd["gmag"].values) < 13.0))
    rec["n_obs"] = int(cd.sizes["obs"])
    rec["n_unknowns"] = int(lay.n_params)
    rec["n_cal_unknowns"] = int(lay.n_cal)


def _summarise(rec: dict, tree: xr.DataTree) -> None:
    """Residual statistics of a fit and its Fisher forecast, into a run record."""
    from . import forecast

    al, ac = diagnostics.normalized_residual_std(tree)
    rec["norm_std_al"], rec["norm_std_ac"] = al, ac
    fc = forecast.forecast(tree)
    rec["forecast"] = fc
    h = fc.leverage
    # residual / sigma keeps the variance 1 - h (leverage h): the degrees-of-freedom expectation
    rec["expected_norm_std_al"] = float(np.sqrt(np.mean(1.0 - h[:, 0])))
    rec["expected_norm_std_ac"] = float(np.sqrt(np.mean(1.0 - h[:, 1])))
    rec["effective_parameters"] = fc.effective_parameters
    rec["measurements_per_free_unknown"] = fc.counts["measurements_per_free_unknown"]
    rec["min_stars_per_ccd"] = fc.counts.get("min_stars_per_ccd")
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


def run_paper(out_dir, *, quick: bool = False, seed: int = PAPER_SEED, cards_list=None,
              overrides: list | None = None, progress: bool = False, write_fits: bool = True, reuse: bool = False,
              log=print) -> dict:
    """Run the paper's experiments and write the comparison table and the figures.

    Writes ``paper.md`` (table + figures), ``paper_findings.csv``, ``paper_runs.csv``,
    ``stability.csv`` (all fits), the report figures (Figs. 5 and 7 overlay the faintest
    perfect-instrument and full-model fits, as the paper; Figs. 3, 4 and 6 show the
    faintest full-model fit), ``fig_forecast.png``, ``index.html`` and, unless
    ``write_fits`` is false, ``fits/<card>.nc``.  Returns the records."""
    from . import cards

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = list(cards_list or (QUICK_CARDS if quick else PAPER_CARDS))
    base = QUICK_OVERRIDES if quick else PAPER_OVERRIDES
    ov = _deep_merge(base, cards.parse_set(overrides) if overrides else {})
    if write_fits:
        (out / "fits").mkdir(exist_ok=True)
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
    runs = pd.DataFrame([{c: r.get(c) for c in RUN_COLUMNS} for r in records.values()])
    findings = paper_findings(records)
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
        from . import forecast

        fc = forecast.forecast_vs_fits({k: records[k] for k in ok})
        fc.attrs["unsolved"] = [(r["model"], r["gmag_max"], r["measurements_per_free_unknown"],
                                 r.get("min_stars_per_ccd")) for r in records.values() if r["status"] != "ok"]
        write_csv(out / "forecast_vs_fit.csv", fc)
        forecast_fig = save_figure(forecast.figure_forecast(fc), out / "fig_forecast.png")
        extra_html = ["<h2>The paper's findings</h2>", findings.to_html(index=False, border=0, escape=True),
                      "<p>Runs: <a href='paper_runs.csv'>paper_runs.csv</a>; Markdown: <a href='paper.md'>paper.md"
                      "</a>.</p>",
                      "<figure><img src='fig_forecast.png' alt='fig_forecast.png'><figcaption>Fisher forecast (no fit) "
                      "against the Laplace sd of the fits and the rms MAP error, over the magnitude limits; data per "
                      "unknown and calibration coverage with the under-determined cards.</figcaption></figure>"]
        written = make_report(overlay, out, labels=order, field_fit=full_key, effects_fit=full_key,
                              extra_sections=extra_html)
        # stability.csv of make_report holds the overlaid fits; the study's holds all of them
        write_csv(out / "stability.csv", fits_all)
    md = _paper_md(findings, runs, written, quick, seed, ov, forecast_fig)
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
    parts = [f"# Abbas et al. (2017) reproduced with diffastro_bayes\n",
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


# --- command line ----------------------------------------------------------------------------------


def _use_agg():
    """The commands draw off-screen, whatever the environment's default backend."""
    matplotlib.use("Agg", force=True)


def cmd_report(args):
    _use_agg()
    written = make_report(args.fits, args.out, labels=args.label)
    print(f"report of {len(args.fits)} fit(s) -> {args.out}: " + ", ".join(sorted(written)))


def cmd_paper(args):
    _use_agg()
    t0 = time.perf_counter()
    records = run_paper(args.out, quick=args.quick, seed=args.seed, cards_list=args.cards, overrides=args.set,
                        progress=not args.quiet, write_fits=not args.no_fits, reuse=args.reuse)
    findings = pd.read_csv(Path(args.out) / "paper_findings.csv")
    print(f"{len(records)} experiments in {time.perf_counter() - t0:.0f} s -> {args.out}/paper.md")
    for _, row in findings.iterrows():
        print(f"- {row['finding']}: {row['this package']}  [reproduced: {row['reproduced']}]")


def add_cli(sub):
    s = sub.add_parser("report", help="stability table, paper-style figures and index.html for fit files",
                       description="Write stability.csv (residual std per G bin vs input sigma, AL and AC), the "
                                   "figures of Abbas et al. (2017) Figs. 3-7 as PNG and a one-page index.html "
                                   "for one or more fit files (several fits are overlaid in Figs. 5 and 7).")
    s.add_argument("fits", nargs="+", help="fit files from 'diffastro solve' or 'diffastro run'")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--label", action="append", help="legend label per fit, in order (default: card names)")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("paper", help="run the paper's experiments and compare with its findings",
                       description="Simulate and MAP-solve the paper's cards (perfect, linear_pm, full at G < 13..16) "
                                   "and write our numbers next to the paper's findings (paper.md, paper_findings.csv, "
                                   "paper_runs.csv) with the figures. An under-determined card (the full model at "
                                   "G < 13) is recorded as a finding.")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--quick", action="store_true",
                   help="reduced sizes: G < 13 and 14 only, 4 transits, 100 Laplace draws (for tests)")
    s.add_argument("--cards", nargs="+", default=None, help="run only these cards (default: all of the study)")
    s.add_argument("--seed", type=int, default=PAPER_SEED,
                   help=f"random seed, the same for every card (default {PAPER_SEED}: a field with 38 stars at G < 13, "
                        "like the paper's 37)")
    s.add_argument("--reuse", action="store_true", help="read existing fits/<card>.nc instead of refitting")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override an entry of every card")
    s.add_argument("--no-fits", action="store_true", help="do not keep the fit files (fits/<card>.nc)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=cmd_paper)
