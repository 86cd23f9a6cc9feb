"""The posterior of one target's photocentre orbit given the frame (issue 14, item 4).

Data: the target's observations, linearised about its held-out (orbit-free) fit ``s_hat``
with the frame at its MAP (``analysis/orbit_study.py`` builds :class:`OrbitData`).  With
whitened residuals ``r0`` and Jacobians ``Js`` (obs rows x star parameters), the model is

    -r0 = Js ds + Jpos o(t) + e,     e ~ N(0, K),   K = I + Jg Sigma_g Jg^T,

where ``ds`` moves the target's reference-epoch position and proper motion away from
``s_hat``, ``o(t) = S (d_ra*, d_dec)(t)`` is the photocentre's offset
(``physics/orbit.py``) turned into the reference frame's tangent coordinates by the
2 x 2 matrix ``S`` (from the nominal attitude, which the analyst knows), and the
frame's uncertainty enters through ``K``: the frame's Laplace covariance ``Sigma_g``
pushed through the target's Jacobian ``Jg`` with respect to the frame (plates and
calibration).  Laplace rather than per frame draw: the frame posterior is Gaussian to
high accuracy (the NUTS-vs-Laplace checks of ``tests/test_recovery.py``), the target
does not inform the frame (held out), and a Gaussian ``K`` gives the orbit's marginal
likelihood in closed form; a NUTS run per frame draw would cost hundreds of runs.

Parameters and priors (stated; :class:`OrbitPrior`):

* ``log_period`` uniform in ``[log p_min, log p_max]`` (log-uniform period);
* ``ecc`` uniform in ``[0, e_max]``;
* the periastron phase ``tperi / period`` uniform in ``[0, 1)`` (as the angle of a
  standard-normal 2-vector, so that the sampler sees no edge);
* the orientation isotropic (``cos i`` uniform in [-1, 1], ``omega`` and ``node``
  uniform) and the semi-major axis ``a`` uniform in ``[a_min, a_max]``
  (``isotropic=True``, the default); or (``isotropic=False``) the
  Thiele-Innes constants ``A, B, F, G`` iid ``N(0, ti_sd^2)``;
* ``ds`` iid ``N(0, (s_scale sd_own)^2)`` per parameter (``s_scale = 1000``: flat
  against the data).

The model is linear in ``beta = (ds, A, B, F, G)`` given ``(period, ecc, tperi)`` when the
Thiele-Innes constants have the Gaussian prior: ``beta`` is marginalised analytically,
NUTS samples the three non-linear parameters, and each draw's ``beta`` is then drawn
from its exact Gaussian conditional.  The Gaussian prior is not isotropic: with
``dA dB dF dG = a^3 (1 - cos^2 i) da dcos(i) domega dnode`` it implies
``p(a, cos i) ~ a^3 (1 - cos^2 i) exp(-a^2 (1 + cos^2 i) / (2 ti_sd^2))``, i.e.
``p(cos i) ~ (1 - cos^2 i) / (1 + cos^2 i)^2`` (edge-on orbits 3.4x as probable as
``i = 50 deg``) and ``a`` pushed up by ``a^3``: where the data leave the orbit's
across-scan part loose, the posterior of ``inc`` and ``a`` came out high (+1.6 and
+1.1 sd at 10x the detection threshold).  The isotropic prior is reached from the
Gaussian one by exact importance weights on the joint draws (:func:`log_weight`,
``PER_DRAW`` Thiele-Innes draws per NUTS draw): each window's draws are resampled by
weight and its evidence multiplied by the mean weight; the weights' effective sample
size is reported (``modes[j]["ess"]``).  ``ti_sd`` is then the proposal's scale (about
``a_max``: the weights grow as ``exp(a^2 / ti_sd^2)``).

Period aliases (:func:`sample`): over a day the transits are clustered by the 6 h spin
and the period posterior has aliases of comparable mass, which a single chain does not
cross.  A grid scan splits log P into windows, one per alias of most mass; NUTS samples
each window's restricted posterior and the windows are mixed in proportion to their
posterior mass, estimated by bridge sampling.  Chosen over tempering (which needs a
ladder of temperatures tuned per target and still mixes slowly between modes this
narrow) and over a grid in log P with NUTS over the rest (a NUTS run per grid point:
thousands); the windows' masses are checked against a dense-grid integration in
``tests/test_orbit_posterior.py``.
"""

