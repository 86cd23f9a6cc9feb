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
# # A target star with an orbit: the frame, the target's track, the orbit posterior
#
# A differential reference frame exists to measure something else. Here one target star
# of G = 15 near the field centre carries a Keplerian photocentre orbit (an unseen
# companion: card section `[targets.orbit]`, `physics/orbit.py`, the Kepler equation
# solved by `jaxoplanet`). The simulator adds the orbit to the target's direction; the
# analyst
#
# 1. solves the frame from the reference stars alone (held out: the target does not
#    inform it),
# 2. fits the target without an orbit (its reference-epoch position and proper motion)
#    and looks at its residual track, with the uncertainty of each observation (its own
#    noise and what the frame adds),
# 3. samples the orbit's posterior with NUTS (`infer/orbit.py`: the frame's Laplace
#    covariance propagated into the target's observations, the linear parameters
#    marginalised).
#
# Sizes: the default card (G < 16, 8 transits = 24 h). With `DIFFASTRO_NB_SMALL=1` (the
# test suite): 4 transits x 4 columns, G < 14, and a short NUTS run in the most probable
# period alias only.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

from diffastro_bayes import cards, simulate
from diffastro_bayes.analysis import orbit_study
from diffastro_bayes.infer import orbit as orbit_model
from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics import orbit as O

SMALL = os.environ.get("DIFFASTRO_NB_SMALL", "0") == "1"
SIZE = {"scan": {"n_transits": 4, "n_columns": 4}, "scenario": {"gmag_max": 14.0}} if SMALL else {}
ORBIT = {"a_uas": 1500.0, "period_d": 0.3, "ecc": 0.3, "inc_deg": 50.0, "omega_deg": 50.0, "node_deg": 110.0,
         "tperi_d": 0.1}
card = cards.load_card("default", {**SIZE, "targets": {"n": 1, "radius_max_deg": 0.05, "gmag": 15.0,
                                                      "orbit": ORBIT}})
NUTS = {"num_warmup": 100, "num_samples": 100, "num_chains": 1, "max_modes": 1} if SMALL else {}
SEED = 1
print(card["name"], "| G <", card["scenario"]["gmag_max"], "|", card["scan"]["n_transits"], "transits | orbit:",
      ORBIT)

# %% [markdown]
# ## Simulate: the reference stars and the target
# `constant_data/is_target` marks the target; the orbit's elements are in the `truth`
# group (`orbit_period` ... `orbit_a`, internal units), its displacement of each
# observation in `truth/effects/orbit_eta`, `orbit_zeta`.

# %%
sim = simulate.simulate(card, seed=SEED)
cd, tr = sim["constant_data"], sim["truth"]
is_t = cd["is_target"].values.astype(bool)
print(f"{(~is_t).sum()} reference stars, {is_t.sum()} target, {cd.sizes['obs']} observations")
fig, ax = plt.subplots(figsize=(5, 4))
ax.scatter(tr["eta0"].values[~is_t] / C.DEG2RAD, tr["zeta0"].values[~is_t] / C.DEG2RAD, s=4, label="reference")
ax.scatter(tr["eta0"].values[is_t] / C.DEG2RAD, tr["zeta0"].values[is_t] / C.DEG2RAD, s=60, marker="*",
           color="C3", label="target")
ax.set(xlabel="eta0 [deg] (along scan)", ylabel="zeta0 [deg] (across scan)", title="the field in the reference frame")
ax.legend()
plt.show()

# %% [markdown]
# ## The frame, and the target fitted without an orbit
# `orbit_study.orbit_geometry` solves the frame (MAP + Laplace) from the reference
# stars, fits the target's position and proper motion given it, and linearises the
# target's observations there: its whitened residuals, its Jacobian with respect to its
# own parameters, and the frame's covariance of its rows, `Jg Sigma_g Jg^T` (solves through
# the frame MAP's factorisation). The uncertainty of each observation is its own Table 1
# sigma plus what the frame adds, `diag(Jg Sigma_g Jg^T)`.

# %%
geo = orbit_study.orbit_geometry(sim, card)[0]
d = orbit_study.orbit_data(geo)
frame_sd = np.sqrt(np.diagonal(geo.k_frame)) * geo.sigma  # [rad]
al = geo.al
print(f"target source_id {geo.source_id}: {al.sum()} AL and {(~al).sum()} AC measurements")
print(f"per-observation sigma AL {np.median(geo.sigma[al]) / C.UAS2RAD:.0f} uas (Table 1), "
      f"the frame adds {np.median(frame_sd[al]) / C.UAS2RAD:.1f} uas in quadrature")
res_al = -geo.r[al] * geo.sigma[al] / C.UAS2RAD  # observed minus predicted, orbit-free fit [uas]
print(f"orbit-free fit: chi2 / n of the AL residuals = {np.mean(geo.r[al] ** 2):.1f} (an orbit is there)")

