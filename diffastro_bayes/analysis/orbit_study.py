"""Injected orbits of target stars: the orbit posterior and the detection study (issue 14, item 4).

:func:`orbit_geometry` solves the frame from the reference stars (held out), fits each
target without an orbit (``analysis/targets.py``), and linearises the target's
observations there: whitened residual rows, the Jacobian with respect to the target's
own parameters, the frame's covariance of the rows ``Jg Sigma_g Jg^T`` (:func:`frame_row_cov`:
solves through the frame MAP's factorisation, ``MapResult.cov_g_times``, so the frame's
(G, G) covariance is never formed: 11k x 11k at 28 days), and the matrix ``S``
from (ra*, dec) offsets on the sky to the reference frame's tangent coordinates (from
the nominal attitude of the reference frame: known to the analyst, not the truth).
:func:`orbit_data` turns that into ``infer.orbit.OrbitData`` (with or without the
frame's covariance, at the target's G or another: the own noise is rescaled by Table 1),
:func:`posterior` samples it (``infer.orbit.sample``).

Detection (:func:`threshold`): for a known period and eccentricity, the orbit's
amplitude is a linear parameter; its sd after the target's position and proper motion
are fitted too (the projection out of ``Js``), with ``K`` (own noise plus the frame),
is ``sd_a(orientation, phase)``.  The 3-sigma threshold is ``3 sd_a``, its median over
isotropic orientations (cos i uniform, omega, node, periastron phase uniform).  Orbits
much longer than the baseline are absorbed by the position and proper motion (the
threshold grows as ~ (P / baseline)^2): the period grid is chosen per baseline.
"""

from __future__ import annotations

import logging
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from diffastro_bayes import solver
from diffastro_bayes.analysis import targets as _targets
from diffastro_bayes.infer import orbit as _orbit
from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics import instrument, scanning
from diffastro_bayes.physics import orbit as O
from diffastro_bayes.physics.geometry import to_tangent

ELEMENTS = tuple(O.ELEMENT_UNITS)
logger = logging.getLogger(__name__)


class TargetGeometry(NamedTuple):
    """One target's linearised observations (rows: its observed AL and AC measurements)."""

    r: np.ndarray  # (n,) whitened residuals at the orbit-free fit
    Js: np.ndarray  # (n, ns) whitened
    k_frame: np.ndarray  # (n, n) whitened: Jg Sigma_g Jg^T, the frame's covariance of the rows
    sigma: np.ndarray  # (n,) each row's sigma [rad]
    al: np.ndarray  # (n,) True: an AL row
    t: np.ndarray  # (n,) time [d]
    sky: np.ndarray  # (2, 2)
    s_hat: np.ndarray  # (ns,)
    gmag: float
    source_id: int


def sky_matrix(card: dict, ra: float, dec: float) -> np.ndarray:
    """``d(eta0, zeta0) / d(ra*, dec)`` at a star (ra, dec) [rad]: the reference frame's
    tangent coordinates of a small offset on the sky, from the nominal attitude at the
    reference frame's epoch (the analyst's scan law)."""
    law = scanning.build_scan(card)
    A = law.attitude(law.frame_t[0])
    ca, sa, cd, sd = np.cos(ra), np.sin(ra), np.cos(dec), np.sin(dec)
    p = jnp.array([cd * ca, cd * sa, sd])
    e_a, e_d = jnp.array([-sa, ca, 0.0]), jnp.array([-sd * ca, -sd * sa, cd])

    def f(o):
        u = p + o[0] * e_a + o[1] * e_d
        eta, zeta = scanning.field_angles(u / jnp.linalg.norm(u), A, law.frame_fov[0], law.basic_angle)
        return jnp.stack(to_tangent(eta, zeta, law.frame_eta_ref[0]))

    return np.asarray(jax.jacfwd(f)(jnp.zeros(2)))


def frame_row_cov(res, jg, gidx, chunk: int = 128) -> np.ndarray:
    """``Jg Sigma_g Jg^T`` (n, n) for rows whose frame Jacobian is ``jg`` (n, k) on the
    globals ``gidx`` (n, k) (``solver.linearize``'s local form; index G: none), with the
    frame MAP ``res``'s constrained Laplace covariance applied through its factorisation
    (``res.cov_g_times``), ``chunk`` rows' columns at a time: memory G x chunk, not G x G."""
    G = res.layout.n_global
    n = len(jg)
    out = np.empty((n, n))
    for i in range(0, n, chunk):
        j = np.arange(i, min(i + chunk, n))
        rhs = np.zeros((G + 1, len(j)))
        np.add.at(rhs, (gidx[j], np.arange(len(j))[:, None]), jg[j])
        x = np.vstack([np.asarray(res.cov_g_times(rhs[:G], chunk)), np.zeros((1, len(j)))])  # (G + 1, m)
        out[:, j] = np.einsum("nk,nkm->nm", jg, x[gidx])
    return 0.5 * (out + out.T)