from __future__ import annotations

import functools
import itertools
import logging
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.infer import NUTS

from diffastro_bayes import errors
from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics import orbit as O

logger = logging.getLogger(__name__)


class OrbitData(NamedTuple):
    """One target's linearised observations (rows: the observed AL/AC measurements)."""

    y: jax.Array  # (n,) L^-1 (-r0)
    Ms: jax.Array  # (n, ns) L^-1 Js
    Jpos: jax.Array  # (n, 2) Js's position columns (the orbit moves the position)
    t: jax.Array  # (n,) observation time [d]
    sky: jax.Array  # (2, 2) d(eta, zeta) / d(ra*, dec)
    L: jax.Array  # (n, n) Cholesky factor of K
    s_hat: jax.Array  # (ns,) linearisation point (reference-epoch position, proper motion)
    sd_own: jax.Array  # (ns,) sd of s given the frame (the scale of the ds prior)


class OrbitPrior(NamedTuple):
    p_min: float  # [d]
    p_max: float  # [d]
    ti_sd: float  # [rad] sd of each Thiele-Innes constant (isotropic: of the proposal)
    e_max: float = 0.9
    s_scale: float = 1000.0
    isotropic: bool = True  # False: A, B, F, G iid N(0, ti_sd^2) (not isotropic; a bool: the sampler traces it)
    a_min: float = 0.0  # [rad] isotropic: a uniform in [a_min, a_max]
    a_max: float = 0.0  # [rad] 0: 2 ti_sd



def a_range(prior: OrbitPrior) -> tuple[float, float]:
    """The isotropic prior's range of ``a`` [rad] (``a_max = 0``: ``2 ti_sd``)."""
    return float(prior.a_min), float(prior.a_max if prior.a_max > 0 else 2.0 * prior.ti_sd)


def log_weight(A, B, F, G, prior: OrbitPrior) -> np.ndarray:
    """log of (the prior's density / the Gaussian prior's) at Thiele-Innes constants (numpy).

    Isotropic: ``p(A, B, F, G) = p(a) / (4 pi^2 a^3 (1 - cos^2 i))`` (the volume element
    above; ``(omega, node)`` and ``(omega + pi, node + pi)`` give the same constants), so
    ``log w = log p(a) - 3 log a - log(1 - cos^2 i) + (A^2 + B^2 + F^2 + G^2) / (2 ti_sd^2)
    + 4 log ti_sd``, ``-inf`` outside ``[a_min, a_max]``; 0 for the Gaussian prior."""
    A, B, F, G = (np.asarray(x, dtype=float) for x in (A, B, F, G))
    if not prior.isotropic:
        return np.zeros(np.broadcast(A, B, F, G).shape)
    lo, hi = a_range(prior)
    u = 0.5 * (A**2 + B**2 + F**2 + G**2)
    v = A * G - B * F  # a^2 cos i
    a2 = u + np.sqrt(np.maximum(u**2 - v**2, 0.0))
    sin2 = np.maximum(1.0 - (v / np.maximum(a2, 1e-300)) ** 2, 1e-300)
    a = np.sqrt(a2)
    out = (-np.log(hi - lo) - 1.5 * np.log(np.maximum(a2, 1e-300)) - np.log(sin2) + u / prior.ti_sd**2
           + 4.0 * np.log(prior.ti_sd))
    return np.where((a >= lo) & (a <= hi), out, -np.inf)


def prior_draws(rng: np.random.Generator, prior: OrbitPrior, n: int) -> np.ndarray:
    """``n`` draws (n, 4) of ``(A, B, F, G)`` from the prior (the SBC's generator)."""
    if not prior.isotropic:
        return rng.normal(0.0, prior.ti_sd, (n, 4))
    lo, hi = a_range(prior)
    a, ci = rng.uniform(lo, hi, n), rng.uniform(-1.0, 1.0, n)
    w, nd = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 2 * np.pi, n)
    return np.stack([np.asarray(x) for x in O.thiele_innes(a, np.arccos(ci), w, nd)], 1)


