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
``log_likelihood`` and ``log_prior`` groups of the fit files (MAP and NUTS); they live in
:mod:`diffastro_bayes.infer.log_density` (no NumPyro: a MAP fit does not import it) and
are re-exported here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.distributions import constraints
from numpyro.infer.util import log_density

from diffastro_bayes import cards, solver
from diffastro_bayes.infer.log_density import (  # noqa: F401  (the fit files' log groups, without NumPyro)
    LOG_LIK_DIMS,
    element_log_prob,
    log_groups,
    log_prior_blocks,
    pointwise_dataset,
    pointwise_log_likelihood,
    walk_log_prior,
)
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
        return element_log_prob(self.kind, self.loc, self.scale, self.df, self.families, value)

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


def _model(data: PlateData, lay: Layout, prior: solver.PriorVec, t_df, obs: bool):
    priors = _block_priors(lay, prior)
    with numpyro.plate("source", lay.n_src):
        stars = [numpyro.sample(n, priors[n]) for n in lay.star_names()]
    parts = {}
    for name in ("plate", "plate_quad", "cal_al", "cal_ac", "cal_sm"):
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
