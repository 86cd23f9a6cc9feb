"""Target stars measured against the reference frame (issue 14, items 1-2).

A differential frame exists to measure something else: the plate solution "is then used
to obtain the corresponding coordinates of the target star on the frame" (Abbas et al.
2017, Sec. 4).  Targets are marked ``constant_data/is_target`` by the simulator (card
section ``[targets]``).  Each target's reference-epoch position and proper motion
``s = (eta0, zeta0, pm_eta, pm_zeta[, parallax])`` in the reference frame is
reconstructed given the frame's global parameters ``g`` (plate constants of frames
1.. and the calibration), in one of two modes (``targets.mode``):

* ``held_out`` (default, as in the paper): the frame is solved from the reference stars
  alone; the target's data do not inform it.  Given ``g`` the target's parameters are
  the weighted least-squares (MAP, with the card's star priors) fit of its own
  observations, ``s(g)``, with the conditional covariance ``D^-1`` (``D = Js^T W Js``
  plus the prior curvature: the target's own noise).  To linear order
  ``s(g) = s(g_MAP) + A (g - g_MAP)`` with ``A = -D^-1 Js^T W Jg``, so the Laplace
  covariance is exactly ``D^-1 + A Sigma_g A^T`` (target noise and frame noise are
  independent): ``cov = cov_own + cov_frame``.  For posterior draws of the frame (the
  Laplace draws of a MAP fit, or NUTS draws) the target is solved for every draw
  (:func:`draws`: jitted, vmapped Gauss-Newton) and a draw of its own noise
  ``N(0, D^-1)`` added: that samples exactly the held-out ("cut") posterior
  ``p(s | d_target, g) p(g | d_ref)``, without a Gaussian assumption for the frame and
  without re-running the sampler; a joint NUTS run would instead let the target's
  residuals pull on the frame, which is what held-out means to avoid.
* ``joint``: the targets are also reference stars; the fit's own posterior of their
  parameters is the answer (Laplace: the star blocks of the constrained inverse,
  ``D^-1 + D^-1 B Sigma_g B^T D^-1`` without gauge constraints on the stars; NUTS: the
  sampled rows).  ``cov_own`` is still ``D^-1`` at the estimate; ``cov - cov_own`` is what
  the frame adds to the positions, but not a clean split for the proper motions: the
  gauge fixes the mean proper motion of *all* stars, targets included, so a joint
  target's proper-motion sd can come out below its own-noise ``D^-1`` part.

Truth, where the simulation has it, is expressed in the fit's gauge: the frame's truth
in the gauge (``fit.truth_in_gauge``, as in the fit's ``truth`` group) and the target
refitted with the frame held there to the plate model's noise-free prediction of its
observations (flat priors): the point of the fit's gauge that predicts what the truth
predicts.

Everything here is a pure function of arrays and DataTrees; ``diffastro solve``
(``cli.pipeline.solve_tree``) solves :func:`frame_input` once and adds :func:`group`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import xarray as xr

from diffastro_bayes import errors, solver
from diffastro_bayes.physics import constants as C
from diffastro_bayes.plate import (
    Layout,
    PlateData,
    data_from,
    layout_from,
    predict,
    unpack,
)

PARAM_UNITS = {"eta0": "rad", "zeta0": "rad", "pm_eta": "rad/d", "pm_zeta": "rad/d", "parallax": "rad"}
N_ITER = 6
"""Gauss-Newton iterations of a target's fit from its data-only start (the plate model is
nearly linear: each iteration leaves ~1e-6 of the error)."""
N_ITER_DRAW = 2
"""Iterations per frame draw, started at the target's estimate (draws move g by ~1 sd)."""
CHUNK = 50
"""Frame draws per vmapped batch (memory: draws x target observations x local parameters)."""