def make_data(r, Js, Jg, t, sky, cov_g, s_hat, frame: bool = True, k_frame=None) -> OrbitData:
    """:class:`OrbitData` from the whitened residual rows ``r`` (n,), ``Js`` (n, ns), the
    full frame Jacobian ``Jg`` (n, G), times ``t`` (n,), ``sky`` (2, 2), the frame's
    covariance ``cov_g`` (G, G); ``frame=False``: own noise only (``K = I``).  ``k_frame``:
    ``Jg cov_g Jg^T`` (n, n) already formed (then ``Jg`` and ``cov_g`` are not read)."""
    n = len(r)
    k_frame = (Jg @ cov_g @ Jg.T if k_frame is None else k_frame) if frame else 0.0
    K = jnp.eye(n) + k_frame
    L = jnp.linalg.cholesky(K)
    solve = functools.partial(jax.scipy.linalg.solve_triangular, L, lower=True)
    Ms = solve(Js)
    D = Js.T @ jnp.linalg.solve(K, Js)
    return OrbitData(solve(-r), Ms, Js[:, :2], jnp.asarray(t), jnp.asarray(sky), L, jnp.asarray(s_hat),
                     jnp.sqrt(jnp.diag(jnp.linalg.inv(D))))


def orbit_columns(d: OrbitData, period, ecc, tperi, whiten: bool = True):
    """The whitened design columns (n, 4) of ``A, B, F, G`` (``L^-1 Jpos S d(ra*, dec)/dTI``;
    ``whiten=False``: without the ``L^-1``)."""
    X, Y = O.unit_orbit(d.t, period, ecc, tperi)
    zero = jnp.zeros_like(X)
    basis = jnp.stack([jnp.stack([zero, X]), jnp.stack([X, zero]), jnp.stack([zero, Y]), jnp.stack([Y, zero])])
    o = jnp.einsum("ij,kjn->kin", d.sky, basis)  # (4, 2, n) in (eta, zeta)
    cols = jnp.einsum("ni,kin->nk", d.Jpos, o)
    return jax.scipy.linalg.solve_triangular(d.L, cols, lower=True) if whiten else cols


def _design(d: OrbitData, prior: OrbitPrior, period, ecc, tperi):
    M = jnp.concatenate([d.Ms, orbit_columns(d, period, ecc, tperi)], axis=1)
    lam = jnp.concatenate([(prior.s_scale * d.sd_own) ** 2, jnp.full(4, prior.ti_sd**2)])
    return M, lam


def conditional(d: OrbitData, prior: OrbitPrior, period, ecc, tperi):
    """log marginal likelihood (up to a constant) and the Gaussian conditional of ``beta``
    (mean, Cholesky of the precision) at fixed (period, ecc, tperi)."""
    M, lam = _design(d, prior, period, ecc, tperi)
    Q = M.T @ M + jnp.diag(1.0 / lam)
    b = M.T @ d.y
    Lq = jnp.linalg.cholesky(Q)
    z = jax.scipy.linalg.solve_triangular(Lq, b, lower=True)
    mean = jax.scipy.linalg.solve_triangular(Lq.T, z, lower=False)
    logml = 0.5 * z @ z - jnp.sum(jnp.log(jnp.diag(Lq))) - 0.5 * jnp.sum(jnp.log(lam))
    return logml, mean, Lq



def pad(d: OrbitData, n: int) -> OrbitData:
    """``d`` with ``n - len(d.y)`` empty rows appended (``y, Ms, Jpos = 0``, ``K``'s
    block the identity, ``t = 0``): the same likelihood to rounding, one array shape for
    targets of different row counts (so that the jitted sampler is reused)."""
    m = n - d.y.shape[0]
    if m <= 0:
        return d
    L = jnp.block([[d.L, jnp.zeros((d.L.shape[0], m))], [jnp.zeros((m, d.L.shape[0])), jnp.eye(m)]])
    z = functools.partial(jnp.pad, mode="constant")
    return d._replace(y=z(d.y, (0, m)), Ms=z(d.Ms, ((0, m), (0, 0))), Jpos=z(d.Jpos, ((0, m), (0, 0))),
                      t=z(d.t, (0, m)), L=L)


