# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Posterior uncertainty: MAP/Laplace against NUTS
#
# The plate model is linear to high accuracy, so the Laplace approximation at the MAP
# should be the posterior.  Here we check that against NUTS (NumPyro, sampled on the
# gauge-constraint surface, whitened by the Laplace covariance), look at corner plots
# of a few plate constants and calibration coefficients, and at the posterior sd of the
# reference positions against magnitude, next to the Fisher forecast.
#
# `DIFFASTRO_NB_SMALL=1`: G < 14, 4 transits, one short chain (40 warm-up steps and 60
# draws: a smoke run, the sd ratios then scatter by ~15 %).  `DIFFASTRO_NB_CACHE=DIR` reuses the
# simulation and the MAP fit of the quickstart notebook.

# %%
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from diffastro_bayes import cards, io, simulate
from diffastro_bayes.analysis import forecast
from diffastro_bayes.infer import fit, nuts
from diffastro_bayes.physics import constants as C
from diffastro_bayes.plate import layout_from

SMALL = os.environ.get("DIFFASTRO_NB_SMALL", "0") == "1"
OVERRIDES = {"scan": {"n_transits": 4}, "scenario": {"gmag_max": 14.0}, "solver": {"n_draws": 200}} if SMALL else {}
SEED = 1
card = cards.load_card("default", OVERRIDES)
# the quickstart's simulation and MAP fit when DIFFASTRO_NB_CACHE holds them, else made here
cache = Path(os.environ.get("DIFFASTRO_NB_CACHE", "/nonexistent"))
tag = f"{'small' if SMALL else 'full'}_seed{SEED}"
sim_file, fit_file = cache / f"sim_{tag}.nc", cache / f"fit_{tag}.nc"
sim = io.read_tree(sim_file) if sim_file.exists() else simulate.simulate(card, seed=SEED)
print(f"{sim['constant_data'].sizes['source']} stars, {sim['constant_data'].sizes['obs']} observations")

# %% [markdown]
# ## MAP + Laplace

# %%
lap = io.read_tree(fit_file) if fit_file.exists() else fit.fit_tree(sim, fit.solve_map(sim, card), seed=SEED)
lay = layout_from(lap, card)
print(f"MAP: {lay.n_params} parameters; gauge: {lap['posterior'].attrs['gauge_constraints'].count(';') + 1} constraints")

# %% [markdown]
# ## NUTS
# Chains start at independent Laplace draws; R-hat, ESS and the ratio of the NUTS sd
# to the Laplace sd per block are stored in the posterior's attributes.

# %%
nuts_opts = dict(chains=1, warmup=40, draws=60) if SMALL else dict(chains=4, warmup=300, draws=500)
mc = nuts.fit_nuts(sim, card, progress=False, seed=SEED, **nuts_opts)
attrs = mc["posterior"].attrs
print(nuts.format_diagnostics(attrs))

# %% [markdown]
# ## Posterior sd per block: forecast, Laplace, NUTS

# %%
fc = forecast.forecast(sim, card)
cmp = forecast.compare_with_fit(lap, fc)
post = mc["posterior"]
nuts_sd = forecast.block_values({k: post[k].std(("chain", "draw")).values for k in post.data_vars}, lay)
cmp["nuts_rms_sd"] = [float(np.sqrt(np.mean(nuts_sd[b] ** 2))) * forecast.BLOCK_UNITS[b][1] for b in cmp.block]
cmp["nuts/laplace"] = cmp["nuts_rms_sd"] / cmp["laplace_rms_sd"]
print(cmp[["block", "unit", "forecast_rms_sd", "laplace_rms_sd", "nuts_rms_sd", "nuts/laplace", "error_rms"]]
      .to_string(index=False, float_format=lambda v: f"{v:.4g}"))

# %% [markdown]
# ## Corner plots: a few plate constants and calibration coefficients
# Laplace draws (grey) against NUTS draws (colour), centred on the MAP, in
# micro-arcseconds (plate offsets c, f and calibration) or 1e-9 (scale/rotation a, b).

# %%
def pick(tree, group="posterior"):
    p = tree[group]
    sel = {
        "plate[1].a [1e-9]": (p["plate"].isel(frame=1).sel(plate_coeff="a"), 1e9),
        "plate[1].c [µas]": (p["plate"].isel(frame=1).sel(plate_coeff="c"), C.RAD2UAS),
        "plate[9].f [µas]": (p["plate"].isel(frame=min(9, p.sizes["frame"] - 1)).sel(plate_coeff="f"), C.RAD2UAS),
        "cal_al[p,1,AF2,0] [µas]": (p["cal_al"].isel(fov=0, ccd_row=0, ccd_col=1, degree=0), C.RAD2UAS),
        "cal_al[p,1,AF2,1] [µas]": (p["cal_al"].isel(fov=0, ccd_row=0, ccd_col=1, degree=1), C.RAD2UAS),
    }
    return {k: np.asarray(v.values).reshape(-1) * f for k, (v, f) in sel.items()}


a, b = pick(lap), pick(mc)
centre = {k: float(np.mean(v)) for k, v in a.items()}
names = list(a)
n = len(names)
fig, axes = plt.subplots(n, n, figsize=(2.2 * n, 2.2 * n), constrained_layout=True)
for i, yi in enumerate(names):
    for j, xj in enumerate(names):
        ax = axes[i, j]
        if j > i:
            ax.set_visible(False)
            continue
        if i == j:
            ax.hist(a[xj] - centre[xj], bins=30, density=True, color="0.6", alpha=0.6, label="Laplace")
            ax.hist(b[xj] - centre[xj], bins=30, density=True, histtype="step", color="tab:blue", label="NUTS")
        else:
            ax.scatter(a[xj] - centre[xj], a[yi] - centre[yi], s=2, color="0.6", alpha=0.4)
            ax.scatter(b[xj] - centre[xj], b[yi] - centre[yi], s=2, color="tab:blue", alpha=0.5)
        if i == n - 1:
            ax.set_xlabel(xj, fontsize=7)
        if j == 0 and i > 0:
            ax.set_ylabel(yi, fontsize=7)
        ax.tick_params(labelsize=6)
axes[0, 0].legend(fontsize=6)
fig.suptitle("Laplace (grey) vs NUTS (blue), offsets from the Laplace mean")
plt.show()

# %% [markdown]
# ## Posterior sd of the reference positions against magnitude
# Faint stars carry the Table 1 noise of their magnitude; the sd per star follows it
# (AL: eta0, AC: zeta0), and the forecast predicts it without a fit.

# %%
g = sim["constant_data"]["gmag"].values
fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
for ax, name in zip(axes, ("eta0", "zeta0")):
    ax.scatter(g, lap["laplace_sd"][name].values * C.RAD2UAS, s=10, label="Laplace sd", color="0.4")
    ax.scatter(g, post[name].std(("chain", "draw")).values * C.RAD2UAS, s=8, marker="x", label="NUTS sd",
               color="tab:blue")
    ax.scatter(g, fc.sd[name] * C.RAD2UAS, s=30, facecolor="none", edgecolor="tab:red", label="forecast sd")
    ax.set_yscale("log")
    ax.set_xlabel("G [mag]")
    ax.set_ylabel(f"posterior sd of {name} [µas]")
    ax.legend(fontsize=8)
plt.show()