class TargetProblem(NamedTuple):
    """The targets' observations in the plate model's layout (``source`` = target index)."""

    lay: Layout
    data: PlateData
    idx: solver.Index
    prior: solver.PriorVec
    flat: solver.PriorVec  # flat star priors (parallax keeps its prior), for the truth projection
    t_df: float | None
    source_id: np.ndarray
    gmag: np.ndarray
    n_obs: np.ndarray


# --- selecting targets ------------------------------------------------------------------------


def target_mask(tree: xr.DataTree) -> np.ndarray:
    """``constant_data/is_target`` as booleans on ``source`` (all False where absent)."""
    cd = tree["constant_data"]
    if "is_target" not in cd:
        return np.zeros(cd.sizes["source"], bool)
    return np.asarray(cd["is_target"].values).astype(bool)


def has_targets(tree: xr.DataTree) -> bool:
    return bool(target_mask(tree).any())


def subset(tree: xr.DataTree, keep: np.ndarray) -> xr.DataTree:
    """The tree restricted to the sources ``keep`` (booleans on ``source``) and their
    observations, in every group; ``source_idx`` renumbered, ``source`` and ``obs``
    coordinates 0.. again."""
    keep = np.asarray(keep, bool)
    src = np.asarray(tree["constant_data"]["source_idx"].values)
    obs_keep = np.flatnonzero(keep[src])
    new_index = np.cumsum(keep) - 1
    groups = {}
    for node in tree.subtree:
        ds = node.to_dataset(inherit=False)
        if "source" in ds.dims:
            ds = ds.isel(source=np.flatnonzero(keep)).assign_coords(source=np.arange(int(keep.sum())))
        if "obs" in ds.dims:
            ds = ds.isel(obs=obs_keep).assign_coords(obs=np.arange(len(obs_keep)))
        if "source_idx" in ds:
            ds["source_idx"] = ds["source_idx"].copy(data=new_index[np.asarray(ds["source_idx"].values)])
        groups[node.path] = ds
    return xr.DataTree.from_dict(groups)


def frame_input(sim: xr.DataTree, mode: str) -> xr.DataTree:
    """What the frame is solved from: the reference stars alone when ``mode`` is
    ``held_out`` and the file has targets, otherwise every star (``sim`` itself)."""
    is_t = target_mask(sim)
    return subset(sim, ~is_t) if mode == "held_out" and is_t.any() else sim


def problem(tgt_tree: xr.DataTree, card: dict) -> TargetProblem:
    """The plate problem of a tree that holds only targets (:func:`subset`)."""
    lay = layout_from(tgt_tree, card)
    data = data_from(tgt_tree, card)
    prior = solver.prior_vectors(card, lay)
    keep = jnp.zeros(lay.ns, bool).at[lay.ns - 1].set(lay.parallax)
    flat = prior._replace(kind_s=jnp.where(keep[None], prior.kind_s, 0))
    cd = tgt_tree["constant_data"]
    n_obs = np.bincount(np.asarray(data.source), minlength=lay.n_src)
    return TargetProblem(lay, data, solver.build_index(lay, data), prior, flat, _t_df(card),
                         np.asarray(cd["source_id"].values), np.asarray(cd["gmag"].values), n_obs)


def _t_df(card):
    m = card["model"]
    return m["student_t_df"] if m["likelihood"] == "student_t" else None


# --- the per-target weighted least squares --------------------------------------------------------


def _normal(lay, data, idx, theta_s, theta_g, kind_s, loc_s, scale_s, df_s, t_df, fisher):
    """Per-target normal matrices D (T, ns, ns) and gradients b (T, ns) of the targets' own
    (whitened, weighted) objective at fixed frame ``theta_g``; also the linearisation."""
    r, Js, Jg = solver.linearize(lay, theta_s, theta_g, data, idx)
    wi, wf = solver.obs_weights(r, t_df)
    w = wf if fisher else wi
    T = lay.n_src
    D = jax.ops.segment_sum(jnp.einsum("oki,ok,okj->oij", Js, w, Js), idx.src, num_segments=T)
    b = jax.ops.segment_sum(jnp.einsum("oki,ok,ok->oi", Js, wi, r), idx.src, num_segments=T)
    pg, pc_irls, pc_f, _ = solver.prior_terms(theta_s, kind_s, loc_s, scale_s, df_s)
    D = D + (pc_f if fisher else pc_irls)[:, :, None] * jnp.eye(lay.ns)[None]
    return D, b + pg, (r, Js, Jg, wf)


