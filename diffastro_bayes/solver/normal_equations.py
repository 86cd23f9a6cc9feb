"""Structured Gauss-Newton MAP and Laplace covariance for the plate model.

The normal matrix of the plate model has block-arrow structure: one small block per
star (``ns`` = 2..5 parameters: reference position, proper motion, parallax), coupled
only to the global block (plate constants of frames 1.., calibration).  Each
Gauss-Newton step eliminates the star blocks (Schur complement), solves the dense
global system together with the linear gauge constraints (a KKT system with
Lagrange multipliers) and back-substitutes.  Nothing of size (obs x params) or
(params x params) over the stars is ever formed: memory grows linearly with the
number of stars.

The plate model is nearly linear: one Gauss-Newton step from the data-only start
leaves ~1e-6 of the error.  With a Gaussian likelihood and normal / flat priors the
MAP (``fit.solve_map``) takes Gauss-Newton steps until they are tiny and then *chord*
steps (:func:`chord_step`: exact gradient, the last factorisation), and the Laplace
covariance reuses that factorisation (see ``fit.REFACTOR_UAS``).

Notation: ``theta_s`` (src, ns) star parameters, ``theta_g`` (G,) global parameters,
``C_s theta_s + C_g theta_g = 0`` the gauge constraints (K rows).
Objective: ``0.5 * sum rho(r_o) + sum prior terms`` with ``r = (pred - obs)/sigma``.
Non-Gaussian terms (Student-t likelihood, Student-t / Laplace priors) use iteratively
reweighted least squares; their Laplace covariance uses the Fisher information.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from diffastro_bayes.cards import ac_cal_by_prior, prior_scale
from diffastro_bayes.io import programs
from diffastro_bayes.physics import constants as C
from diffastro_bayes.plate import Layout, PlateData, predict_local, star_position
from diffastro_bayes.solver.order import (
    STARS,
    join,
    split,
    split_constraints,
    split_prior,
)

FLAT, NORMAL, STUDENT_T, LAPLACE = 0, 1, 2, 3
FAMILY_CODE = {"flat": FLAT, "normal": NORMAL, "student_t": STUDENT_T, "laplace": LAPLACE}


class PriorVec(NamedTuple):
    """Prior of every parameter: family code, location, scale, df (star (src, ns) and global (G,))."""

    kind_s: jax.Array
    loc_s: jax.Array
    scale_s: jax.Array
    df_s: jax.Array
    kind_g: jax.Array
    loc_g: jax.Array
    scale_g: jax.Array
    df_g: jax.Array
    walk_prec: jax.Array | float = 0.0  # 1 / priors.cal_walk.scale^2 [1/rad^2] between calibration segments


class Constraints(NamedTuple):
    names: tuple
    Cs: jax.Array  # (K, src, ns)
    Cg: jax.Array  # (K, G)

    def arrays(self) -> Constraints:
        """The same constraints without names (a pure array pytree, for jit)."""
        return Constraints((), self.Cs, self.Cg)


class Index(NamedTuple):
    """Where each observation's local parameters sit in the global vector (dummy = G)."""

    src: jax.Array  # (obs,)
    gidx: jax.Array  # (obs, n_local_global)
    frame: jax.Array  # (obs,) frame index (0 = the reference frame)
    ccd: jax.Array  # (obs,) calibration cell: segment * n_ccd + (fov * n_rows + row) * n_cols + col
    #   (an SM row with model.sm_calibration: n_cal_cells + fov * n_rows + row)


# --- priors -----------------------------------------------------------------------------


