"""Log densities of the plate model without NumPyro: the fit files' ``log_likelihood`` and
``log_prior`` groups (:func:`log_groups`), for MAP fits (which import no sampler) and NUTS.

The formulas are NumPyro's (``Normal.log_prob``, ``StudentT.log_prob``) and
:class:`diffastro_bayes.infer.model.ElementPrior`'s, written out with the same operations
in the same order, so the groups are what the NumPyro model gives (``tests/test_model.py``
compares them with ``numpyro.infer.util.log_density``); :mod:`model` re-exports them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from jax.scipy.special import gammaln

from diffastro_bayes import solver
from diffastro_bayes.io import programs
from diffastro_bayes.io.trees import LOG_DENSITY_UNITS
from diffastro_bayes.plate import Layout, PlateData, predict, split_global

ALL_FAMILIES = (solver.FLAT, solver.NORMAL, solver.STUDENT_T, solver.LAPLACE)


def normal_log_prob(loc, scale, value):
    """``numpyro.distributions.Normal(loc, scale).log_prob(value)``."""
    normalize_term = jnp.log(jnp.sqrt(2 * jnp.pi) * scale)
    value_scaled = (value - loc) / scale
    return -0.5 * value_scaled**2 - normalize_term


def student_t_log_prob(df, loc, scale, value):
    """``numpyro.distributions.StudentT(df, loc, scale).log_prob(value)``."""
    y = (value - loc) / scale
    z = jnp.log(scale) + 0.5 * jnp.log(df) + 0.5 * jnp.log(jnp.pi) + gammaln(0.5 * df) - gammaln(0.5 * (df + 1.0))
    return -0.5 * (df + 1.0) * jnp.log1p(y**2.0 / df) - z


def obs_log_prob(pred, sigma, t_df, value):
    """Log likelihood of measurements ``value``: Normal, or Student-t with ``t_df``."""
    pred, sigma = jnp.broadcast_arrays(pred, sigma)  # as NumPyro's promote_shapes
    return normal_log_prob(pred, sigma, value) if t_df is None else student_t_log_prob(t_df, pred, sigma, value)


def families(kind) -> tuple:
    """The prior families present in ``kind`` (static; all of them when ``kind`` is traced)."""
    try:
        return tuple(int(k) for k in np.unique(np.asarray(kind)))
    except jax.errors.TracerArrayConversionError:
        return ALL_FAMILIES


def element_log_prob(kind, loc, scale, df, present_families, value):
    """Log density per element of independent priors (``solver.prior_vectors``
    semantics: family code ``kind``; flat elements 0); only the families in
    ``present_families`` enter the graph."""
    z = (value - loc) / scale
    terms = {solver.NORMAL: lambda: -0.5 * z * z - jnp.log(scale) - 0.5 * jnp.log(2 * jnp.pi),
             solver.STUDENT_T: lambda: student_t_log_prob(df, loc, scale, value),
             solver.LAPLACE: lambda: -jnp.abs(z) - jnp.log(2 * scale)}
    present = [f for f in present_families if f != solver.FLAT]
    if not present:
        return jnp.zeros(jnp.broadcast_shapes(jnp.shape(value), jnp.shape(loc)))
    if tuple(present_families) == (present[0],):
        return terms[present[0]]()
    return jnp.select([kind == f for f in present], [terms[f]() for f in present], 0.0)


def block_prior_arrays(lay: Layout, prior: solver.PriorVec) -> dict:
    """(kind, loc, scale, df) of every latent block's prior (plate blocks: frames 1..)."""
    out = {}
    for j, name in enumerate(lay.star_names()):
        out[name] = tuple(jnp.asarray(a[:, j]) for a in (prior.kind_s, prior.loc_s, prior.scale_s, prior.df_s))
    pieces = [split_global(lay, a) for a in (prior.kind_g, prior.loc_g, prior.scale_g, prior.df_g)]
    for name in pieces[0]:
        out[name] = tuple(jnp.asarray(p[name]) for p in pieces)
    return out


def walk_log_prior(lay: Layout, cal_al, cal_ac, prec):
    """Log density of the calibration random walk between time segments (normalised;
    ``priors.cal_walk``, ``prec = 1 / scale^2``, :func:`solver.walk_terms`): 0 with one segment."""
    if lay.n_seg == 1 or not lay.calibration:
        return jnp.zeros(())
    c = jnp.concatenate([jnp.reshape(cal_al, (-1,)), jnp.reshape(cal_ac, (-1,))])
    n = 2 * (lay.n_seg - 1) * lay.n_ccd * 3
    return -solver.walk_terms(lay, c, prec)[1] + n * 0.5 * (jnp.log(prec) - jnp.log(2 * jnp.pi))


# --- pointwise groups for the fit files --------------------------------------------------------


def pointwise_log_likelihood(p: dict, data: PlateData, t_df=None, coords: str = "gnomonic"):
    """Log likelihood of every observation: (eta, zeta), each (obs,); exactly 0 where the
    direction was not measured (``data.observed``).

    ``p`` holds named parameters as from :func:`plate.unpack` (full ``plate``)."""
    pe, pz = predict(p, data, coords)
    return (jnp.where(data.observed[:, 0], obs_log_prob(pe, data.sigma_eta, t_df, data.eta), 0.0),
            jnp.where(data.observed[:, 1], obs_log_prob(pz, data.sigma_zeta, t_df, data.zeta), 0.0))