@functools.partial(jax.jit, static_argnames=("lay", "t_df", "n_iter"))
def solve_given(lay: Layout, data: PlateData, idx: solver.Index, prior_s: tuple, theta_g, s0, t_df=None,
                n_iter: int = N_ITER):
    """The targets' MAP given the frame ``theta_g`` (G,): ``n_iter`` (IRLS-)Gauss-Newton
    steps from ``s0`` (T, ns).  ``prior_s`` = (kind, loc, scale, df) of the star priors.
    Returns ``s`` (T, ns) and ``D`` (T, ns, ns), the Fisher matrix of the targets' own
    data and priors at ``s`` (``D^-1``: the covariance given the frame)."""

    def step(s, _):
        D, b, _ = _normal(lay, data, idx, s, theta_g, *prior_s, t_df, fisher=False)
        return s - jnp.linalg.solve(D, b[..., None])[..., 0], None

    s, _ = jax.lax.scan(step, s0, None, length=n_iter)
    D, _, _ = _normal(lay, data, idx, s, theta_g, *prior_s, t_df, fisher=True)
    return s, D


@functools.partial(jax.jit, static_argnames=("lay", "t_df"))
def frame_jacobian(lay: Layout, data, idx, prior_s, theta_g, s, t_df=None):
    """``A = ds/dg = -D^-1 B`` (T, ns, G), ``B = Js^T W Jg`` the targets' cross block."""
    D, _, (r, Js, Jg, wf) = _normal(lay, data, idx, s, theta_g, *prior_s, t_df, fisher=True)
    B = solver.assemble(lay, r, Js, Jg, idx, wf).B
    return -jnp.linalg.solve(D, B)


def laplace(tp: TargetProblem, theta_g, cov_g, s0=None):
    """Held-out Laplace reconstruction: estimate (T, ns), ``cov_own = D^-1`` and
    ``cov_frame = A Sigma_g A^T`` (T, ns, ns), for the frame MAP ``theta_g`` with its
    (constrained) Laplace covariance ``cov_g``: the (G, G) matrix, or the product
    ``rhs (G, m) -> Sigma_g rhs`` (``MapResult.cov_g_times``: through the MAP's
    factorisation, in either elimination order; ``T ns`` right-hand sides)."""
    s0 = start(tp) if s0 is None else s0
    ps = _prior_s(tp.prior)
    s, D = solve_given(tp.lay, tp.data, tp.idx, ps, theta_g, s0, tp.t_df)
    _check_finite(tp, s, D)
    A = frame_jacobian(tp.lay, tp.data, tp.idx, ps, theta_g, s, tp.t_df)
    T, ns, G = A.shape
    SA = cov_g(A.reshape(T * ns, G).T) if callable(cov_g) else cov_g @ A.reshape(T * ns, G).T  # (G, T ns)
    cov_frame = jnp.einsum("tig,gtj->tij", A, SA.reshape(G, T, ns))
    return s, jnp.linalg.inv(D), cov_frame


def start(tp: TargetProblem):
    """Data-only start: each target's mean tangent-plane position, zero motion."""
    from diffastro_bayes.physics.geometry import to_tangent

    x, y = (np.asarray(a) for a in to_tangent(tp.data.eta, tp.data.zeta, tp.data.eta_ref))
    src = np.asarray(tp.data.source)
    cnt = np.maximum(tp.n_obs, 1)
    s = np.zeros((tp.lay.n_src, tp.lay.ns))
    s[:, 0] = np.bincount(src, x, minlength=tp.lay.n_src) / cnt
    s[:, 1] = np.bincount(src, y, minlength=tp.lay.n_src) / cnt
    return jnp.asarray(s)