def prior_vectors(card: dict, lay: Layout) -> PriorVec:
    """Per-parameter prior arrays from the card's ``[priors]`` (units: see cards.DEFAULTS)."""
    pr = card["priors"]
    unit = {"positions": C.AS2RAD, "pm": C.MASYR2RADDAY, "parallax": C.MAS2RAD, "plate_linear": 1.0,
            "plate_offset": C.AS2RAD, "plate_quad": 1.0, "cal": C.MAS2RAD, "cal_sm": C.MAS2RAD}

    def spec(block, n, loc=0.0):
        q = pr[block]
        return (np.full(n, FAMILY_CODE[q["family"]]), np.broadcast_to(np.asarray(loc, float), (n,)).copy(),
                np.full(n, prior_scale(card, block) * unit[block]), np.full(n, q["df"]))

    star_blocks = ["positions", "positions"] + ["pm", "pm"] * lay.pm + ["parallax"] * lay.parallax
    s = [spec(b, lay.n_src) for b in star_blocks]
    kind_s, loc_s, scale_s, df_s = (np.stack([x[i] for x in s], axis=1) for i in range(4))
    plate_blocks = ["plate_linear", "plate_linear", "plate_offset", "plate_linear", "plate_linear", "plate_offset"]
    plate_loc = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    if lay.quadratic:
        plate_blocks += ["plate_quad"] * 6
        plate_loc += [0.0] * 6
    g = [spec(b, lay.n_frame - 1, l) for b, l in zip(plate_blocks, plate_loc)]
    g = [np.stack([x[i] for x in g], axis=1).reshape(-1) for i in range(4)]
    if lay.calibration:
        c = spec("cal", lay.n_cal)
        # per Legendre degree (the coefficients' fastest axis): model.cal_prior_degree_factors,
        # where the AF AC calibration is regularised by this prior (cards.ac_cal_by_prior:
        # observations.model other than all_2d, a proper priors.cal; fit.truth_in_gauge then pins
        # the truth with these priors). all_2d keeps one scale for every degree, so it reproduces
        # the earlier model's numbers (its truth is projected with flat priors, and a tighter prior
        # there pulls the weakly seen directions away from that truth: 20-seed z sd 1.49 with the
        # factors, 1.015 without)
        if ac_cal_by_prior(card):
            c[2][:] *= np.tile(np.asarray(card["model"]["cal_prior_degree_factors"], float), lay.n_cal // 3)
        if lay.n_sm_cells:  # the SM AC calibration (model.sm_calibration): its own prior, priors.cal_sm
            n_sm = 3 * lay.n_sm_cells
            sm = list(spec("cal_sm", n_sm))
            if ac_cal_by_prior(card):
                sm[2] = sm[2] * np.tile(np.asarray(card["model"]["cal_prior_degree_factors"], float), lay.n_sm_cells)
            c = tuple(np.concatenate([a[:-n_sm], b]) for a, b in zip(c, sm))
        if lay.n_seg > 1:  # segments 1.. hang on the random walk from segment 0 (walk_terms), no own prior
            later = (np.arange(lay.n_cal) % lay.n_cal_one) >= lay.n_ccd * 3
            c = (np.where(later, FLAT, c[0]), *c[1:])
        g = [np.concatenate([g[i], c[i]]) for i in range(4)]
    walk = 1.0 / (pr["cal_walk"]["scale"] * C.MAS2RAD) ** 2 if lay.calibration and lay.n_seg > 1 else 0.0
    return PriorVec(*(jnp.asarray(a) for a in (kind_s, loc_s, scale_s, df_s, *g, walk)))


def prior_terms(theta, kind, loc, scale, df):
    """Gradient and (IRLS/Fisher) curvature of -log prior; and its value."""
    z = (theta - loc) / scale
    w_t = (df + 1.0) / (df + z * z)
    w_l = 1.0 / jnp.maximum(jnp.abs(z), 1e-6)
    w = jnp.select([kind == NORMAL, kind == STUDENT_T, kind == LAPLACE], [1.0, w_t, w_l], 0.0)
    grad = w * z / scale
    fisher = jnp.select([kind == NORMAL, kind == STUDENT_T, kind == LAPLACE],
                        [1.0, (df + 1.0) / (df + 3.0), 1.0], 0.0) / scale**2
    curv_irls = w / scale**2
    val = jnp.select([kind == NORMAL, kind == STUDENT_T, kind == LAPLACE],
                     [0.5 * z * z, 0.5 * (df + 1.0) * jnp.log1p(z * z / df), jnp.abs(z)], 0.0)
    return grad, curv_irls, fisher, val


def walk_terms(lay: Layout, cal, prec):
    """The calibration random-walk prior between consecutive time segments
    (``priors.cal_walk``): ``0.5 prec sum_s |c_s - c_(s-1)|^2`` over every coefficient, with
    ``prec = 1 / scale^2`` (``PriorVec.walk_prec``).  ``cal`` (n_cal, ...) in the layout's
    order (direction, segment, CCD, degree).  Returns the gradient (n_cal, ...) and the
    value (summed over the leading axis).  Its Hessian is block-tridiagonal over the
    segments (:func:`add_walk_hessian`)."""
    if lay.n_seg == 1 or not lay.calibration:
        return jnp.zeros_like(cal), jnp.zeros(cal.shape[1:])
    c = cal.reshape(2, lay.n_seg, lay.n_ccd * 3, *cal.shape[1:])
    d = c[:, 1:] - c[:, :-1]
    g = d * prec
    grad = jnp.zeros_like(c).at[:, 1:].add(g).at[:, :-1].add(-g)
    return grad.reshape(cal.shape), 0.5 * jnp.sum(d * g, axis=(0, 1, 2))


def _walk_pairs(lay: Layout):
    """Index pairs (a, b) within the calibration block: the same coefficient in consecutive segments."""
    m = lay.n_ccd * 3
    a = (np.arange(2)[:, None, None] * lay.n_seg * m + np.arange(lay.n_seg - 1)[None, :, None] * m
         + np.arange(m)[None, None, :]).reshape(-1)
    return a, a + m


def add_walk_hessian(lay: Layout, H, prec):
    """``H`` (n, n) with the walk prior's Hessian added to its trailing (calibration) block."""
    if lay.n_seg == 1 or not lay.calibration:
        return H
    off = H.shape[0] - lay.n_cal
    a, b = (off + i for i in _walk_pairs(lay))
    return H.at[a, a].add(prec).at[b, b].add(prec).at[a, b].add(-prec).at[b, a].add(-prec)


def walk_noise(z, lay: Layout, prec):
    """A right-hand side with the walk prior's Hessian as covariance, ``sqrt(prec) D^T xi``
    (``D`` the segment differences; ``z`` standard normals (2, n_seg - 1, n_ccd * 3, n_draws)):
    (n_cal, n_draws)."""
    n_draws = z.shape[-1]
    xi = z * jnp.sqrt(prec)
    e = jnp.zeros((2, lay.n_seg, lay.n_ccd * 3, n_draws)).at[:, 1:].add(xi).at[:, :-1].add(-xi)
    return e.reshape(lay.n_cal, n_draws)


# --- linearisation ---------------------------------------------------------------------


def build_index(lay: Layout, data: PlateData) -> Index:
    G = lay.n_global
    nc = lay.n_plate_coef
    frame = np.asarray(data.frame)
    plate = np.where(frame[:, None] > 0, (frame[:, None] - 1) * nc + np.arange(nc)[None], G)
    parts = [plate]
    ccd = lay.ccd_index(data.fov, data.row, data.col)
    if lay.n_seg > 1:  # cells (segment, CCD): each frame's calibration is its segment's
        ccd = ccd + lay.n_ccd * np.asarray(data.segment)
    if lay.n_sm_cells:  # Sky Mapper rows: their strip's cell (after the AF cells), AC only
        sm = np.asarray(data.sm, bool)
        ccd = np.where(sm, lay.n_cal_cells + np.asarray(data.fov) * lay.n_rows + np.asarray(data.row), ccd)
        parts.append(lay.cal_cells_gidx()[ccd].reshape(len(ccd), 6))
    elif lay.calibration:
        cal = lay.n_plate + 3 * ccd[:, None] + np.arange(3)[None]
        parts += [cal, cal + lay.n_cal_one]
    return Index(src=jnp.asarray(data.source), gidx=jnp.asarray(np.concatenate(parts, axis=1), dtype=jnp.int64),
                 frame=jnp.asarray(frame, dtype=jnp.int64), ccd=jnp.asarray(ccd, dtype=jnp.int64))


def _local_vectors(lay: Layout, theta_s, theta_g, idx: Index):
    tg = jnp.concatenate([theta_g, jnp.zeros(1)])
    zs = theta_s[idx.src]
    zg = tg[idx.gidx]
    frame0 = idx.gidx[:, 0] == lay.n_global
    ident = jnp.concatenate([jnp.array([1.0, 0, 0, 0, 1.0, 0]), jnp.zeros(lay.n_plate_coef - 6)])
    nc = lay.n_plate_coef
    zg = zg.at[:, :nc].set(jnp.where(frame0[:, None], ident[None], zg[:, :nc]))
    return zs, zg


def _residual_local(lay: Layout, zs, zg, dt, dpe, dpz, leg, eta_ref, spin, eta, zeta, se, sz):
    nc = lay.n_plate_coef
    X, Y = star_position(zs, dt, dpe, dpz, lay)
    quad = zg[6:12] if lay.quadratic else None
    if lay.calibration:
        ca, cc = zg[nc : nc + 3], zg[nc + 3 : nc + 6]
    else:
        ca = cc = jnp.zeros(3)
    pe, pz = predict_local(X, Y, zg[:6], quad, ca, cc, leg, eta_ref, spin, lay.plate_coordinates)
    return jnp.stack([(pe - eta) / se, (pz - zeta) / sz])


@programs.jit(static_argnames=("lay",))
def linearize(lay: Layout, theta_s, theta_g, data: PlateData, idx: Index):
    """Whitened residuals r (obs, 2) and local Jacobians Js (obs, 2, ns), Jg (obs, 2, nl)."""
    zs, zg = _local_vectors(lay, theta_s, theta_g, idx)
    ns = lay.ns

    def f(z, *obs):
        return _residual_local(lay, z[:ns], z[ns:], *obs)

    z = jnp.concatenate([zs, zg], axis=1)
    obs = (data.dt, data.dplx_eta, data.dplx_zeta, data.leg, data.eta_ref, data.spin,
           data.eta, data.zeta, data.sigma_eta, data.sigma_zeta)
    r = jax.vmap(f)(z, *obs)
    J = jax.vmap(jax.jacfwd(f))(z, *obs)
    # observation mask (plate.PlateData.observed): a measurement that does not exist (a 1-D
    # window's AC) has a zero whitened residual and a zero Jacobian row, so it adds nothing to
    # the objective, the normal equations, the Laplace draws or the leverages
    m = data.observed
    r, J = jnp.where(m, r, 0.0), jnp.where(m[..., None], J, 0.0)
    return r, J[:, :, :ns], J[:, :, ns:]


def obs_weights(r, likelihood_t_df):
    """IRLS weights and Fisher factors of the likelihood (Gaussian: 1)."""
    if likelihood_t_df is None:
        return jnp.ones_like(r), jnp.ones_like(r)
    nu = likelihood_t_df
    return (nu + 1.0) / (nu + r * r), jnp.full_like(r, (nu + 1.0) / (nu + 3.0))


@programs.jit(static_argnames=("lay", "likelihood_t_df"))
def objective(lay, theta_s, theta_g, data, idx, prior: PriorVec, likelihood_t_df=None):
    """Negative log posterior (up to a constant) at (theta_s, theta_g)."""
    r, _, _ = linearize(lay, theta_s, theta_g, data, idx)
    if likelihood_t_df is None:
        nll = 0.5 * jnp.sum(r * r)
    else:
        nll = 0.5 * (likelihood_t_df + 1.0) * jnp.sum(jnp.log1p(r * r / likelihood_t_df))
    ps = prior_terms(theta_s, prior.kind_s, prior.loc_s, prior.scale_s, prior.df_s)[3]
    pg = prior_terms(theta_g, prior.kind_g, prior.loc_g, prior.scale_g, prior.df_g)[3]
    pw = walk_terms(lay, theta_g[lay.n_plate :], prior.walk_prec)[1]
    return nll + jnp.sum(ps) + jnp.sum(pg) + pw


class Normal(NamedTuple):
    """Block-arrow normal equations: D (src, ns, ns), B (src, ns, G), Gg (G, G), gradients
    (for the ``"frames"`` order, :mod:`solver.order`: D (frames - 1, nc, nc) the plates,
    Gg the stars and calibration, B between them)."""

    D: jax.Array
    B: jax.Array
    Gg: jax.Array
    gs: jax.Array
    gg: jax.Array


def _global_vector(lay: Layout, v, idx: Index):
    """Sum per-observation vectors over the local global parameters (obs, nl, ...) into (G, ...)."""
    nc, F, M = lay.n_plate_coef, lay.n_frame, lay.n_cal_cells
    seg = jax.ops.segment_sum
    tail = v.shape[2:]
    plate = seg(v[:, :nc], idx.frame, num_segments=F)[1:].reshape(lay.n_plate, *tail)
    if not lay.calibration:
        return plate
    if lay.n_sm_cells:  # the SM cells' AL entries are no parameters (cal_keep drops them)
        M = M + lay.n_sm_cells
        cal = seg(v[:, nc:], idx.ccd, num_segments=M).reshape(M, 2, 3, *tail)
        return jnp.concatenate([plate, jnp.moveaxis(cal, 1, 0).reshape(6 * M, *tail)[lay.cal_keep()]])
    cal = seg(v[:, nc:], idx.ccd, num_segments=M).reshape(M, 2, 3, *tail)
    return jnp.concatenate([plate, jnp.moveaxis(cal, 1, 0).reshape(lay.n_cal, *tail)])


def _gradient(lay: Layout, Js, Jg, v, idx: Index):
    """``J^T v`` for per-observation vectors ``v`` (obs, 2, ...): star part (src, ns, ...)
    and global part (G, ...)."""
    gs = jax.ops.segment_sum(jnp.einsum("oki,ok...->oi...", Js, v), idx.src, num_segments=lay.n_src)
    return gs, _global_vector(lay, jnp.einsum("oki,ok...->oi...", Jg, v), idx)


ASSEMBLY_CHUNK = 65536
"""Observations per chunk of the normal-equation assembly: the per-observation products
(obs x 12 x 12 and obs x ns x 12) are formed and summed one chunk at a time (an exact
sum, in another order), so their memory stays ~80 MB whatever the baseline (28 days:
557k observations, ~630 MB at once).  One-day cards (N ~ 1000: 65k) are one chunk."""


def _block_sums(lay: Layout, r, Js, Jg, idx: Index, w):
    """The segment sums of the local normal-equation blocks of some observations:
    D, gs, gg, PP, BP and, with calibration, CC (M, 2, 3, 2, 3), PC, BC (unreshaped)."""
    S, F, nc = lay.n_src, lay.n_frame, lay.n_plate_coef
    seg = jax.ops.segment_sum
    Jsw = Js * w[..., None]
    Jgw = Jg * w[..., None]
    D = seg(jnp.einsum("oki,okj->oij", Jsw, Js), idx.src, num_segments=S)
    gs, gg = _gradient(lay, Jsw, Jgw, r, idx)
    sg = jnp.einsum("oki,okj->oij", Jsw, Jg)  # (obs, ns, nl)
    gl = jnp.einsum("oki,okj->oij", Jgw, Jg)  # (obs, nl, nl)
    PP = seg(gl[:, :nc, :nc], idx.frame, num_segments=F)  # (F, nc, nc), frame 0 dropped later
    BP = seg(sg[:, :, :nc], idx.src * F + idx.frame, num_segments=S * F)
    if not lay.calibration:
        return D, gs, gg, PP, BP
    M = lay.n_cal_cells + lay.n_sm_cells  # (segment, CCD) cells, then the SM cells (model.sm_calibration)
    CC = seg(gl[:, nc:, nc:], idx.ccd, num_segments=M)
    PC = seg(gl[:, :nc, nc:], idx.frame * M + idx.ccd, num_segments=F * M)
    BC = seg(sg[:, :, nc:], idx.src * M + idx.ccd, num_segments=S * M)
    return D, gs, gg, PP, BP, CC, PC, BC


def _chunked_block_sums(lay: Layout, r, Js, Jg, idx: Index, w):
    """:func:`_block_sums` over all observations, :data:`ASSEMBLY_CHUNK` at a time (a scan)."""
    O, chunk = r.shape[0], ASSEMBLY_CHUNK
    if O <= chunk:
        return _block_sums(lay, r, Js, Jg, idx, w)
    n_full = O // chunk
    args = (r, Js, Jg, idx, w)

    def piece(start, size):
        return jax.tree_util.tree_map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, size), args)

    def body(acc, i):
        out = _block_sums(lay, *piece(i * chunk, chunk))
        return jax.tree_util.tree_map(jnp.add, acc, out), None

    first = _block_sums(lay, *piece(0, chunk))
    acc, _ = jax.lax.scan(body, first, jnp.arange(1, n_full))
    if O > n_full * chunk:
        tail = jax.tree_util.tree_map(lambda a: a[n_full * chunk :], args)
        acc = jax.tree_util.tree_map(jnp.add, acc, _block_sums(lay, *tail))
    return acc