def orbit_geometry(sim: xr.DataTree, card: dict, res=None) -> list[TargetGeometry]:
    """Every target's :class:`TargetGeometry` (held out: the frame from the reference stars;
    either elimination order of the solver); ``res``: that frame's MAP if already solved."""
    from diffastro_bayes.infer import fit

    is_t = _targets.target_mask(sim)
    t0 = time.perf_counter()
    res = fit.solve_map(_targets.subset(sim, ~is_t), card) if res is None else res
    t1 = time.perf_counter()
    tgt_tree = _targets.subset(sim, is_t)
    tp = _targets.problem(tgt_tree, card)
    s_hat, _, _ = _targets.laplace(tp, res.theta_g, res.cov_g_times)
    r, Js, Jg = (np.asarray(a) for a in solver.linearize(tp.lay, s_hat, res.theta_g, tp.data, tp.idx))
    gidx = np.asarray(tp.idx.gidx)
    cd = tgt_tree["constant_data"]
    t_obs, src = cd["t"].values, np.asarray(tp.data.source)
    observed = np.asarray(tp.data.observed)
    sig = np.stack([np.asarray(tp.data.sigma_eta), np.asarray(tp.data.sigma_zeta)], -1)
    out = []
    for k in range(tp.lay.n_src):
        m = (src == k)[:, None] & observed  # (obs, 2)
        rows = np.nonzero(m)
        out.append(TargetGeometry(
            r=r[rows], Js=Js[rows], k_frame=frame_row_cov(res, Jg[rows], gidx[rows[0]]), sigma=sig[rows],
            al=rows[1] == 0, t=t_obs[rows[0]],
            sky=sky_matrix(card, float(cd["ra"].values[k]), float(cd["dec"].values[k])),
            s_hat=np.asarray(s_hat[k]), gmag=float(tp.gmag[k]), source_id=int(tp.source_id[k])))
    logger.info(f"frame MAP ({res.order} first) {t1 - t0:.0f} s; the targets' fits and their rows' frame "
                f"covariance {time.perf_counter() - t1:.0f} s")
    return out


def orbit_data(g: TargetGeometry, *, frame: bool = True, gmag: float | None = None) -> _orbit.OrbitData:
    """The target's ``OrbitData``; ``gmag``: the same observations of a star of that G
    (own noise rescaled by Table 1, the frame's part unchanged)."""
    scale = np.ones(len(g.r))
    if gmag is not None:
        s_al, s_ac = (float(np.ravel(v)[0]) for v in instrument.noise_sigma(np.array([gmag]), allow_extrapolation=True))
        s0_al, s0_ac = (float(np.ravel(v)[0]) for v in instrument.noise_sigma(np.array([g.gmag]),
                                                                               allow_extrapolation=True))
        scale = np.where(g.al, s0_al / s_al, s0_ac / s_ac)  # whitened rows: multiply by sigma_old / sigma_new
    return _orbit.make_data(jnp.asarray(g.r * scale), jnp.asarray(g.Js * scale[:, None]), None, g.t, g.sky, None,
                            g.s_hat, frame=frame, k_frame=jnp.asarray(scale[:, None] * g.k_frame * scale[None, :]))


def threshold(d: _orbit.OrbitData, period: float, ecc: float = 0.0, n_orient: int = 200, seed: int = 0,
              k_sigma: float = 3.0) -> float:
    """Median (over isotropic orientations and phases) of ``k_sigma`` times the sd of the
    photocentre's semi-major axis [rad], known period and eccentricity."""
    rng = np.random.default_rng(seed)
    inc = np.arccos(rng.uniform(-1, 1, n_orient))
    omega, node, phase = (rng.uniform(0, 2 * np.pi, n_orient), rng.uniform(0, np.pi, n_orient),
                          rng.uniform(0, 1, n_orient))
    vals = _thresholds(d, period, ecc, *(jnp.asarray(a) for a in (inc, omega, node, phase)), k_sigma)
    return float(np.median(np.asarray(vals)))