def _prior_s(prior: solver.PriorVec) -> tuple:
    return (prior.kind_s, prior.loc_s, prior.scale_s, prior.df_s)


def _check_finite(tp, s, D):
    ok = np.all(np.isfinite(np.asarray(s)), axis=1) & np.all(np.linalg.eigvalsh(np.asarray(D)) > 0, axis=1)
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        raise errors.UnderdeterminedError(
            f"target source_id {tp.source_id[k]} is not determined by its {tp.n_obs[k]} observations "
            f"(its {tp.lay.ns} parameters need observations at two epochs or more)")


@functools.partial(jax.jit, static_argnames=("lay", "t_df", "n_iter"))
def _draw_chunk(key, lay, data, idx, prior_s, g_draws, s_hat, t_df=None, n_iter=N_ITER_DRAW):
    s, D = jax.vmap(lambda g: solve_given(lay, data, idx, prior_s, g, s_hat, t_df, n_iter))(g_draws)
    L = jnp.linalg.cholesky(D)  # D = L L^T: x = L^-T xi has covariance D^-1
    xi = jax.random.normal(key, s.shape)
    own = jax.scipy.linalg.solve_triangular(jnp.swapaxes(L, -1, -2), xi[..., None], lower=False)[..., 0]
    return s + own, s


def draws(tp: TargetProblem, g_draws, s_hat, seed: int = 0, own_noise: bool = True):
    """Held-out posterior draws of the targets: for every frame draw ``g_draws`` (n, G) the
    targets' fit given that frame, plus a draw of their own noise ``N(0, D^-1)`` (unless
    ``own_noise`` is False: then the conditional estimates ``s(g)`` alone).  (n, T, ns)."""
    g_draws = jnp.asarray(g_draws)
    key = jax.random.PRNGKey(seed)
    out = []
    for i in range(0, g_draws.shape[0], CHUNK):
        key, sub = jax.random.split(key)
        full, cond = _draw_chunk(sub, tp.lay, tp.data, tp.idx, _prior_s(tp.prior), g_draws[i : i + CHUNK], s_hat,
                                 tp.t_df)
        out.append(full if own_noise else cond)
    return jnp.concatenate(out)


# --- frame parameters from a fit tree ---------------------------------------------------------------


def global_vector(ds: xr.Dataset, lay: Layout, lead: tuple = ()) -> np.ndarray:
    """The frame's global vector(s) (..., G) from a dataset with ``plate`` (frames incl. 0),
    ``plate_quad``, ``cal_al``, ``cal_ac`` (, ``cal_sm``) (the order of ``plate.join_global``)."""
    n = int(np.prod([ds.sizes[d] for d in lead])) if lead else 1
    plates = np.asarray(ds["plate"].transpose(*lead, "frame", "plate_coeff").values)[..., 1:, :]
    if lay.quadratic:
        quad = np.asarray(ds["plate_quad"].transpose(*lead, "frame", "quad_coeff").values)[..., 1:, :]
        plates = np.concatenate([plates, quad], -1)
    parts = [plates.reshape(n, -1)]
    if lay.calibration:
        dims = (*lead, "fov", "ccd_row", "ccd_col", "degree")
        parts += [np.asarray(ds[k].transpose(*dims).values).reshape(n, -1) for k in ("cal_al", "cal_ac")]
        if lay.n_sm_cells:  # model.sm_calibration
            parts.append(np.asarray(ds["cal_sm"].transpose(*lead, "fov", "ccd_row", "degree").values).reshape(n, -1))
    g = np.concatenate(parts, -1)
    return g if lead else g[0]