def assemble(lay: Layout, r, Js, Jg, idx: Index, w, order: str = STARS) -> Normal:
    """Sum the local normal-equation blocks (weights w (obs, 2)) into the arrow, laid out
    for the elimination ``order`` (:mod:`solver.order`: ``"stars"``: D the star blocks,
    Gg the globals; ``"frames"``: D the plate blocks of frames 1.., Gg the stars and the
    calibration).

    Each observation touches the plate constants of one frame and the calibration of
    one CCD, so every block is a segment sum over (frame), (CCD), (frame, CCD),
    (star, frame) or (star, CCD), laid out densely by reshapes; no scatter per matrix
    element.  Frame 0 (the reference frame, fixed) is summed and dropped.  The sums run
    over chunks of :data:`ASSEMBLY_CHUNK` observations."""
    S, F, nc, ns = lay.n_src, lay.n_frame, lay.n_plate_coef, lay.ns
    sums = _chunked_block_sums(lay, r, Js, Jg, idx, w)
    D, gs, gg, PP, BP = sums[:5]
    npl = lay.n_plate
    PP = PP[1:]  # (F-1, nc, nc)
    BP = BP.reshape(S, F, ns, nc)[:, 1:]
    if lay.calibration:
        M, ncal = lay.n_cal_cells + lay.n_sm_cells, lay.n_cal
        keep = lay.cal_keep()  # with SM cells: their AL entries dropped
        ext = 6 * M if keep is not None else ncal
        # calibration order: direction (AL, AC), cell (segment, CCD; then SM strip, row), degree
        CC = sums[5].reshape(M, 2, 3, 2, 3)
        CC = jnp.einsum("cakbl,ce->ackbel", CC, jnp.eye(M)).reshape(ext, ext)
        PC = sums[6].reshape(F, M, nc, 2, 3)[1:]
        PC = jnp.transpose(PC, (0, 2, 3, 1, 4)).reshape(F - 1, nc, ext)
        BC = sums[7].reshape(S, M, ns, 2, 3)
        BC = jnp.transpose(BC, (0, 2, 3, 1, 4)).reshape(S, ns, ext)
        if keep is not None:
            CC, PC, BC = CC[keep][:, keep], PC[..., keep], BC[..., keep]
    if order != STARS:  # frames first: E = plates, R = (stars, calibration)
        Dr = jnp.einsum("sij,st->sitj", D, jnp.eye(S)).reshape(S * ns, S * ns)  # block diagonal
        Be = jnp.transpose(BP, (1, 3, 0, 2)).reshape(F - 1, nc, S * ns)
        if lay.calibration:
            BCf = BC.reshape(S * ns, ncal)
            Dr = jnp.block([[Dr, BCf], [BCf.T, CC]])
            Be = jnp.concatenate([Be, PC], axis=2)
        return Normal(PP, Be, Dr, *split(lay, order, gs, gg))
    PP = jnp.einsum("kij,kl->kilj", PP, jnp.eye(F - 1)).reshape(npl, npl)  # block diagonal
    BP = jnp.transpose(BP, (0, 2, 1, 3)).reshape(S, ns, npl)
    if not lay.calibration:
        return Normal(D, BP, PP, gs, gg)
    PC = PC.reshape(npl, ncal)
    Gg = jnp.block([[PP, PC], [PC.T, CC]])
    return Normal(D, jnp.concatenate([BP, BC], axis=2), Gg, gs, gg)


