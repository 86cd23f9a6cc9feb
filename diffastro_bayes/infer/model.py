"""The NumPyro model of the overlapping-frame plate solution (paper Eq. 6).

:func:`plate_model` is the generative model whose log density the Gauss-Newton solver
(:mod:`solver`) maximises: the same plate model (:func:`plate.predict`, never
re-implemented here), the same priors (:func:`solver.prior_vectors`: family, location
and scale per parameter from the card's ``[priors]``), the same likelihood (Normal, or
Student-t with ``model.student_t_df`` when ``model.likelihood = "student_t"``, with the
per-observation sigmas).  ``tests/test_model.py`` checks that its potential energy
differs from :func:`solver.objective` by a constant and is stationary at the MAP.

Latent sites carry the fit's variable names: ``eta0``, ``zeta0``, ``pm_eta``,
``pm_zeta``, ``parallax`` (on the ``source`` plate), ``cal_al``, ``cal_ac``
(fov, ccd_row, ccd_col, degree).  The plate constants of frames 1.. are the latent
``plate_free`` (and ``plate_quad_free``); frame 0's plate is the identity, and the full
(frame, 6) arrays are the deterministic sites ``plate`` (``plate_quad``), as in the fit
files.  Observed sites: ``eta``, ``zeta`` on the ``obs`` plate.  The gauge constraints
are not part of the model: the samplers in :mod:`nuts` impose them by reparameterising
onto the constraint surface.  The model never reads the simulator's truth.

The helpers :func:`pointwise_log_likelihood` and :func:`log_prior_blocks` give the
``log_likelihood`` and ``log_prior`` groups of the fit files (MAP and NUTS).
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import xarray as xr
from numpyro.distributions import constraints
from numpyro.infer.util import log_density

from diffastro_bayes import cards, solver
from diffastro_bayes.io import programs
from diffastro_bayes.io.trees import LOG_DENSITY_UNITS
from diffastro_bayes.memory import LOGLIK_BYTES, auto_thin, loglik_bytes  # noqa: F401  (sizes live with the memory guard)
from diffastro_bayes.plate import (
    Layout,
    PlateData,
    join_global,
    predict,
    split_global,
    unpack,
)


class ElementPrior(dist.Distribution):
    """Independent priors per element with the semantics of :func:`solver.prior_vectors`.

    Parameters
    ----------
    kind : array of int
        Family code per element (``solver.FLAT``, ``NORMAL``, ``STUDENT_T``, ``LAPLACE``).
    loc, scale, df : array
        Location, scale and Student-t degrees of freedom per element (internal units).

    Notes
    -----
    ``flat`` elements contribute 0 to the log density (an improper uniform prior, as in
    the solver); they have no draws, so :meth:`sample` refuses when any element is flat.
    """

    arg_constraints = {}
    support = constraints.real
    pytree_data_fields = ("kind", "loc", "scale", "df")
    pytree_aux_fields = ("families",)

    def __init__(self, kind, loc, scale, df, *, validate_args=None):
        self.kind, self.loc, self.scale, self.df = (jnp.asarray(a) for a in (kind, loc, scale, df))
        try:  # the families present (static): only their terms enter the graph
            self.families = tuple(int(k) for k in np.unique(np.asarray(kind)))
        except jax.errors.TracerArrayConversionError:  # pragma: no cover - traced kinds
            self.families = (solver.FLAT, solver.NORMAL, solver.STUDENT_T, solver.LAPLACE)
        super().__init__(batch_shape=jnp.shape(self.loc), validate_args=validate_args)

    def log_prob(self, value):
        z = (value - self.loc) / self.scale
        terms = {solver.NORMAL: lambda: -0.5 * z * z - jnp.log(self.scale) - 0.5 * jnp.log(2 * jnp.pi),
                 solver.STUDENT_T: lambda: dist.StudentT(self.df, self.loc, self.scale).log_prob(value),
                 solver.LAPLACE: lambda: -jnp.abs(z) - jnp.log(2 * self.scale)}
        present = [f for f in self.families if f != solver.FLAT]
        if not present:
            return jnp.zeros(jnp.broadcast_shapes(jnp.shape(value), self.batch_shape))
        if self.families == (present[0],):
            return terms[present[0]]()
        return jnp.select([self.kind == f for f in present], [terms[f]() for f in present], 0.0)

    def sample(self, key, sample_shape=()):
        if solver.FLAT in self.families:
            raise NotImplementedError("a flat (improper) prior has no draws")
        shape = sample_shape + self.batch_shape
        keys = dict(zip(self.families, jax.random.split(key, len(self.families))))
        draw = {solver.NORMAL: lambda k: jax.random.normal(k, shape),
                solver.STUDENT_T: lambda k: jax.random.t(k, self.df, shape),
                solver.LAPLACE: lambda k: jax.random.laplace(k, shape)}
        if len(self.families) == 1:
            e = draw[self.families[0]](keys[self.families[0]])
        else:
            e = jnp.select([self.kind == f for f in self.families], [draw[f](keys[f]) for f in self.families])
        return self.loc + self.scale * e




def _obs_dist(pred, sigma, t_df):
    return dist.Normal(pred, sigma) if t_df is None else dist.StudentT(t_df, pred, sigma)


def _block_priors(lay: Layout, prior: solver.PriorVec) -> dict:
    """ElementPrior of every latent block (plate blocks: frames 1.. only)."""
    out = {}
    for j, name in enumerate(lay.star_names()):
        out[name] = ElementPrior(prior.kind_s[:, j], prior.loc_s[:, j], prior.scale_s[:, j], prior.df_s[:, j])
    pieces = [split_global(lay, a) for a in (prior.kind_g, prior.loc_g, prior.scale_g, prior.df_g)]
    for name in pieces[0]:
        out[name] = ElementPrior(*(p[name] for p in pieces))
    return out


def site_name(block: str) -> str:
    """NumPyro site of a latent block (``plate`` -> ``plate_free``)."""
    return block + "_free" if block in ("plate", "plate_quad") else block


def site_values(lay: Layout, theta_s, theta_g) -> dict:
    """Latent site values of :func:`plate_model` from the solver's (theta_s, theta_g)."""
    p = {name: theta_s[..., j] for j, name in enumerate(lay.star_names())}
    p.update({site_name(k): v for k, v in split_global(lay, theta_g).items()})
    return p