def model(d: OrbitData, prior: OrbitPrior, lo, hi):
    """The NumPyro model over (log_period, ecc, phase vector), ``beta`` marginalised, the
    period restricted to the window ``lo <= log_period <= hi`` (one mode; traced, like
    the data: one compilation for every window and target of the same shapes)."""
    log_p = numpyro.sample("log_period", dist.Uniform(lo, hi))
    ecc = numpyro.sample("ecc", dist.Uniform(0.0, prior.e_max))
    v = numpyro.sample("phase_vec", dist.Normal(0.0, 1.0).expand([2]).to_event(1))
    period = jnp.exp(log_p)
    tperi = period * (jnp.arctan2(v[1], v[0]) / (2.0 * jnp.pi) % 1.0)
    numpyro.deterministic("period", period)
    numpyro.deterministic("tperi", tperi)
    logml, _, _ = conditional(d, prior, period, ecc, tperi)
    numpyro.factor("marginal_likelihood", logml)


GRID_ECCS = (0.0, 0.3, 0.6)
GRID_PHASES = 8


def period_grid(d: OrbitData, prior: OrbitPrior, baseline: float, oversample: float = 20.0,
                n_max: int = 6000) -> np.ndarray:
    """Frequencies [1/d] of the period scan: uniform in frequency at ``1 / (oversample
    baseline)`` (a periodogram's resolution is ~1 / baseline; at 10x the detection
    threshold a peak is ~1/30 of that wide in log-likelihood terms), 300 .. ``n_max``."""
    f0, f1 = 1.0 / prior.p_max, 1.0 / prior.p_min
    n = int(np.clip(np.ceil((f1 - f0) * baseline * oversample), 300, n_max))
    return np.linspace(f0, f1, n)


def period_profile(d: OrbitData, prior: OrbitPrior, freq: np.ndarray):
    """The log marginal likelihood on the (frequency x ecc x phase) grid (``GRID_ECCS``,
    ``GRID_PHASES``): ``(freq, ecc * phase)`` array, and the grid's (ecc, phase) points."""
    eccs = np.minimum(np.asarray(GRID_ECCS), prior.e_max * 0.99)
    ph = np.arange(GRID_PHASES) / GRID_PHASES
    ep = np.stack(np.meshgrid(eccs, ph, indexing="ij"), -1).reshape(-1, 2)
    q = np.concatenate([np.repeat(-np.log(freq), len(ep))[:, None], np.tile(ep, (len(freq), 1))], 1)
    n = len(q)
    q = np.concatenate([q, np.repeat(q[-1:], -n % GRID_BUCKET, 0)])  # one shape for nearby grid sizes
    return np.asarray(_grid_logml(d, prior, jnp.asarray(q)))[:n].reshape(len(freq), len(ep)), ep


GRID_BUCKET = 4096
"""The scan's points are padded up to a multiple of this: the grid's size follows each
target's baseline, and every new size compiled the vmapped likelihood again."""


def period_windows(freq: np.ndarray, logml: np.ndarray, max_modes: int = 8, coverage: float = 0.99,
                   min_mass: float = 1e-3) -> tuple[list[tuple[float, float]], float]:
    """The basins of the grid's marginal posterior in log P (a basin: a peak between its
    neighbouring minima) of most mass, as many as hold ``coverage`` of the grid's mass, at
    most ``max_modes``, none below ``min_mass`` of the largest, as windows ``(lo, hi)`` in
    log P, sorted; and the grid's estimate of the posterior mass outside them (reported,
    not sampled)."""
    lp = -np.log(freq)[::-1]  # ascending log P
    # the grid's marginal over (ecc, phase), as mass per cell of a uniform-in-frequency grid: prior dlogP = df / f
    lm = (np.logaddexp.reduce(logml, axis=1) - np.log(freq))[::-1]
    m = np.exp(lm - lm.max())
    interior = (m[1:-1] <= m[:-2]) & (m[1:-1] <= m[2:])
    cuts = np.concatenate([[0], 1 + np.flatnonzero(interior), [len(m) - 1]])  # valley indices
    mid = 0.5 * (lp[1:] + lp[:-1])
    edge = np.concatenate([[lp[0]], mid, [lp[-1]]])  # cell edges: cell i is [edge[i], edge[i + 1]]
    # basin k: the cells cuts[k] .. cuts[k + 1] - 1, its edges from the valley cells' midpoints
    mass = np.array([m[a:b].sum() for a, b in itertools.pairwise(cuts)])
    mass[-1] += m[-1]
    order = np.argsort(mass)[::-1]
    n_keep = min(max_modes, 1 + int(np.searchsorted(np.cumsum(mass[order]) / mass.sum(), coverage)))
    keep = [k for k in sorted(order[:n_keep]) if mass[k] >= min_mass * mass.max()]
    wins = [(float(edge[cuts[k]] if k else edge[0]), float(edge[cuts[k + 1]] if k + 1 < len(cuts) - 1 else edge[-1]))
            for k in keep]
    return wins, float(1.0 - mass[keep].sum() / mass.sum())