@programs.jit(static_argnames=("fisher", "lay", "order"))
def add_prior(nm: Normal, theta_s, theta_g, prior: PriorVec, fisher: bool, lay: Layout | None = None,
              order: str = STARS) -> Normal:
    """The prior's gradient and curvature added to normal equations laid out for ``order``
    (``theta_s, theta_g`` and ``prior`` in the stars/globals layout; ``lay`` needed for
    ``order="frames"``)."""
    theta_s, theta_g = split(lay, order, theta_s, theta_g)
    prior = split_prior(lay, order, prior)
    gs_, cs_irls, cs_f, _ = prior_terms(theta_s, prior.kind_s, prior.loc_s, prior.scale_s, prior.df_s)
    gg_, cg_irls, cg_f, _ = prior_terms(theta_g, prior.kind_g, prior.loc_g, prior.scale_g, prior.df_g)
    cs, cg = (cs_f, cg_f) if fisher else (cs_irls, cg_irls)
    ns = nm.D.shape[-1]
    D = nm.D + cs[:, :, None] * jnp.eye(ns)[None]
    Gg = nm.Gg + jnp.diag(cg)
    if lay is not None and lay.n_seg > 1:  # the calibration random walk (trailing block in both orders)
        Gg = add_walk_hessian(lay, Gg, prior.walk_prec)
        gg_ = gg_.at[-lay.n_cal :].add(walk_terms(lay, theta_g[-lay.n_cal :], prior.walk_prec)[0])
    return Normal(D, nm.B, Gg, nm.gs + gs_, nm.gg + gg_)