@jax.jit
def _thresholds(d, period, ecc, inc, omega, node, phase, k_sigma):
    """``k_sigma / |u_perp|`` per orientation: ``u`` the whitened column of a unit orbit,
    ``u_perp`` its part orthogonal to the target's own parameters.  One triangular solve
    with every orientation's column (one compiled program per data shape)."""
    def raw(i, w, n, ph):
        return _orbit.orbit_columns(d, period, ecc, ph * period, whiten=False) @ jnp.stack(O.thiele_innes(1.0, i, w, n))

    u = jax.scipy.linalg.solve_triangular(d.L, jax.vmap(raw, out_axes=1)(inc, omega, node, phase), lower=True)
    Qs, _ = jnp.linalg.qr(d.Ms)
    u_perp = u - Qs @ (Qs.T @ u)
    return k_sigma / jnp.sqrt(jnp.sum(u_perp**2, axis=0))


def posterior(g: TargetGeometry, prior: _orbit.OrbitPrior, **kw) -> dict:
    """NUTS draws of the orbit of target ``g`` (``infer.orbit.sample``)."""
    return _orbit.sample(orbit_data(g), prior, **kw)


def element_z(draws: dict, truth: dict, quantile: bool = False) -> dict:
    """(posterior mean - truth) / posterior sd of each element: angles and the periastron
    time compared on the circle (the difference wrapped about the truth; the draws'
    (omega, node) twin nearest the true node).  ``quantile``: instead the normal quantile
    of the posterior mass above the truth, ``Phi^-1(P(x > truth))`` (the same for a
    Gaussian posterior; for a skewed or two-peaked one, e.g. inc between an orbit and its
    mirror, the mean and sd misstate where the truth lies; clipped to +-4)."""
    node = draws["node"].copy()
    omega = draws["omega"].copy()
    twin = np.abs(_wrap(node - truth["node"], 2 * np.pi)) > 0.5 * np.pi
    node[twin] += np.pi
    omega[twin] += np.pi
    diff = {"period": draws["period"] - truth["period"], "ecc": draws["ecc"] - truth["ecc"],
            "inc": draws["inc"] - truth["inc"], "a": draws["a"] - truth["a"],
            "omega": _wrap(omega - truth["omega"], 2 * np.pi), "node": _wrap(node - truth["node"], 2 * np.pi),
            "tperi": _wrap(draws["tperi"] - truth["tperi"], draws["period"])}
    if quantile:
        from scipy.special import ndtri

        n = len(draws["period"])
        return {k: float(np.clip(ndtri((np.sum(v > 0) + 0.5) / (n + 1)), -4, 4)) for k, v in diff.items()}
    return {k: float(np.mean(v) / max(np.std(v), 1e-300)) for k, v in diff.items()}


def recovery(draws: dict, truth: dict, k_sigma: float = 3.0) -> dict:
    """Whether the orbit posterior ``draws`` (``infer.orbit.sample``) recovers ``truth``.

    The period posterior is multimodal (aliases): "within ``k_sigma`` posterior sd" is
    judged in the mode (period window) that holds the true period, with that mode's
    posterior mass reported; a truth outside every sampled window is not recovered.
    ``z``: the mixture's z-scores, ``z_mode``: those of the truth's mode (None: outside),
    ``q_mode``: its quantile z-scores (``element_z(..., quantile=True)``; reported, not judged),
    ``mode_weight``: its mass, ``top``: whether it is the mode of most mass."""
    lp = np.log(truth["period"])
    modes = draws["modes"]
    j = next((i for i, m in enumerate(modes) if m["lo"] <= lp <= m["hi"]), None)
    z_mode = None if j is None else element_z(modes[j]["draws"], truth)
    q_mode = None if j is None else element_z(modes[j]["draws"], truth, quantile=True)
    w = 0.0 if j is None else modes[j]["weight"]
    return {"z": element_z(draws, truth), "z_mode": z_mode, "q_mode": q_mode, "mode": j, "mode_weight": w,
            "n_modes": len(modes),
            "top": j is not None and w == max(m["weight"] for m in modes),
            "recovered": z_mode is not None and all(abs(v) < k_sigma for v in z_mode.values())}


def _wrap(x, period):
    return (x + 0.5 * period) % period - 0.5 * period