def star_matrix(ds: xr.Dataset, lay: Layout, lead: tuple = ()) -> np.ndarray:
    """Star parameters (..., source, ns) from a dataset with the star variables."""
    return np.stack([np.asarray(ds[k].transpose(*lead, "source").values) for k in lay.star_names()], -1)


def truth_in_gauge(tp: TargetProblem, tgt_truth: xr.Dataset, g_gauge):
    """The targets' truth in the fit's gauge (T, ns): refitted (flat priors) to the plate
    model's noise-free prediction of their observations from the simulator's truth, with
    the frame at its truth in the gauge ``g_gauge`` (G,) (``fit.truth_in_gauge``, packed;
    the fit's ``truth`` group through :func:`global_vector`)."""
    from diffastro_bayes.infer.fit import truth_vectors

    s_true, g_true = truth_vectors(tgt_truth, tp.lay)
    pe, pz = predict(unpack(tp.lay, s_true, g_true), tp.data)
    data0 = tp.data._replace(eta=pe, zeta=pz)
    s, _ = solve_given(tp.lay, data0, tp.idx, _prior_s(tp.flat), g_gauge, s_true, tp.t_df)
    return s


def map_targets(sim: xr.DataTree, card: dict, mode: str | None = None) -> dict:
    """The MAP/Laplace reconstruction of a simulation's targets without a fit file (for
    studies over seeds): ``estimate`` (T, ns), ``cov``, ``cov_own`` (T, ns, ns), ``truth``
    in the fit's gauge (None without a truth group), ``radius`` (T,) from the reference
    stars' centroid [rad], ``source_id``; ``mode`` defaults to the card's ``targets.mode``."""
    from diffastro_bayes.infer import fit

    mode = mode or card["targets"]["mode"]
    is_t = target_mask(sim)
    tp = problem(subset(sim, is_t), card)
    ti = np.flatnonzero(is_t)
    frame_tree = frame_input(sim, mode)
    res = fit.solve_map(frame_tree, card)
    truth = None
    if mode == "held_out":
        s, own, frame = laplace(tp, res.theta_g, res.cov_g_times)
        cov = own + frame
        ref_s = np.asarray(res.theta_s)
        if "truth" in sim.children:
            from diffastro_bayes.plate import pack

            _, g_gauge = pack(res.layout, fit.truth_in_gauge(res, frame_tree["truth"].to_dataset()))
            truth = truth_in_gauge(tp, subset(sim, is_t)["truth"].to_dataset(), g_gauge)
    else:
        s, cov = res.theta_s[ti], res.cov_s[ti]
        _, D = solve_given(tp.lay, tp.data, tp.idx, _prior_s(tp.prior), res.theta_g, s, tp.t_df, n_iter=0)
        own = jnp.linalg.inv(D)
        ref_s = np.asarray(res.theta_s)[~is_t]
        if "truth" in sim.children:
            tg = fit.truth_in_gauge(res, sim["truth"].to_dataset())
            truth = np.stack([np.asarray(tg[k]) for k in tp.lay.star_names()], -1)[ti]
    s = np.asarray(s)
    c = ref_s[:, :2].mean(0)
    return {"estimate": s, "cov": np.asarray(cov), "cov_own": np.asarray(own),
            "truth": None if truth is None else np.asarray(truth), "radius": np.hypot(*(s[:, :2] - c).T),
            "source_id": tp.source_id, "mode": mode}


# --- the fit file's targets group ---------------------------------------------------------------------


def _param_units(names) -> str:
    return "; ".join(f"{PARAM_UNITS[n]} ({n})" for n in names)