# --- the KKT solve ----------------------------------------------------------------------


class Factor(NamedTuple):
    """Factorisation of the constrained block-arrow system (scaled coordinates)."""

    ds: jax.Array  # (src, ns) scaling of star parameters
    dg: jax.Array  # (G,) scaling of globals
    Lc: jax.Array  # (src, ns, ns) Cholesky factors of the scaled star blocks
    U: jax.Array  # (src, ns, G+K) scaled [B, Cs^T]
    lu: tuple  # LU factorisation of the reduced (G+K) system
    R: jax.Array  # reduced system (for rank checks)


class Reduced(NamedTuple):
    """The star blocks eliminated from the (unconstrained) normal equations, scaled."""

    ds: jax.Array  # (src, ns) Jacobi scaling of star parameters
    dg: jax.Array  # (G,) of globals
    Lc: jax.Array  # (src, ns, ns) Cholesky factors of the scaled star blocks
    Linv: jax.Array  # (src, ns, ns) their inverses
    Bt: jax.Array  # (src, ns, G) scaled B
    W: jax.Array  # (src, ns, G) Linv @ Bt
    Sc: jax.Array  # (G, G) scaled Schur complement of the globals


@programs.jit
def reduce_stars(nm: Normal) -> Reduced:
    """Jacobi-scale and eliminate the star blocks: ``Sc = Gt - Bt^T Dt^-1 Bt``."""
    S, ns = nm.D.shape[:2]
    G = nm.Gg.shape[0]
    ds = 1.0 / jnp.sqrt(jnp.maximum(jnp.diagonal(nm.D, axis1=1, axis2=2), 1e-300))
    dg = 1.0 / jnp.sqrt(jnp.maximum(jnp.diagonal(nm.Gg), 1e-300))
    Dt = nm.D * ds[:, :, None] * ds[:, None, :]
    Bt = nm.B * ds[:, :, None] * dg[None, None, :]
    Lc = jnp.linalg.cholesky(Dt)
    # L^{-1} B as a batched product with the explicit (ns x ns) inverse factors: XLA's
    # batched triangular solve with G right-hand sides is ~10x slower on CPU
    Linv = jax.scipy.linalg.solve_triangular(Lc, jnp.broadcast_to(jnp.eye(ns), (S, ns, ns)), lower=True)
    W = jnp.einsum("sij,sjk->sik", Linv, Bt)
    Wf = W.reshape(S * ns, G)
    Sc = nm.Gg * dg[:, None] * dg[None, :] - Wf.T @ Wf
    return Reduced(ds, dg, Lc, Linv, Bt, W, Sc)