def window_start(freq, logml, ep, lo, hi, e_max):
    """The best grid point inside ``lo <= log P <= hi`` as (unconstrained) NUTS init values."""
    lp = -np.log(freq)
    inside = (lp >= lo) & (lp <= hi)
    j = np.argmax(np.where(inside[:, None], logml, -np.inf))
    i, k = np.unravel_index(j, logml.shape)
    x = (np.clip(lp[i], lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo)) - lo) / (hi - lo)
    e = max(ep[k, 0], 1e-3 * e_max) / e_max
    ph = 2 * np.pi * ep[k, 1]
    return {"log_period": np.log(x / (1 - x)), "ecc": np.log(e / (1 - e)),
            "phase_vec": np.array([np.cos(ph), np.sin(ph)])}


def grid_start(d: OrbitData, prior: OrbitPrior, n_period: int = 300, eccs=GRID_ECCS, n_phase: int = GRID_PHASES):
    """The best (log_period, ecc, phase) of a grid of the marginal posterior (all
    parameters' priors are flat on the grid, so the marginal likelihood ranks it)."""
    lp = np.linspace(np.log(prior.p_min), np.log(prior.p_max), n_period)
    ph = np.arange(n_phase) / n_phase
    g = np.stack(np.meshgrid(lp, np.minimum(np.asarray(eccs), prior.e_max * 0.99), ph, indexing="ij"), -1).reshape(-1, 3)
    best = g[int(np.argmax(np.asarray(_grid_logml(d, prior, jnp.asarray(g)))))]
    return {"log_period": best[0], "ecc": best[1],
            "phase_vec": np.array([np.cos(2 * np.pi * best[2]), np.sin(2 * np.pi * best[2])])}


@functools.partial(jax.jit, static_argnames=("prior",))
def _grid_logml(d, prior, q):
    return jax.vmap(lambda x: conditional(d, prior, jnp.exp(x[0]), x[1], jnp.exp(x[0]) * x[2])[0])(q)


PER_DRAW = 32
"""Thiele-Innes draws per NUTS draw (isotropic prior: the importance weights' pool)."""


@functools.partial(jax.jit, static_argnames=("prior", "per_draw"))
def _beta_draws(key, d, prior, period, ecc, tperi, per_draw=1):
    """(draws, per_draw, ns + 4) draws of ``beta`` from its exact conditional per NUTS draw."""
    def one(k, p, e, tp):
        _, mean, Lq = conditional(d, prior, p, e, tp)
        xi = jax.random.normal(k, (per_draw, mean.shape[0]))
        return mean + jax.scipy.linalg.solve_triangular(Lq.T, xi.T, lower=False).T

    keys = jax.random.split(key, period.shape[0])
    return jax.vmap(one)(keys, period, ecc, tperi)


def _log_density(d, prior, w, lo, hi):
    """log of the posterior (unnormalised, the full prior's normalisation) in the bridge
    coordinates ``w = (logit of log P in the window, logit(ecc / e_max), phase angle)``
    (the phase vector's radius integrated out: the likelihood sees only its angle)."""
    s1, s2 = jax.nn.sigmoid(w[0]), jax.nn.sigmoid(w[1])
    log_p, ecc = lo + (hi - lo) * s1, prior.e_max * s2
    period = jnp.exp(log_p)
    tperi = period * (w[2] / (2.0 * jnp.pi) % 1.0)
    logml = conditional(d, prior, period, ecc, tperi)[0]
    return (logml - jnp.log(np.log(prior.p_max / prior.p_min)) + jnp.log((hi - lo) * s1 * (1 - s1))
            + jnp.log(s2 * (1 - s2)) - jnp.log(2.0 * jnp.pi))


_log_density_v = jax.jit(jax.vmap(_log_density, in_axes=(None, None, 0, None, None)), static_argnames=("prior",))