def group(fit: xr.DataTree, tgt_tree: xr.DataTree, card: dict, *, mode: str, res=None, target_index=None,
          seed: int = 0) -> xr.Dataset:
    """The ``targets`` group of a fit file.

    ``fit``: the fit tree (its ``posterior`` frame draws, ``point_estimate``, ``truth``);
    ``tgt_tree``: the simulation restricted to the targets (:func:`subset`); ``res``: the
    MAP result of a MAP fit (its ``cov_g_times``, ``cov_s``), None for NUTS; ``target_index``:
    the targets' positions on the fit's ``source`` (joint mode)."""
    tp = problem(tgt_tree, card)
    lay, names = tp.lay, tp.lay.star_names()
    post, point = fit["posterior"].to_dataset(), fit["point_estimate"].to_dataset()
    C_, D_ = post.sizes["chain"], post.sizes["draw"]
    g_map = jnp.asarray(global_vector(point, lay))
    ps = _prior_s(tp.prior)
    if mode == "held_out":
        if res is not None:
            s_hat, cov_own, cov_frame = laplace(tp, res.theta_g, res.cov_g_times)
            cov = cov_own + cov_frame
        else:
            s_hat, D = solve_given(lay, tp.data, tp.idx, ps, g_map, start(tp), tp.t_df)
            _check_finite(tp, s_hat, D)
        g_draws = global_vector(post, lay, ("chain", "draw"))
        d = np.asarray(draws(tp, g_draws, s_hat, seed=seed)).reshape(C_, D_, lay.n_src, lay.ns)
        method = "held out: Laplace (own noise + frame covariance through ds/dg)" if res is not None else \
            "held out: the target solved for every posterior draw of the frame, plus its own noise"
    else:
        ti = np.asarray(target_index)
        d = star_matrix(post, lay, ("chain", "draw"))[:, :, ti]
        if res is not None:
            s_hat, cov = res.theta_s[ti], res.cov_s[ti]
        else:
            s_hat = jnp.asarray(star_matrix(post, lay, ("chain", "draw"))[:, :, ti].mean(axis=(0, 1)))
        method = "joint: the targets are reference stars; the fit's own posterior of them"
    s_hat = jnp.asarray(s_hat)
    _, D = solve_given(lay, tp.data, tp.idx, ps, g_map, s_hat, tp.t_df, n_iter=0)
    cov_own = jnp.linalg.inv(D)
    if res is None:  # NUTS: the posterior draws' mean and covariance
        flat = d.reshape(C_ * D_, lay.n_src, lay.ns)
        s_hat = jnp.asarray(flat.mean(0))
        dev = flat - flat.mean(0)
        cov = jnp.asarray(np.einsum("nti,ntj->tij", dev, dev) / max(len(flat) - 1, 1))
    s_hat, cov, cov_own = (np.asarray(a) for a in (s_hat, cov, cov_own))
    ref = point if mode == "held_out" else point.isel(source=np.setdiff1d(np.arange(point.sizes["source"]),
                                                                            np.asarray(target_index)))
    c_eta, c_zeta = float(ref["eta0"].mean()), float(ref["zeta0"].mean())
    T = lay.n_src
    pu = _param_units(names)
    cu = "product of the two parameters' units (" + pu + ")"
    vars_ = {k: xr.Variable(("chain", "draw", "source"), d[..., i], {"units": PARAM_UNITS[k]})
             for i, k in enumerate(names)}
    vars_.update({
        "estimate": xr.Variable(("source", "target_param"), s_hat, {"units": pu, "long_name":
                                "MAP (Laplace) or posterior mean of each target's parameters"}),
        "cov": xr.Variable(("source", "target_param", "target_param_"), cov, {"units": cu, "long_name":
                           "posterior covariance: the target's own noise plus what the frame adds"}),
        "cov_own": xr.Variable(("source", "target_param", "target_param_"), cov_own, {"units": cu, "long_name":
                               "covariance given the frame (the target's own noise and priors)"}),
        "sd": xr.Variable(("source", "target_param"), np.sqrt(np.diagonal(cov, axis1=1, axis2=2)), {"units": pu}),
        "sd_own": xr.Variable(("source", "target_param"), np.sqrt(np.diagonal(cov_own, axis1=1, axis2=2)),
                              {"units": pu}),
        "gmag": xr.Variable("source", tp.gmag, {"units": "mag"}),
        "n_obs": xr.Variable("source", tp.n_obs.astype(np.int64), {"units": "1"}),
        "radius": xr.Variable("source", np.hypot(s_hat[:, 0] - c_eta, s_hat[:, 1] - c_zeta),
                              {"units": "rad", "long_name": "distance from the reference stars' centroid"}),
    })
    if "truth" in fit.children and "truth" in tgt_tree.children:
        if mode == "held_out":
            tg = truth_in_gauge(tp, tgt_tree["truth"].to_dataset(),
                                jnp.asarray(global_vector(fit["truth"].to_dataset(), lay)))
        else:
            tg = star_matrix(fit["truth"].to_dataset(), lay)[np.asarray(target_index)]
        vars_["truth"] = xr.Variable(("source", "target_param"), np.asarray(tg), {"units": pu, "long_name":
                                     "simulator's truth in the fit's gauge"})
    coords = {"chain": post.chain.values, "draw": post.draw.values, "source": np.arange(T),
              "source_id": ("source", tp.source_id.astype(np.int64), {"units": "1"}),
              "target_param": names, "target_param_": names}
    attrs = {"mode": mode, "method": method, "centroid_eta0": c_eta, "centroid_zeta0": c_zeta,
             "centroid_units": "rad"}
    return xr.Dataset(vars_, coords=coords, attrs=attrs)