def truth_elements(sim: xr.DataTree, source_id: int) -> dict:
    """The simulator's elements of a target (internal units)."""
    tr = sim["truth"].to_dataset()
    k = int(np.flatnonzero(sim["constant_data"]["source_id"].values == source_id)[0])
    return {e: float(tr[f"orbit_{e}"].values[k]) for e in ELEMENTS}



def predicted_rows(d: _orbit.OrbitData, draws: dict) -> np.ndarray:
    """Each draw's predicted change of the target's observation rows (draws, n) [whitened:
    multiply by the rows' sigma for rad]: ``Js ds + Jpos S offset(t)``, the quantity the
    data ``-r0`` estimate (the residuals of the orbit-free fit)."""
    Js = np.asarray(d.L @ d.Ms)
    ds = draws["s"] - np.asarray(d.s_hat)[None]
    off = np.asarray(jax.vmap(lambda p, e, tp, A, B, F, G: jnp.stack(O.offset_ti(d.t, p, e, tp, (A, B, F, G))))(
        *(jnp.asarray(draws[k]) for k in ("period", "ecc", "tperi", "A", "B", "F", "G"))))  # (draws, 2, n)
    o = np.einsum("ij,djn->din", np.asarray(d.sky), off)
    return ds @ Js.T + np.einsum("ni,din->dn", np.asarray(d.Jpos), o)


DETECTION_PERIODS_D = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
"""Periods of the detection study [d]: hours to days.  Over a baseline T an orbit of
P >~ T is mostly absorbed by the position and proper motion (its threshold grows
steeply), so the grid stops at a few baselines of the longest run."""


def detection_table(card: dict, *, baselines_transits=(8,), gmags=(13.0, 14.0, 15.0, 16.0),
                    periods=DETECTION_PERIODS_D, seed: int = 1, n_targets: int = 3, n_orient: int = 200):
    """The 3-sigma detection threshold of the photocentre's semi-major axis [uas] per
    baseline (``scan.n_transits``; 8 transits = 1 day), target G and period (circular
    orbits; the median over isotropic orientations and over ``n_targets`` targets within
    0.1 deg of the field centre), with the frame's covariance and with the target's own
    noise alone; ``sigma_al_uas`` (Table 1) and ``white_uas = 3 sigma_AL sqrt(2 / N_AL)``,
    the threshold of N_AL independent AL measurements of a face-on circular orbit, to
    compare with.  A pandas DataFrame."""
    import pandas as pd

    from diffastro_bayes import cards
    from diffastro_bayes.simulate.forward import simulate

    rows = []
    for n_tr in baselines_transits:
        c = cards.override(card, {"scan": {"n_transits": int(n_tr)},
                                  "targets": {"n": n_targets, "pattern": "disc", "radius_max_deg": 0.1, "gmag": 15.0,
                                              "orbit": {"a_uas": 0.0}}})
        t0 = time.perf_counter()
        geos = orbit_geometry(simulate(c, seed=seed), c)
        law = scanning.build_scan(c)
        baseline = float(law.frame_t[-1] - law.frame_t[0])
        logger.info(f"{n_tr} transits ({baseline:.2f} d): frame solved and {len(geos)} targets linearised "
                    f"({np.median([len(g.r) for g in geos]):.0f} rows each) in {time.perf_counter() - t0:.0f} s")
        for gmag in gmags:
            s_al = float(instrument.noise_sigma(np.array([gmag]), allow_extrapolation=True)[0][0])
            data = [(orbit_data(g, gmag=gmag), orbit_data(g, gmag=gmag, frame=False)) for g in geos]
            n_al = int(np.median([g.al.sum() for g in geos]))
            for p in periods:
                thr = np.median([threshold(d, p, n_orient=n_orient, seed=seed) for d, _ in data])
                own = np.median([threshold(d0, p, n_orient=n_orient, seed=seed) for _, d0 in data])
                rows.append({"n_transits": int(n_tr), "baseline_d": round(baseline, 2), "G": gmag, "period_d": p,
                             "threshold_uas": thr / C.UAS2RAD, "own_noise_uas": own / C.UAS2RAD,
                             "frame_adds_pct": 100.0 * (thr / own - 1.0), "sigma_al_uas": s_al / C.UAS2RAD,
                             "n_al": n_al, "white_uas": 3.0 * s_al * np.sqrt(2.0 / n_al) / C.UAS2RAD})
    return pd.DataFrame(rows)