def bridge_log_evidence(d: OrbitData, prior: OrbitPrior, log_period, ecc, phase, lo, hi, *, seed: int = 0,
                        n_prop: int = 2000, n_iter: int = 200) -> float:
    """log of the posterior mass (up to the constant shared by all windows) of the period
    window ``[lo, hi]``: bridge sampling (Meng & Wong 1996; Gronau et al. 2017) between
    the window's NUTS draws and a Gaussian fitted to half of them in the bridge
    coordinates (``_log_density``), with the optimal bridge function, iterated.  Bridge
    rather than Laplace: the window's posterior is often far from Gaussian (ecc at its
    edge, the phase unconstrained for near-circular orbits), and bridge sampling needs
    only overlap, not Gaussianity."""
    x = (np.asarray(log_period) - lo) / (hi - lo)
    e = np.asarray(ecc) / prior.e_max
    eps = 1e-12
    u1, u2 = np.log((x + eps) / (1 - x + eps)), np.log((e + eps) / (1 - e + eps))
    ph = np.asarray(phase)
    mu_ph = np.angle(np.mean(np.exp(1j * ph)))
    ph = mu_ph + (ph - mu_ph + np.pi) % (2 * np.pi) - np.pi
    w = np.stack([u1, u2, ph], 1)
    fit, post = w[0::2], w[1::2]
    mean, cov = fit.mean(0), np.cov(fit.T) + 1e-12 * np.eye(3)
    rng = np.random.default_rng(seed)
    prop = rng.multivariate_normal(mean, cov, n_prop)
    ci = np.linalg.inv(cov)
    logdet = np.linalg.slogdet(2 * np.pi * cov)[1]

    def log_g(v):
        r = v - mean
        return -0.5 * np.einsum("ni,ij,nj->n", r, ci, r) - 0.5 * logdet

    def log_q(v):
        out = np.asarray(_log_density_v(d, prior, jnp.asarray(v), lo, hi))
        return np.where(np.abs(v[:, 2] - mu_ph) <= np.pi, out, -np.inf)  # the angle's circle, once

    l1 = log_q(post) - log_g(post)
    l2 = log_q(prop) - log_g(prop)
    n1, n2 = len(l1), len(l2)
    s1, s2 = n1 / (n1 + n2), n2 / (n1 + n2)
    shift = np.median(l1)
    l1, l2 = l1 - shift, l2 - shift
    log_r = 0.0
    for _ in range(n_iter):
        num = np.logaddexp.reduce(l2 - np.logaddexp(np.log(s1) + l2, np.log(s2) + log_r)) - np.log(n2)
        den = np.logaddexp.reduce(-np.logaddexp(np.log(s1) + l1, np.log(s2) + log_r)) - np.log(n1)
        new = num - den
        if abs(new - log_r) < 1e-10:
            break
        log_r = new
    return float(log_r + shift)


@functools.partial(jax.jit, static_argnames=("num_warmup", "num_samples", "max_tree_depth", "target_accept"))
def _nuts_chain(key, d, prior, lo, hi, init, *, num_warmup, num_samples, max_tree_depth, target_accept):
    """One NUTS chain (warm-up and draws) of the window ``[lo, hi]``: the NUTS kernel's
    ``init`` and ``sample`` in a ``lax.scan`` under one module-level ``jit``, so that the
    data, the prior, the window and the start are arguments and the program is compiled
    once per data shape and sampler setting.  (numpyro's ``MCMC.run`` wraps its loop body
    in a new ``jax.jit`` object on every run, a static argument that never compares equal:
    it traced and loaded its loop again for every chain of every window, ~40 MB of
    compiled code each, which is what grew by ~190 MB per target and ended in an LLVM
    out-of-memory abort.)  Returns the constrained draws (with the deterministic sites),
    ``diverging`` and ``num_steps`` of the ``num_samples`` draws after warm-up."""
    kernel = NUTS(model, target_accept_prob=target_accept, max_tree_depth=max_tree_depth)
    args = (d, prior, lo, hi)
    state = kernel.init(key, num_warmup, init_params=init, model_args=args)

    def step(st, _):
        st = kernel.sample(st, args, {})
        return st, (st.z, st.diverging, st.num_steps)

    _, (z, div, n_steps) = jax.lax.scan(step, state, None, length=num_warmup + num_samples)
    z = jax.tree.map(lambda x: x[num_warmup:], z)
    return jax.vmap(kernel.postprocess_fn(args, {}))(z), div[num_warmup:], n_steps[num_warmup:]