# --- tables ------------------------------------------------------------------------------------------------


def z_scores(g: xr.Dataset) -> np.ndarray:
    """(estimate - truth) / sd for every target and parameter (T, ns); needs ``truth``."""
    return (g["estimate"].values - g["truth"].values) / g["sd"].values


def table(g: xr.Dataset) -> pd.DataFrame:
    """One row per target: position offset from the reference centroid [arcsec], its sd
    [uas], proper motion and sd [mas/yr], the frame's share of the variance; and,
    where the file has the truth, the error [uas, mas/yr]."""
    est, sd, sd_own = g["estimate"].values, g["sd"].values, g["sd_own"].values
    rows = {"source_id": g["source_id"].values, "G": g["gmag"].values, "n_obs": g["n_obs"].values,
            "r_arcsec": g["radius"].values / C.AS2RAD,
            "d_eta0_arcsec": (est[:, 0] - g.attrs["centroid_eta0"]) / C.AS2RAD,
            "d_zeta0_arcsec": (est[:, 1] - g.attrs["centroid_zeta0"]) / C.AS2RAD,
            "sd_eta0_uas": sd[:, 0] / C.UAS2RAD, "sd_zeta0_uas": sd[:, 1] / C.UAS2RAD}
    if est.shape[1] >= 4:
        rows.update({"pm_eta_masyr": est[:, 2] / C.MASYR2RADDAY, "pm_zeta_masyr": est[:, 3] / C.MASYR2RADDAY,
                     "sd_pm_eta_masyr": sd[:, 2] / C.MASYR2RADDAY, "sd_pm_zeta_masyr": sd[:, 3] / C.MASYR2RADDAY})
    rows["frame_share_eta0"] = 1.0 - (sd_own[:, 0] / sd[:, 0]) ** 2
    if "truth" in g:
        err = est - g["truth"].values
        rows.update({"err_eta0_uas": err[:, 0] / C.UAS2RAD, "err_zeta0_uas": err[:, 1] / C.UAS2RAD})
        if est.shape[1] >= 4:
            rows.update({"err_pm_eta_masyr": err[:, 2] / C.MASYR2RADDAY,
                         "err_pm_zeta_masyr": err[:, 3] / C.MASYR2RADDAY})
    return pd.DataFrame(rows)