def factorize(nm: Normal, cons: Constraints) -> Factor:
    """LU factorisation of the constrained system reduced to the globals and multipliers.

    Returns the :class:`Factor` and the constraints' row norms (in scaled coordinates).
    Like :func:`gn_step_factor`, :func:`chord_step` and :func:`normal_at` it is a
    composition of the jitted pieces (:func:`reduce_stars`, :func:`factorize_reduced`),
    not one more compiled program (JIT time: docs in ``benchmarks/bench_scaling.py``)."""
    return factorize_reduced(reduce_stars(nm), cons)


@programs.jit
def factorize_reduced(red: Reduced, cons: Constraints) -> Factor:
    """:func:`factorize` from the eliminated star blocks (:func:`reduce_stars`)."""
    S, ns, G = red.W.shape
    Cs = cons.Cs * red.ds[None]
    Cg = cons.Cg * red.dg[None]
    norm = jnp.sqrt(jnp.sum(Cs**2, axis=(1, 2)) + jnp.sum(Cg**2, axis=1))
    Cs, Cg = Cs / norm[:, None, None], Cg / norm[:, None]
    K = Cg.shape[0]
    Wc = jnp.einsum("sij,ksj->sik", red.Linv, Cs)  # (S, ns, K)
    Wf, Wcf = red.W.reshape(S * ns, G), Wc.reshape(S * ns, K)
    X = Cg.T - Wf.T @ Wcf
    R = jnp.block([[red.Sc, X], [X.T, -Wcf.T @ Wcf]])
    U = jnp.concatenate([red.Bt, jnp.transpose(Cs, (1, 2, 0))], axis=2)
    return Factor(red.ds, red.dg, red.Lc, U, jsl.lu_factor(R), R), norm


def _chol_solve(Lc, b):
    y = jax.scipy.linalg.solve_triangular(Lc, b, lower=True)
    return jax.scipy.linalg.solve_triangular(jnp.swapaxes(Lc, -1, -2), y, lower=False)


@programs.jit
def kkt_solve(fac: Factor, rs, rg, rc):
    """Solve [[D, B, Cs^T], [B^T, G, Cg^T], [Cs, Cg, 0]] x = [rs, rg, rc] (unscaled units).

    ``rs`` (src, ns, m), ``rg`` (G, m), ``rc`` (K, m): m right-hand sides.  ``rc`` is in
    the constraints' row-normalised scaled units (zeros for homogeneous constraints).
    Returns xs (src, ns, m), xg (G, m).
    """
    rs_t = rs * fac.ds[:, :, None]
    rg_t = rg * fac.dg[:, None]
    Dinv_rs = _chol_solve(fac.Lc, rs_t)
    red = jnp.concatenate([rg_t, rc], axis=0) - jnp.einsum("sik,sim->km", fac.U, Dinv_rs)
    y = jsl.lu_solve(fac.lu, red)
    xs_t = _chol_solve(fac.Lc, rs_t - jnp.einsum("sik,km->sim", fac.U, y))
    G = rg.shape[0]
    return xs_t * fac.ds[:, :, None], y[:G] * fac.dg[:, None]