# %% [markdown]
# ## The orbit posterior
# Priors (stated in `infer/orbit.py`): log-uniform period in [0.05, 1.5] d (over 24 h
# only periods of hours to about a day are visible: longer orbits are absorbed by the
# position and proper motion), uniform eccentricity in [0, 0.9], uniform periastron
# phase, isotropic orientation (cos i, omega, node uniform), semi-major axis uniform in
# [0, 2000] uas (importance weights from a Thiele-Innes N(0, (1000 uas)^2) proposal,
# which is analytic given the period but not isotropic). NUTS samples (period, ecc, phase);
# the position, proper motion and Thiele-Innes constants are drawn from their exact
# Gaussian conditional. The period posterior has aliases: a grid scan finds them, NUTS
# samples each, and bridge sampling weighs them (`draws["modes"]`).

# %%
prior = orbit_model.OrbitPrior(p_min=0.05, p_max=1.5, ti_sd=1000.0 * C.UAS2RAD)
draws = orbit_model.sample(d, prior, seed=SEED, **NUTS)
truth = orbit_study.truth_elements(sim, geo.source_id)
z = orbit_study.element_z(draws, truth)
print(f"orbit posterior: {len(draws['period'])} draws, {draws['divergences']} divergences, r_hat {draws['r_hat']:.3f}")
for m in draws["modes"]:
    print(f"  period alias {np.exp(m['lo']):.4f} .. {np.exp(m['hi']):.4f} d: posterior mass {m['weight']:.3f}")
unit = {"period": (1.0, "d"), "ecc": (1.0, ""), "inc": (C.DEG2RAD, "deg"), "omega": (C.DEG2RAD, "deg"),
        "node": (C.DEG2RAD, "deg"), "tperi": (1.0, "d"), "a": (C.UAS2RAD, "uas")}
for k in orbit_study.ELEMENTS:
    f, u = unit[k]
    print(f"{k:7s} truth {truth[k] / f:9.3f}  posterior {np.mean(draws[k]) / f:9.3f} +- {np.std(draws[k]) / f:8.3f} {u:4s}"
          f"  z {z[k]:+.2f}")

# %% [markdown]
# ## The target's track with its uncertainty band
# Along scan: the residuals of the orbit-free fit (observed minus predicted), with
# their own-noise error bars, and the posterior band (16-84 %) of what the orbit model
# predicts for them (the orbit plus the shift of position and proper motion it implies).
# On the sky: posterior draws of the photocentre orbit against the truth.

# %%
pred = orbit_study.predicted_rows(d, draws) * geo.sigma[None] / C.UAS2RAD
t_h = geo.t * 24.0
order = np.argsort(t_h[al])
lo, mid, hi = np.percentile(pred[:, al][:, order], [16, 50, 84], axis=0)
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
ax1.errorbar(t_h[al], res_al, yerr=geo.sigma[al] / C.UAS2RAD, fmt=".", ms=3, alpha=0.5, label="AL residual")
ax1.fill_between(t_h[al][order], lo, hi, color="C3", alpha=0.4, label="posterior 16-84 %")
ax1.plot(t_h[al][order], mid, color="C3", lw=0.8)
ax1.set(xlabel="time [h]", ylabel="AL residual [uas]", title="the target's track (orbit-free fit removed)")
ax1.legend()
tt = np.linspace(0.0, truth["period"], 200)
for k in np.linspace(0, len(draws["period"]) - 1, 30).astype(int):
    dr, dd = O.offset_ti(tt, draws["period"][k], draws["ecc"][k], draws["tperi"][k],
                         tuple(draws[c][k] for c in "ABFG"))
    ax2.plot(np.asarray(dr) / C.UAS2RAD, np.asarray(dd) / C.UAS2RAD, color="C0", alpha=0.2, lw=0.8)
dr, dd = O.offset(tt, O.Elements(**truth))
ax2.plot(np.asarray(dr) / C.UAS2RAD, np.asarray(dd) / C.UAS2RAD, color="k", lw=2, label="truth")
ax2.set(xlabel="d ra* [uas]", ylabel="d dec [uas]", title="photocentre orbit: posterior draws", aspect="equal")
ax2.invert_xaxis()
ax2.legend()
plt.show()

# %% [markdown]
# ## What was measured
# The AL direction barely turns in 24 h of EPSL: the orbit is seen almost only along
# scan (AC sigmas are ~10x larger), so the inclination and the node are constrained
# mostly by the AC data and remain broad, as does the eccentricity; the period is the
# sharp one (full size, seed 1: 0.291 +- 0.007 d for 0.3 d), the amplitude is known to
# ~20 %. Over one day the period posterior also has aliases of the 6 h spin: the chains
# start in the highest peak of a grid and stay in that mode, which for some targets is
# an alias (README "Injected orbits"). The detection thresholds as a function of G are
# in the README, from `analysis/orbit_study.threshold`.