def walk_log_prior(lay: Layout, cal_al, cal_ac, prec):
    """Log density of the calibration random walk between time segments (normalised;
    ``priors.cal_walk``, ``prec = 1 / scale^2``, :func:`solver.walk_terms`): 0 with one segment."""
    if lay.n_seg == 1 or not lay.calibration:
        return jnp.zeros(())
    c = jnp.concatenate([jnp.reshape(cal_al, (-1,)), jnp.reshape(cal_ac, (-1,))])
    n = 2 * (lay.n_seg - 1) * lay.n_ccd * 3
    return -solver.walk_terms(lay, c, prec)[1] + n * 0.5 * (jnp.log(prec) - jnp.log(2 * jnp.pi))


def _model(data: PlateData, lay: Layout, prior: solver.PriorVec, t_df, obs: bool):
    priors = _block_priors(lay, prior)
    with numpyro.plate("source", lay.n_src):
        stars = [numpyro.sample(n, priors[n]) for n in lay.star_names()]
    parts = {}
    for name in ("plate", "plate_quad", "cal_al", "cal_ac"):
        if name in priors:
            d = priors[name]
            parts[name] = numpyro.sample(site_name(name), d.to_event(len(d.batch_shape)))
    if lay.n_seg > 1 and lay.calibration:  # segments 1.. hang on the random walk from segment 0
        numpyro.factor("cal_walk", walk_log_prior(lay, parts["cal_al"], parts["cal_ac"], prior.walk_prec))
    p = unpack(lay, jnp.stack(stars, axis=1), join_global(lay, parts))
    numpyro.deterministic("plate", p["plate"])
    if lay.quadratic:
        numpyro.deterministic("plate_quad", p["plate_quad"])
    pe, pz = predict(p, data, lay.plate_coordinates)
    with numpyro.plate("obs", data.eta.shape[0]):
        # masked (not measured) entries contribute nothing (plate.PlateData.observed)
        numpyro.sample("eta", _obs_dist(pe, data.sigma_eta, t_df).mask(data.observed[:, 0]),
                       obs=data.eta if obs else None)
        numpyro.sample("zeta", _obs_dist(pz, data.sigma_zeta, t_df).mask(data.observed[:, 1]),
                       obs=data.zeta if obs else None)


def plate_model(data: PlateData, lay: Layout, card: dict, obs: bool = True):
    """NumPyro model of the plate solution.

    Parameters
    ----------
    data : PlateData
        Observations and constants (:func:`plate.data_from`).
    lay : Layout
        Static sizes and switches (:func:`plate.layout_from`).
    card : dict
        Model card: ``[priors]`` (via :func:`solver.prior_vectors`) and ``[model]``
        (likelihood family).
    obs : bool
        Condition on the observed ``eta``, ``zeta`` (False: prior predictive).
    """
    _model(data, lay, solver.prior_vectors(card, lay), cards.likelihood_df(card), obs)


def log_joint(theta_s, theta_g, data: PlateData, lay: Layout, card: dict):
    """Log density of :func:`plate_model` (normalised likelihood and priors, flat = 0)
    at the solver's parameter vectors."""
    lp, _ = log_density(plate_model, (data, lay, card), {}, site_values(lay, theta_s, theta_g))
    return lp


# --- pointwise groups for the fit files --------------------------------------------------------


def pointwise_log_likelihood(p: dict, data: PlateData, t_df=None, coords: str = "gnomonic"):
    """Log likelihood of every observation: (eta, zeta), each (obs,); exactly 0 where the
    direction was not measured (``data.observed``).

    ``p`` holds named parameters as from :func:`plate.unpack` (full ``plate``)."""
    pe, pz = predict(p, data, coords)
    return (jnp.where(data.observed[:, 0], _obs_dist(pe, data.sigma_eta, t_df).log_prob(data.eta), 0.0),
            jnp.where(data.observed[:, 1], _obs_dist(pz, data.sigma_zeta, t_df).log_prob(data.zeta), 0.0))


def log_prior_blocks(p: dict, lay: Layout, prior: solver.PriorVec) -> dict:
    """Log prior of every latent block (a scalar each), in the fit's names.

    ``p`` holds named parameters as from :func:`plate.unpack`; the plate blocks count
    frames 1.. (frame 0 is fixed)."""
    priors = _block_priors(lay, prior)
    out = {}
    for name, d in priors.items():
        v = p[name][1:] if name in ("plate", "plate_quad") else p[name]
        out[name] = jnp.sum(d.log_prob(v))
    if lay.n_seg > 1 and lay.calibration:
        out["cal_walk"] = walk_log_prior(lay, p["cal_al"], p["cal_ac"], prior.walk_prec)
    return out


@programs.jit(static_argnames=("lay",))
def _log_prior_draws(p, lay, prior):
    return jax.vmap(lambda q: log_prior_blocks(q, lay, prior))(p)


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
    lp = _log_prior_draws(flat, lay, prior)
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