# --- Gauss-Newton ------------------------------------------------------------------------


def gn_step(lay: Layout, theta_s, theta_g, data, idx, prior, cons, t_df=None, order=STARS, cal_shift=None):
    """One (IRLS-)Gauss-Newton step; returns the new state and the largest prediction change [rad]."""
    return gn_step_factor(lay, theta_s, theta_g, data, idx, prior, cons, t_df, order, cal_shift)[:3]


def gn_step_factor(lay: Layout, theta_s, theta_g, data, idx, prior, cons, t_df=None, order=STARS, cal_shift=None):
    """:func:`gn_step`, also returning the factorisation of the step's normal equations
    (at the step's starting point) and the constraints' row norms: for a Gaussian
    likelihood with normal or flat priors it is the Fisher matrix the Laplace covariance
    needs, and it serves :func:`chord_step`.  The factorisation is in the layout of the
    elimination ``order`` (:mod:`solver.order`).  ``cal_shift`` (n_cal,): added to the
    calibration block's gradient (it trails the global block in every order), e.g. the
    random walk's gradient taken about another point than zero differences."""
    r, Js, Jg = linearize(lay, theta_s, theta_g, data, idx)
    w, _ = obs_weights(r, t_df)
    nm = add_prior(assemble_jit(lay, r, Js, Jg, idx, w, order=order), theta_s, theta_g, prior, False, lay, order)
    if cal_shift is not None:
        nm = nm._replace(gg=nm.gg.at[-lay.n_cal:].add(cal_shift))
    fac, norm = factorize(nm, split_constraints(lay, order, cons))
    return (*step_with(lay, theta_s, theta_g, data, idx, cons, fac, norm, Js, Jg, nm.gs, nm.gg, order), fac, norm)


@programs.jit
def newton_step(fac: Factor, norm, cons: Constraints, theta_s, theta_g, gs, gg):
    """The constrained step ``-H^-1 g`` with ``H`` factorised in ``fac``: it also moves
    the point onto the constraint surface."""
    resid_c = (jnp.einsum("ksi,si->k", cons.Cs, theta_s) + cons.Cg @ theta_g) / norm
    # constraints are scaled by d: C d x~ = C x, so the residual in scaled rows is resid_c
    xs, xg = kkt_solve(fac, -gs[:, :, None], -gg[:, None], -resid_c[:, None])
    return xs[:, :, 0], xg[:, 0]


def _prediction_change(lay, Js, Jg, idx, ds, dg, data):
    """Largest first-order change of any prediction for the step (ds, dg) [rad]."""
    sig = jnp.stack([data.sigma_eta, data.sigma_zeta], -1)
    dz_g = jnp.concatenate([dg, jnp.zeros(1)])[idx.gidx]
    dpred = (jnp.einsum("oki,oi->ok", Js, ds[idx.src]) + jnp.einsum("oki,oi->ok", Jg, dz_g)) * sig
    return jnp.max(jnp.abs(dpred))


@programs.jit(static_argnames=("lay", "order"))
def step_with(lay: Layout, theta_s, theta_g, data, idx, cons, fac: Factor, norm, Js, Jg, gs, gg, order=STARS):
    """The step ``-H^-1 g`` (``H`` in ``fac``, gradient ``gs, gg`` with the priors, both in
    the layout of ``order``) from a point linearised as ``Js, Jg``; returns the new state
    and the largest prediction change [rad]."""
    xe, xr = newton_step(fac, norm, split_constraints(lay, order, cons), *split(lay, order, theta_s, theta_g), gs, gg)
    ds, dg = join(lay, order, xe, xr)
    return theta_s + ds, theta_g + dg, _prediction_change(lay, Js, Jg, idx, ds, dg, data)


def chord_step(lay: Layout, theta_s, theta_g, data, idx, prior, cons, fac: Factor, norm, order=STARS):
    """A Gauss-Newton step with a given factorisation of the normal equations (the
    chord / simplified Newton method): the gradient is exact (Gaussian likelihood,
    normal or flat priors), the matrix is from an earlier point.  The plate model is
    nearly linear (the Jacobian changes by ~1e-6 relative over the first step), so each
    step contracts the error by ~1e-6 at the cost of one linearisation.
    Returns the new state and the largest prediction change [rad]."""
    r, Js, Jg = linearize(lay, theta_s, theta_g, data, idx)
    gs, gg = _posterior_gradient(lay, r, Js, Jg, idx, theta_s, theta_g, prior, order)
    return step_with(lay, theta_s, theta_g, data, idx, cons, fac, norm, Js, Jg, gs, gg, order)


@programs.jit(static_argnames=("lay", "order"))
def _posterior_gradient(lay: Layout, r, Js, Jg, idx, theta_s, theta_g, prior, order=STARS):
    """Gradient of the negative log posterior (Gaussian likelihood) in the layout of ``order``."""
    gs, gg = _gradient(lay, Js, Jg, r, idx)
    gs = gs + prior_terms(theta_s, prior.kind_s, prior.loc_s, prior.scale_s, prior.df_s)[0]
    gg = gg + prior_terms(theta_g, prior.kind_g, prior.loc_g, prior.scale_g, prior.df_g)[0]
    gg = gg.at[lay.n_plate :].add(walk_terms(lay, theta_g[lay.n_plate :], prior.walk_prec)[0])
    return split(lay, order, gs, gg)