ROW_BUCKET = 64
"""Targets' row counts are padded up to a multiple of this (:func:`pad`): one compiled sampler."""


def sample(d: OrbitData, prior: OrbitPrior, *, seed: int = 0, num_warmup: int = 250, num_samples: int = 250,
           num_chains: int = 2, progress: bool = False, max_tree_depth: int = 7, max_modes: int = 8,
           coverage: float = 0.99) -> dict:
    """Draws of the orbit posterior, period aliases included (multi-mode).

    A scan of the marginal likelihood over (frequency, ecc, phase) (:func:`period_grid`)
    finds the basins of the period posterior; those of most mass, up to ``coverage`` of
    it and at most ``max_modes``, are the windows (:func:`period_windows`).  NUTS samples each window's restricted posterior
    (``num_chains`` chains, started at the window's best grid point; one compilation for
    all windows and targets of the same shapes), the windows' posterior masses come from
    bridge sampling (:func:`bridge_log_evidence`), and the windows' draws are mixed in
    proportion to them (``num_chains * num_samples`` draws in all).  The posterior outside
    the windows (the lesser aliases) is left out; the grid's estimate of its mass is
    ``mass_outside``.

    Returns a dict of flat arrays ``period, ecc, inc, omega, node, tperi, a``
    (``physics.orbit.ELEMENT_UNITS``), ``A, B, F, G``, ``s`` (draws, ns) (the target's
    reference-epoch position and proper motion) and ``mode`` (each draw's window), plus
    ``modes`` (per window: ``lo, hi`` [log d], ``weight``, ``log_evidence``, ``r_hat``,
    ``draws``: that window's own draws, a dict as above; ``ess``: the isotropic prior's
    importance weights' effective sample size), ``mass_outside``, ``divergences``, ``r_hat`` (max
    over windows of weight > 1 %, of log_period and ecc), ``ess`` (min over those windows), ``mean_steps``."""
    n_rows = int(d.y.shape[0])
    real_t = np.asarray(d.t)
    d = pad(d, -(-n_rows // ROW_BUCKET) * ROW_BUCKET)
    freq = period_grid(d, prior, float(real_t.max() - real_t.min()))
    logml, ep = period_profile(d, prior, freq)
    windows, outside = period_windows(freq, logml, max_modes=max_modes, coverage=coverage)
    key = jax.random.PRNGKey(seed)
    modes, n_div, steps = [], 0, []
    from numpyro.diagnostics import split_gelman_rubin

    if progress:
        logger.info("orbit posterior: %d period windows, grid mass outside them %.3g", len(windows), outside)
    for j, (lo, hi) in enumerate(windows):
        key, k_run, k_beta = jax.random.split(key, 3)
        start = window_start(freq, logml, ep, lo, hi, prior.e_max)
        chains = []
        for c, k_chain in enumerate(jax.random.split(k_run, num_chains)):
            init = dict(start)
            init["phase_vec"] = init["phase_vec"] * (1 + 0.01 * c)  # a small spread, so that r_hat means something
            chains.append(_nuts_chain(k_chain, d, prior, jnp.asarray(lo), jnp.asarray(hi), init, num_warmup=num_warmup,
                                      num_samples=num_samples, max_tree_depth=max_tree_depth, target_accept=0.9))
        grouped = {k: np.stack([np.asarray(ch[0][k]) for ch in chains]) for k in chains[0][0]}
        s = {k: v.reshape(-1, *v.shape[2:]) for k, v in grouped.items()}
        r_hat = max(float(np.max(np.asarray(split_gelman_rubin(grouped[k]))))
                    for k in ("log_period", "ecc"))  # split r_hat: also for one chain
        n_div += int(sum(np.sum(np.asarray(ch[1])) for ch in chains))
        steps.append(float(np.mean([np.mean(np.asarray(ch[2])) for ch in chains])))
        phase = np.arctan2(np.asarray(s["phase_vec"][:, 1]), np.asarray(s["phase_vec"][:, 0]))
        log_z = bridge_log_evidence(d, prior, s["log_period"], s["ecc"], phase, lo, hi, seed=seed + j)
        draws, log_mean_w, ess = _weighted(_elements(d, prior, k_beta, s, n_rows), prior,
                                           np.random.default_rng([seed, j]), len(s["period"]))
        modes.append({"lo": lo, "hi": hi, "log_evidence": log_z + log_mean_w, "r_hat": r_hat, "ess": ess,
                      "draws": draws})
    log_z = np.array([m["log_evidence"] for m in modes])
    if not np.any(np.isfinite(log_z)):
        raise errors.DiffastroError(f"orbit posterior: no draw has a semi-major axis inside the prior's range "
                                    f"{a_range(prior)[0] / C.UAS2RAD:.0f} .. "
                                    f"{a_range(prior)[1] / C.UAS2RAD:.0f} uas (a_min, a_max)")
    weight = np.exp(log_z - np.logaddexp.reduce(log_z))
    n_total = num_chains * num_samples
    counts = _counts(weight, n_total)
    rng = np.random.default_rng(seed)
    picks = []
    for j, (m, w, c) in enumerate(zip(modes, weight, counts)):
        m["weight"] = float(w)
        picks.append((j, rng.choice(len(m["draws"]["period"]), size=c, replace=False)))
    out = {k: np.concatenate([modes[j]["draws"][k][idx] for j, idx in picks])
           for k in modes[0]["draws"]}
    out["mode"] = np.concatenate([np.full(len(idx), j) for j, idx in picks])
    out["modes"] = modes
    out["mass_outside"] = outside
    out["divergences"] = n_div
    out["r_hat"] = max([m["r_hat"] for m in modes if m["weight"] > 0.01] or [float("nan")])
    out["mean_steps"] = float(np.mean(steps))
    out["ess"] = min([m["ess"] for m in modes if m["weight"] > 0.01] or [float("nan")])
    if prior.isotropic and out["ess"] < 0.1 * n_total:
        logger.warning("orbit posterior: the isotropic prior's importance weights leave an effective sample "
                       "size of %.0f of %d draws in a window (a posterior reaching a = 0 or a_max?)",
                       out["ess"], n_total)
    return out


def _weighted(draws: dict, prior: OrbitPrior, rng, n: int) -> tuple[dict, float, float]:
    """A window's draws under the stated prior: ``n`` draws resampled in proportion to
    :func:`log_weight` (isotropic), the log of the mean weight (the factor on the
    window's evidence) and the weights' effective sample size; unchanged for the Gaussian prior."""
    m = len(draws["period"])
    if not prior.isotropic:
        return draws, 0.0, float(m)
    lw = log_weight(draws["A"], draws["B"], draws["F"], draws["G"], prior)
    top = np.max(lw)
    if not np.isfinite(top):
        return draws, -np.inf, 0.0
    w = np.exp(lw - top)
    idx = rng.choice(m, size=n, replace=True, p=w / w.sum())
    return ({k: v[idx] for k, v in draws.items()}, float(top + np.log(np.mean(w))),
            float(w.sum() ** 2 / np.sum(w**2)))


def _counts(weight, n):
    """Integer draw counts per window summing to ``n``, proportional to ``weight`` (largest remainders)."""
    raw = np.asarray(weight) * n
    c = np.floor(raw).astype(int)
    c[np.argsort(raw - c)[::-1][: n - c.sum()]] += 1
    return c


def _elements(d, prior, key, s, n_rows):
    """Each NUTS draw's linear parameters (exact conditional; ``PER_DRAW`` of them per
    NUTS draw for the isotropic prior's weights) and orbital elements."""
    k = 1 if not prior.isotropic else PER_DRAW
    beta = np.asarray(_beta_draws(key, d, prior, s["period"], s["ecc"], s["tperi"], per_draw=k))
    beta = beta.reshape(-1, beta.shape[-1])
    rep = {q: np.repeat(np.asarray(s[q]), k) for q in ("period", "ecc", "tperi")}
    ns = d.Ms.shape[1]
    A, B, F, G = (beta[:, ns + i] for i in range(4))
    a, inc, omega, node = O.elements_from_thiele_innes(A, B, F, G)
    named = {"period": rep["period"], "ecc": rep["ecc"], "inc": inc, "omega": omega, "node": node,
             "tperi": rep["tperi"], "a": a, "A": A, "B": B, "F": F, "G": G}
    out = {k: np.asarray(v) for k, v in named.items()}
    out["s"] = np.asarray(d.s_hat[None] + beta[:, :ns])
    return out