def log_prior_blocks(p: dict, lay: Layout, prior: solver.PriorVec, block_families=None) -> dict:
    """Log prior of every latent block (a scalar each), in the fit's names.

    ``p`` holds named parameters as from :func:`plate.unpack`; the plate blocks count
    frames 1.. (frame 0 is fixed).  ``block_families``: ((block, families), ...) as from
    :func:`prior_families`, for a traced ``prior`` (default: from ``prior``'s kinds; all
    families where they are traced).  Either way each element gets its own family's term."""
    fams = dict(block_families or ())
    out = {}
    for name, (kind, loc, scale, df) in block_prior_arrays(lay, prior).items():
        v = p[name][1:] if name in ("plate", "plate_quad") else p[name]
        out[name] = jnp.sum(element_log_prob(kind, loc, scale, df, fams.get(name) or families(kind), v))
    if lay.n_seg > 1 and lay.calibration:
        out["cal_walk"] = walk_log_prior(lay, p["cal_al"], p["cal_ac"], prior.walk_prec)
    return out


def prior_families(lay: Layout, prior: solver.PriorVec) -> tuple:
    """((block, families present), ...) of a concrete ``prior``: a static argument, so
    that a jitted log prior holds only those families' terms (with all four, the 200-draw
    program of a MAP fit took ~5x longer to compile; the values are the same)."""
    return tuple((name, families(kind)) for name, (kind, *_) in block_prior_arrays(lay, prior).items())


@programs.jit(static_argnames=("lay", "block_families"))
def _log_prior_draws(p, lay, prior, block_families=None):
    return jax.vmap(lambda q: log_prior_blocks(q, lay, prior, block_families))(p)


@programs.jit(static_argnames=("t_df", "coords"))
def _log_lik_draws(p, data, t_df, coords="gnomonic"):
    return jax.lax.map(lambda q: jnp.stack(pointwise_log_likelihood(q, data, t_df, coords)), p, batch_size=25)


def log_groups(draws: dict, lay: Layout, prior: solver.PriorVec, data: PlateData, t_df, obs,
               chain=None, draw=None):
    """The ``log_likelihood`` and ``log_prior`` groups of a fit file, for every draw given.

    Parameters
    ----------
    draws : dict
        Named parameter draws as from :func:`plate.unpack`, leading dims (chain, draw):
        the draws the file's ``posterior`` holds (after any thinning), so that the three
        groups lie on the same chains and draws.
    lay, prior, data, t_df
        The problem (``t_df``: Student-t likelihood df or None).
    obs : array
        The ``obs`` coordinate.
    chain, draw : array, optional
        The posterior's ``chain`` and ``draw`` coordinates (default ``0..C-1``, ``0..D-1``);
        both groups get exactly these.

    Returns
    -------
    log_likelihood : Dataset
        ``eta``, ``zeta`` on (chain, draw, obs).
    log_prior : Dataset
        One variable per latent block on (chain, draw).
    """
    C, D = next(iter(draws.values())).shape[:2]
    cd = {"chain": np.arange(C) if chain is None else np.asarray(chain),
          "draw": np.arange(D) if draw is None else np.asarray(draw)}
    if cd["chain"].shape != (C,) or cd["draw"].shape != (D,):
        raise ValueError(f"chain/draw coordinates {cd['chain'].shape}, {cd['draw'].shape} do not match draws ({C}, {D})")
    flat = {k: jnp.asarray(v).reshape((C * D,) + v.shape[2:]) for k, v in draws.items()}
    lp = _log_prior_draws(flat, lay, prior, block_families=prior_families(lay, prior))
    units = {"units": LOG_DENSITY_UNITS}  # nats of densities in internal units
    log_prior = xr.Dataset({k: (("chain", "draw"), np.asarray(v).reshape(C, D), units) for k, v in lp.items()},
                           coords=cd,
                           attrs={"note": "log prior density of each latent block (plate blocks: frames 1..)"})
    ll = np.asarray(_log_lik_draws(flat, data, t_df, lay.plate_coordinates)).reshape(C, D, 2, -1)
    log_lik = pointwise_dataset(ll, np.asarray(data.observed), np.asarray(obs), cd, units)
    return log_lik, log_prior


LOG_LIK_DIMS = {"eta": "obs_al", "zeta": "obs_ac"}
"""Dimension of a ``log_likelihood`` variable when some observations did not measure its
direction (:func:`pointwise_dataset`)."""


def pointwise_dataset(ll, observed, obs, cd, units=None) -> xr.Dataset:
    """The ``log_likelihood`` group from pointwise values ``ll`` (chain, draw, 2, obs).

    A direction that every observation measured lies on ``obs``.  Where some did not (1-D
    windows: AL only), its variable lies on :data:`LOG_LIK_DIMS` (``obs_ac`` for ``zeta``),
    the observations that measured it, with their ``obs`` labels as coordinate: a
    measurement that does not exist has no log likelihood entry at all.  A constant 0 (or a
    NaN) column there would stop ``arviz.loo`` (PSIS cannot fit a Pareto tail to a constant:
    "All tail values are the same"; NaN makes elpd NaN), and the ``psense`` power scaling
    sums the likelihood over the observations that exist either way."""
    data_vars, coords = {}, {**cd, "obs": obs}
    for j, name in enumerate(("eta", "zeta")):
        m = np.asarray(observed[:, j], bool)
        if m.all():
            data_vars[name] = (("chain", "draw", "obs"), ll[:, :, j], units or {})
        else:
            dim = LOG_LIK_DIMS[name]
            data_vars[name] = (("chain", "draw", dim), ll[:, :, j][:, :, m], units or {})
            coords[dim] = obs[m]
    return xr.Dataset(data_vars, coords=coords,
                      attrs={"note": "pointwise log likelihood of every posterior draw (same chain, draw as posterior); "
                                     "a direction some observations did not measure lies on obs_al / obs_ac, the "
                                     "observations that measured it"})