assemble_jit = programs.jit(assemble, static_argnums=0, static_argnames=("order",))
"""The (unweighted: pass ``w = 1``) likelihood normal equations from a linearisation."""


def normal_at(lay: Layout, theta_s, theta_g, data, idx, prior, t_df=None, fisher=True, with_prior=True,
              order=STARS):
    """Normal equations (Fisher information) at a point, with or without the prior,
    laid out for the elimination ``order`` (``fisher`` and ``with_prior`` Python bools)."""
    r, Js, Jg = linearize(lay, theta_s, theta_g, data, idx)
    wi, wf = obs_weights(r, t_df)
    nm = assemble_jit(lay, r, Js, Jg, idx, wf if fisher else wi, order=order)
    return add_prior(nm, theta_s, theta_g, prior, fisher, lay, order) if with_prior else nm


def covariance_blocks(fac: Factor):
    """``Dinv`` (src, ns, ns), ``V R^-1`` (src, ns, G+K) and ``R^-1`` in scaled units,
    where ``V = D^-1 U``: the pieces of the inverse KKT matrix's star and cross blocks."""
    S, ns, GK = fac.U.shape
    Rinv = jsl.lu_solve(fac.lu, jnp.eye(GK))
    Dinv = _chol_solve(fac.Lc, jnp.broadcast_to(jnp.eye(ns), (S, ns, ns)))
    V = jnp.einsum("sij,sjk->sik", Dinv, fac.U)
    VR = (V.reshape(S * ns, GK) @ Rinv).reshape(S, ns, GK)  # one BLAS product
    return Dinv, V, VR, Rinv


@programs.jit(static_argnames=("n_global",))
def covariance(fac: Factor, n_global: int):
    """Laplace covariance: star blocks (src, ns, ns) and the global block (G, G).

    Constrained inverse: the top-left block of the inverse KKT matrix."""
    Dinv, V, VR, Rinv = covariance_blocks(fac)
    cov_s = (Dinv + jnp.einsum("sil,sjl->sij", VR, V)) * fac.ds[:, :, None] * fac.ds[:, None, :]
    cov_g = Rinv[:n_global, :n_global] * fac.dg[:, None] * fac.dg[None, :]
    return cov_s, cov_g


@programs.jit(static_argnames=("lay", "order"))
def perturbation_draws(z, lay, Js, Jg, idx, wf, prior_curv_s, prior_curv_g, fac, order=STARS, walk_prec=0.0):
    """Exact draws from the constrained Laplace approximation N(0, Sigma_c).

    With H = J^T W J + P, a right-hand side e = J^T W^1/2 xi + P^1/2 xi' has covariance
    H (``walk_prec``: the calibration random walk's share of P, :func:`walk_noise`), and
    x = KKT^-1 [e; 0] then has covariance Sigma_c H Sigma_c = Sigma_c.  ``z``: the standard
    normals ``(xi (obs, 2, m), xi'_s (src, ns, m), xi'_g (G, m))`` for m draws, plus with
    more than one calibration segment the walk's ``(2, n_seg - 1, n_ccd * 3, m)``, drawn by
    the caller (no random generator in this program: it lowers fast)."""
    z_obs, z_s, z_g, *z_walk = z
    n_draws = z_obs.shape[-1]
    es, eg = _gradient(lay, Js, Jg, z_obs * jnp.sqrt(wf)[..., None], idx)
    es = es + jnp.sqrt(prior_curv_s)[..., None] * z_s
    eg = eg + jnp.sqrt(prior_curv_g)[..., None] * z_g
    if lay.n_seg > 1:  # the walk prior's share of H
        eg = eg.at[lay.n_plate :].add(walk_noise(z_walk[0], lay, walk_prec))
    es, eg = split(lay, order, es, eg)
    K = fac.lu[0].shape[0] - eg.shape[0]
    return join(lay, order, *kkt_solve(fac, es, eg, jnp.zeros((K, n_draws))))


@programs.jit(static_argnames=("lay", "order"))
def marginals(fac: Factor, lay: Layout, order: str = STARS):
    """The Laplace covariance's star blocks (src, ns, ns) and the marginal variance of
    every global (G,), from a factorisation in the layout of ``order``.  For ``"frames"``
    nothing of size G x G is formed: the plates' variances are the diagonals of their
    (nc x nc) blocks of the inverse, ``Dinv + V R^-1 V^T`` block by block (cost frames x
    (src ns + n_cal)^2), the stars' blocks and the calibration's variances are read off
    the dense ``R^-1``."""
    if order == STARS:
        cov_s, cov_g = covariance(fac, lay.n_global)
        return cov_s, jnp.diagonal(cov_g)
    Dinv, V, VR, Rinv = covariance_blocks(fac)
    var_e = (jnp.einsum("sil,sil->si", VR, V) + jnp.diagonal(Dinv, axis1=1, axis2=2)) * fac.ds**2
    n, S, ns = fac.dg.shape[0], lay.n_src, lay.ns
    cov_r = Rinv[:n, :n] * fac.dg[:, None] * fac.dg[None, :]
    blocks = cov_r[: S * ns, : S * ns].reshape(S, ns, S, ns)
    cov_s = jnp.einsum("sisj->sij", blocks)
    return cov_s, jnp.concatenate([var_e.reshape(-1), jnp.diagonal(cov_r)[S * ns :]])
