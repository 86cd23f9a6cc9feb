"""MAP frame solution with Laplace uncertainties, as a DataTree.

:func:`solve_map` runs the structured Gauss-Newton of :mod:`solver` on an observation
DataTree (only ``observed_data`` and ``constant_data`` are read) and returns a
:class:`MapResult`; :func:`fit_tree` turns it into the fit file's DataTree, with the
simulator's truth (when present) projected onto the fit's gauge for comparison.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from diffastro_bayes import __version__, cards, errors, memory, solver
from diffastro_bayes.io import programs
from diffastro_bayes.io.trees import (
    KIND_ATTR,
    PLATE_ATTRS,
    PLATE_COEFFS,
    QUAD_COEFFS,
)
from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics.geometry import to_tangent
from diffastro_bayes.plate import (
    Layout,
    PlateData,
    data_from,
    frame_segments,
    layout_from,
    pack,
    predict,
    residuals,
    segment_bounds,
    unpack,
)
from diffastro_bayes.solver import gauge
from diffastro_bayes.solver import order as elimination

logger = logging.getLogger(__name__)

UNITS = {"eta0": "rad", "zeta0": "rad", "pm_eta": "rad/d", "pm_zeta": "rad/d", "parallax": "rad",
         "plate": PLATE_ATTRS["units"], "plate_quad": "1/rad", "cal_al": "rad", "cal_ac": "rad",
         "cal_sm": "rad"}
"""``units`` per latent block (astropy-parsable; the plate coefficients' own units are the
``plate_coeff_units`` attribute, see :data:`diffastro_bayes.io.trees.PLATE_UNITS`)."""


@dataclass
class MapResult:
    """Everything the MAP solution knows; arrays in internal units."""

    layout: Layout
    data: PlateData
    index: solver.Index
    prior: solver.PriorVec
    constraints: solver.Constraints
    theta_s: jax.Array
    theta_g: jax.Array
    cov_s: jax.Array  # (src, ns, ns)
    cov_g: jax.Array | None  # (G, G); None for the "frames" elimination order (see var_g, cov_g_times)
    n_iter: int
    converged: bool
    last_step_uas: float
    t_df: float | None
    card: dict
    gauge: gauge.GaugeAnalysis | None = None
    order: str = elimination.STARS  # the solver's elimination order (solver.order)
    var_g: jax.Array | None = None  # (G,) marginal variances of the globals (always set by solve_map)
    fac: solver.Factor | None = None  # the factorisation cov_s / var_g came from (in the layout of ``order``)

    def cov_g_times(self, rhs, chunk: int = 128) -> jax.Array:
        """``cov_g @ rhs`` (G, m) for ``rhs`` (G, m), without forming ``cov_g``: solves of the
        constrained (gauge-fixed, prior-included) normal system through :attr:`fac`, in
        either elimination order (the globals' block of the inverse KKT matrix: the star
        and constraint right-hand sides zero).  Columns go ``chunk`` at a time (zero-padded:
        one compiled shape)."""
        if self.fac is None:
            raise ValueError("this MapResult holds no factorisation (cov_g_times needs solve_map's)")
        lay, rhs = self.layout, jnp.asarray(rhs)
        m = rhs.shape[1]
        pad = jnp.pad(rhs, ((0, 0), (0, -m % chunk)))
        n_cons = self.fac.lu[0].shape[0] - self.fac.dg.shape[0]  # the multipliers follow the kept block
        out = []
        for i in range(0, pad.shape[1], chunk):
            e, r = elimination.split(lay, self.order, jnp.zeros((lay.n_src, lay.ns, chunk)), pad[:, i : i + chunk])
            xe, xr = solver.kkt_solve(self.fac, e, r, jnp.zeros((n_cons, chunk)))
            out.append(elimination.join(lay, self.order, xe, xr)[1])
        return jnp.concatenate(out, axis=1)[:, :m]

    @property
    def params(self) -> dict:
        return _unpack(self.layout, self.theta_s, self.theta_g)

    def sd(self) -> dict:
        """Laplace posterior standard deviation of every parameter (named arrays)."""
        var_g = self.var_g if self.var_g is not None else np.diagonal(np.asarray(self.cov_g))
        return _sd(self.layout, self.cov_s, var_g)


# small jitted pieces of the fit file: one program each instead of a dozen eager operations
# (a warm repeat still traces and lowers every program to find its cache entry)


@programs.jit(static_argnums=0)
def _sd(lay: Layout, cov_s, var_g) -> dict:
    sd_s = jnp.sqrt(jnp.maximum(jnp.diagonal(cov_s, axis1=1, axis2=2), 0.0))
    p = unpack(lay, sd_s, jnp.sqrt(jnp.maximum(var_g, 0.0)))
    p["plate"] = p["plate"].at[0].set(0.0)
    if "plate_quad" in p:
        p["plate_quad"] = p["plate_quad"].at[0].set(0.0)
    return p


_unpack = programs.jit(unpack, static_argnums=0)
_unpack_draws = programs.jit(lambda lay, xs, xg: jax.vmap(lambda a, b: unpack(lay, a, b))(xs, xg), static_argnums=0)
_pack = programs.jit(pack, static_argnums=0)
_predict = programs.jit(predict, static_argnames="coords")
_residuals = programs.jit(residuals, static_argnames="coords")


@programs.jit
def _fisher_curvatures(theta_s, theta_g, prior):
    return (solver.prior_terms(theta_s, prior.kind_s, prior.loc_s, prior.scale_s, prior.df_s)[2],
            solver.prior_terms(theta_g, prior.kind_g, prior.loc_g, prior.scale_g, prior.df_g)[2])


# --- checks before solving --------------------------------------------------------------


def check_determined(lay: Layout, data: PlateData, source_id=None, ccd_rows=None, ac_cal_prior: bool = False) -> None:
    """Raise :class:`errors.UnderdeterminedError` naming the first block the data cannot fix.

    Counts are per direction (``data.observed``): a star's AL parameters (eta0, pm_eta) need
    AL measurements, its AC parameters AC measurements; a frame's AL plate row (a, b, c)
    three stars measured AL, its AC row (d, e, f) three measured AC; a CCD's 3 AL and 3 AC
    calibration coefficients three stars measured in that direction on that CCD ("stars per
    CCD" for AC counts the stars with 2-D windows there, and on AF1 the Sky Mapper stars).  ``ccd_rows``: the file's ``ccd_row`` coordinate (1-based row numbers), for the
    messages; default rows 1..n.  ``ac_cal_prior`` (a proper ``priors.cal``): AF CCDs with
    fewer than 3 stars measured AC are allowed, their AC coefficients prior-dominated (with
    1-D faint windows only the G < 13 stars measure AF AC: docs/gauge.md), and logged."""
    src, frame = np.asarray(data.source), np.asarray(data.frame)
    observed = np.asarray(data.observed, bool)
    need = 2 if lay.pm else 1  # two epochs for a proper motion, per direction
    n_dir = np.stack([np.bincount(src, weights=observed[:, j], minlength=lay.n_src) for j in (0, 1)], 1)
    short = n_dir < need
    if lay.parallax:  # the parallax shares both directions: ns measurements in all
        short |= (n_dir.sum(1) < lay.ns)[:, None]
    bad = np.flatnonzero(short.any(axis=1))
    if len(bad):
        s = bad[0]
        sid = source_id[s] if source_id is not None else s
        raise errors.UnderdeterminedError(
            f"star block under-determined: source_id {sid} has {int(np.sum(src == s))} observations "
            f"({int(n_dir[s, 0])} AL and {int(n_dir[s, 1])} AC measurements), its {lay.ns} parameters need at least "
            f"{need} in each direction"
            + (" (1-D AF windows give no AC: see observations.model)" if n_dir[s, 1] < need <= n_dir[s, 0] else ""))
    need_f = 6 if lay.quadratic else 3
    for j, what in ((0, "AL"), (1, "AC")):
        stars_per_frame = _distinct_per(frame, src, observed[:, j], lay.n_frame)
        bad = np.flatnonzero(stars_per_frame[1:] < need_f) + 1
        if len(bad):
            k = bad[0]
            raise errors.UnderdeterminedError(
                f"plate block under-determined: frame {k} has {stars_per_frame[k]} stars measured {what}, its "
                f"{lay.n_plate_coef // 2} {what} plate constants need at least {need_f}")
    if lay.calibration:
        obs_ccd, stars_ccd_dir = ccd_counts(lay, data)
        n_cells = obs_ccd.shape[1]
        for j, what in ((0, "AL"), (1, "AC")):
            # 3 coefficients per CCD and direction, from distinct stars spread over the CCD
            n_ccd, stars_ccd = obs_ccd[j], stars_ccd_dir[j]
            bad = np.flatnonzero(stars_ccd < 3)
            if len(bad) and j == 1 and ac_cal_prior:
                logger.info("%d of %d AF CCDs have fewer than 3 stars measured AC (min %d, median %g): their AC "
                            "calibration is prior-dominated (priors.cal, model.cal_prior_degree_factors)",
                            len(bad), n_cells, int(stars_ccd.min()), float(np.median(stars_ccd)))
            elif len(bad):
                c = bad[0]
                fov, row, n = _ccd_label(lay, ccd_rows, c)
                raise errors.UnderdeterminedError(
                    f"calibration block under-determined: CCD ({fov} FoV, row {row}, "
                    f"AF{n + 1}) has {stars_ccd[c]} stars measured {what} ({n_ccd[c]} observations), its 3 {what} "
                    f"coefficients need at least 3 stars; {len(bad)} of {n_cells} CCDs are short. "
                    + ("AF9 row 4 is the wave-front sensor (no observations): use scan.n_columns <= 8 or switch "
                       "model.calibration off" if n == 8 and stars_ccd[c] == 0 else
                       "Use a fainter magnitude limit (more stars) or switch model.calibration off"))
        if lay.n_seg > 1:
            _check_segments(lay, data, ccd_rows, ac_cal_prior)


def _ccd_label(lay: Layout, ccd_rows, c) -> tuple[str, int, int]:
    """The field of view, the file's CCD row number and the 0-based AF column of calibration
    cell ``c`` (:func:`ccd_counts`' order) for messages."""
    rows = list(range(1, lay.n_rows + 1)) if ccd_rows is None else [int(x) for x in ccd_rows]
    f, rem = divmod(int(c), lay.n_rows * lay.n_cols)
    r, col = divmod(rem, lay.n_cols)
    return ["preceding", "following"][f], rows[r], col


def _check_segments(lay: Layout, data: PlateData, ccd_rows, ac_cal_prior: bool) -> None:
    """:func:`check_determined` per (time segment, CCD) cell: 3 distinct stars in each direction
    within the segment (the rule of the whole CCD), except AC with ``ac_cal_prior``: there no
    cell needs any, the first segment's AC calibration being regularised by ``priors.cal`` and
    the later ones' by the AC half of the random walk, both in the gauge analysis' matrix
    (:func:`gauge_matrix`).  Measured: on the tiny card in two segments a segment-2 cell
    left with 2, 1 or 0 AC stars solves with the same constraints as the full cell; on
    epsl7_tdcal at G < 15 seed 3 (28 cells of days 6 and 7 with one AC star) stopped with 23..25
    unexplained null directions while the walk was not in that matrix (docs/gauge.md,
    "Calibration in time segments").  Raises :class:`errors.UnderdeterminedError` naming the
    short cells."""
    _, stars = ccd_counts(lay, data, per_segment=True)  # (2, n_seg * n_ccd)
    for j, what in ((0, "AL"), (1, "AC")):
        if j == 1 and ac_cal_prior:
            continue
        n = stars[j].reshape(lay.n_seg, lay.n_ccd)
        bad = np.argwhere(n < 3)
        if len(bad):
            labels = [(s, c, *_ccd_label(lay, ccd_rows, c)) for s, c in bad[:4]]
            names = "; ".join(f"segment {s + 1} {fov} FoV row {row} AF{col + 1}: {n[s, c]}"
                              for s, c, fov, row, col in labels) + ("; ..." if len(bad) > 4 else "")
            raise errors.UnderdeterminedError(
                f"calibration block under-determined within a time segment: {len(bad)} of {n.size} (segment, CCD) "
                f"cells have fewer than 3 stars measured {what} in their segment "
                f"(stars in {names}); use longer segments (model.calibration_segment_days), a fainter magnitude limit "
                "or one segment")


def ccd_counts(lay: Layout, data: PlateData, per_segment: bool = False):
    """Measurements and distinct stars per calibration CCD and direction: two (2, n_ccd)
    integer arrays (row 0 AL, row 1 AC; CCDs in :meth:`plate.Layout.ccd_index` order),
    counting only what was measured (``data.observed``); a Sky Mapper row counts on its
    row's AF1 CCD, whose calibration it shares (with ``model.sm_calibration``, ``data.sm``
    set, on none: the SM CCD has its own).  ``per_segment``: per (time segment, CCD) cell,
    (2, n_seg * n_ccd) in :meth:`plate.Layout.cal_index`'s cell order."""
    src, observed = np.asarray(data.source), np.asarray(data.observed, bool)
    ccd = lay.ccd_index(data.fov, data.row, data.col)
    n_cells = lay.n_ccd
    if per_segment and data.segment is not None:
        ccd = np.asarray(data.segment) * lay.n_ccd + ccd
        n_cells = lay.n_seg * lay.n_ccd
    if data.sm is not None:  # model.sm_calibration: an SM row has its own calibration, not AF1's
        ccd = np.where(np.asarray(data.sm, bool), -1, ccd)
    n_obs = np.stack([np.bincount(ccd[observed[:, j] & (ccd >= 0)], minlength=n_cells) for j in (0, 1)])
    n_stars = np.stack([_distinct_per(ccd, src, observed[:, j], n_cells) for j in (0, 1)])
    return n_obs, n_stars


def _distinct_per(group, src, mask, n_groups: int) -> np.ndarray:
    """The number of distinct stars per group (frame or CCD) among the masked observations
    (one ``np.unique`` of (group, star) pairs, not one per group)."""
    group, src = np.asarray(group, np.int64), np.asarray(src, np.int64)
    keep = mask & (group >= 0) & (group < n_groups) & (src >= 0)
    base = int(np.max(src, initial=0)) + 1
    pairs = np.unique(group[keep] * base + src[keep])
    return np.bincount(pairs // base, minlength=n_groups)


# --- initialisation -----------------------------------------------------------------------


def reference_positions(src, frame, eta, zeta, eta_ref, observed, n_src: int, plate_coordinates: str = "gnomonic"):
    """Each observation's plate coordinates ``(x, y)`` and each star's reference position
    ``(X, Y)`` [rad]: the position of its observation in frame 0, or the mean over its
    observations where it has none there, per direction over the measured values only
    (``observed`` (obs, 2); a 1-D window's AC and a Sky Mapper row's AL are replaced by the
    star's mean measured value before projecting).  The start of the MAP
    (:func:`initial_guess`) and the reference of ``diffastro summary``."""
    src, frame, observed = np.asarray(src), np.asarray(frame), np.asarray(observed, bool)

    def filled(v, j):  # measured values, the star's mean measured value elsewhere
        v = np.asarray(v)
        mean = np.bincount(src, np.where(observed[:, j], v, 0.0), minlength=n_src) \
            / np.maximum(np.bincount(src, observed[:, j], minlength=n_src), 1)
        return np.where(observed[:, j], v, mean[src])

    eta, zeta = filled(eta, 0), filled(zeta, 1)
    if plate_coordinates == "field_angles":
        x, y = eta - np.asarray(eta_ref), zeta
    else:
        x, y = (np.asarray(a) for a in to_tangent(eta, zeta, eta_ref))
    ref = []
    for j, v in enumerate((x, y)):
        m = observed[:, j]
        mean = np.bincount(src[m], v[m], minlength=n_src) / np.maximum(np.bincount(src[m], minlength=n_src), 1)
        in0 = (frame == 0) & m
        mean[src[in0]] = v[in0]
        ref.append(mean)
    return x, y, ref[0], ref[1]


def initial_guess(lay: Layout, data: PlateData):
    """Data-only starting point: reference positions from the reference frame (or each
    star's mean), per-frame affine plates fitted to them, zero pm and calibration.

    Only measured values enter: a 1-D window's AC and a Sky Mapper row's AL (stand-ins,
    ``data.observed`` false) are replaced by the star's mean measured value before
    projecting, and each direction's means and plate fits use that direction's measured
    rows only (an SM row's AL stand-in, 0, in the AL plate fit put the start's AL plates
    of the SM frames far from any solution, where the forecast and the gauge analysis
    linearise: docs/gauge.md, "The gauge with 1-D faint windows")."""
    src, frame = np.asarray(data.source), np.asarray(data.frame)
    observed = np.asarray(data.observed, bool)
    S = lay.n_src
    x, y, X, Y = reference_positions(src, frame, data.eta, data.zeta, data.eta_ref, observed, S,
                                     lay.plate_coordinates)
    theta_s = np.zeros((S, lay.ns))
    theta_s[:, 0], theta_s[:, 1] = X, Y
    plates = np.tile(np.array([1.0, 0, 0, 0, 1, 0]), (lay.n_frame, 1))
    if lay.n_plate_coef > 6:
        plates = np.pad(plates, ((0, 0), (0, lay.n_plate_coef - 6)))
    for j, target in ((0, X), (1, Y)):
        fitted, ok = _affine_fits(frame, x, y, target[src], observed[:, j], lay.n_frame)
        plates[ok, 3 * j:3 * j + 3] = fitted[ok]
    theta_g = np.concatenate([plates[1:].reshape(-1), np.zeros(lay.n_cal)])
    return jnp.asarray(theta_s), jnp.asarray(theta_g)


def _affine_fits(frame, x, y, t, mask, n_frame: int):
    """Least-squares ``t ~ p0 x + p1 y + p2`` per frame over the masked rows, every frame at
    once (a Python loop of ``lstsq`` was 0.4 s of a warm 7-day MAP): the normal equations of
    the rows centred and scaled per frame (so their condition is the geometry's, not that of
    columns of ~1e-3 rad against 1), solved 2 x 2 per frame.  Returns (n_frame, 3) and
    whether each frame had the 3 rows a fit needs."""
    f = frame[mask]
    cnt = np.bincount(f, minlength=n_frame)

    def mean(v):
        return np.bincount(f, v, minlength=n_frame) / np.maximum(cnt, 1)

    mx, my, mt = mean(x[mask]), mean(y[mask]), mean(t[mask])
    u, v, w = x[mask] - mx[f], y[mask] - my[f], t[mask] - mt[f]
    sx, sy = (np.where(s > 0, s, 1.0) for s in (np.sqrt(mean(u * u)), np.sqrt(mean(v * v))))
    u, v = u / sx[f], v / sy[f]
    A = np.stack([mean(u * u), mean(u * v), mean(u * v), mean(v * v)], 1).reshape(n_frame, 2, 2)
    b = np.stack([mean(u * w), mean(v * w)], 1)[..., None]
    p = (np.linalg.pinv(A) @ b)[..., 0]  # pinv: a frame whose stars are collinear gets the minimum-norm fit
    a, c = p[:, 0] / sx, p[:, 1] / sy
    return np.stack([a, c, mt - a * mx - c * my], 1), cnt >= 3


# --- MAP ------------------------------------------------------------------------------------


NON_GAUSSIAN_PRIORS = (solver.FAMILY_CODE["student_t"], solver.FAMILY_CODE["laplace"])
"""Prior families whose IRLS curvature differs from their Fisher curvature."""

REFACTOR_UAS = 20.0
"""A factorisation of the normal equations serves chord steps and the Laplace covariance
while no prediction has moved by more than this [uas] since it was formed.  Measured: the
marginal variances from the factorisation at a point d uas (largest prediction change)
from the MAP differ from those at the MAP by ~1e-9 d relative, as the Jacobian changes
(7 days, N ~ 300: d = 15.5 gives sd 7.3e-9, at most 1.2e-6 uas, and d = 5.4e5 gives 3.5e-4;
the tiny card: d ~ 6 gives variances 6.2e-9, ``tests/test_solver.py``), so at 20 uas the
sd are kept to ~1e-8 relative, and a chord step contracts the error by ~1e-8.  The solve
is: one Gauss-Newton step from the data-only start, Gauss-Newton steps until a step is
this small, then chord steps, refactorising wherever a chord step fails to contract by 10
(N ~ 1000, 1 day: 1e7, 800, 2e-5 uas, three Gauss-Newton steps; 7 days: 9e7, 5e5, 15 uas
and one chord step of 2e-6 uas; 28 days: 3e8, 2e7, 2e5, 11 uas and a chord step).  It was
0.1 uas, which took one more factorisation at 7 and 28 days."""


ac_cal_by_prior = cards.ac_cal_by_prior  # the predicate lives with the card schema (the solver reads it too)


def _ac_cal_cells(lay: Layout) -> np.ndarray:
    """(G,) bool: the AC calibration coefficients in the global vector (the SM ones included)."""
    g = np.zeros(lay.n_global, bool)
    if lay.calibration:
        g[lay.n_plate + lay.n_cal_one:] = True
    return g


def _ac_walk_pairs(lay: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a, b) within the calibration block: the same AF AC coefficient in
    consecutive time segments (``priors.cal_walk``'s AC half; the block's order is direction,
    segment, CCD, degree: :meth:`plate.Layout.cal_index`)."""
    m = lay.n_ccd * 3
    a = (lay.n_cal_one + np.arange(lay.n_seg - 1)[:, None] * m + np.arange(m)[None]).reshape(-1)
    return a, a + m


def gauge_matrix(lay: Layout, nm_lik, theta_s, prior, order: str = elimination.STARS, ac_cal: bool = False):
    """The normal equations the gauge analysis reads: the likelihood's (at the data-only
    start), plus the parallax prior's curvature when parallaxes are fitted (within a day
    parallax is degenerate with proper motion star by star: it is regularised by its prior,
    not by a gauge constraint, docs/gauge.md), and with ``ac_cal`` (:func:`ac_cal_by_prior`)
    the AC calibration prior's curvature, for the same reason: the first segment's
    ``priors.cal`` and, with time segments, the AC half of the random walk between them
    (``priors.cal_walk``, block-tridiagonal over the segments), which is what regularises a
    later segment's AC calibration as ``priors.cal`` does the first's."""
    if not lay.parallax and not (ac_cal and lay.calibration):
        return nm_lik
    curv = jnp.zeros((lay.n_src, lay.ns))
    if lay.parallax:
        _, _, curv, _ = solver.prior_terms(theta_s, prior.kind_s, prior.loc_s, prior.scale_s, prior.df_s)
        curv = curv.at[:, : lay.ns - 1].set(0.0)
    curv_g = jnp.zeros(lay.n_global)
    if ac_cal and lay.calibration:
        _, _, cg, _ = solver.prior_terms(prior.loc_g, prior.kind_g, prior.loc_g, prior.scale_g, prior.df_g)
        curv_g = jnp.where(jnp.asarray(_ac_cal_cells(lay)), cg, 0.0)
    ce, cr = elimination.split(lay, order, curv, curv_g)
    d = np.arange(cr.shape[0])  # one scatter-add into the (large) global block: its diagonal,
    rows, cols, vals = d, d, cr
    if ac_cal and lay.calibration and lay.n_seg > 1:  # and the walk (the calibration block trails in both orders)
        a, b = (len(d) - lay.n_cal + i for i in _ac_walk_pairs(lay))
        w = jnp.full(len(a), prior.walk_prec)
        rows, cols, vals = np.concatenate([d, a, b, a, b]), np.concatenate([d, a, b, b, a]), \
            jnp.concatenate([cr, w, w, -w, -w])
    return nm_lik._replace(D=nm_lik.D + ce[:, :, None] * jnp.eye(nm_lik.D.shape[-1])[None],
                           Gg=nm_lik.Gg.at[rows, cols].add(vals))


def problem(tree: xr.DataTree, card: dict):
    """The plate problem of an observation tree under a card: (layout, data, index), after
    :func:`check_determined` (an :class:`errors.UnderdeterminedError` if it is not)."""
    lay = layout_from(tree, card)
    data = data_from(tree, card)
    check_determined(lay, data, np.asarray(tree["constant_data"]["source_id"].values),
                     tree["constant_data"]["ccd_row"].values, ac_cal_prior=ac_cal_by_prior(card))
    return lay, data, solver.build_index(lay, data)


def check_memory(tree: xr.DataTree, card: dict, n_draws: int = 0) -> None:
    """Refuse (:class:`errors.ResourceError`, with the estimate) a MAP fit, and with
    ``n_draws`` its fit file with that many Laplace draws, that would not fit in this
    machine's memory (:mod:`diffastro_bayes.memory`), before anything is allocated."""
    lay = layout_from(tree, card)
    order = elimination.choose(lay, card["solver"]["elimination"])
    dense = None if order == elimination.STARS else (lay.n_src * lay.ns + lay.n_cal, lay.n_plate)
    memory.check(memory.estimate_map(lay.n_src, lay.n_frame, lay.n_global, n_draws,
                                     n_obs=tree["observed_data"].sizes["obs"], n_params_star=lay.ns, dense=dense))


def solve_map(tree: xr.DataTree, card: dict | None = None, *, progress: bool = False) -> MapResult:
    """MAP of the plate model and its Laplace covariance, for an observation DataTree."""
    card = card if card is not None else recorded_card(tree)
    check_memory(tree, card)
    lay, data, idx = problem(tree, card)
    prior = solver.prior_vectors(card, lay)
    theta_s, theta_g = initial_guess(lay, data)
    t_df = cards.likelihood_df(card)
    # Gaussian likelihood, normal/flat priors: the Gauss-Newton matrix is the Fisher matrix
    gaussian = t_df is None and not bool(np.any(np.isin(np.asarray(prior.kind_s), NON_GAUSSIAN_PRIORS))) \
        and not bool(np.any(np.isin(np.asarray(prior.kind_g), NON_GAUSSIAN_PRIORS)))
    order = elimination.choose(lay, card["solver"]["elimination"])
    r, Js, Jg = solver.linearize(lay, theta_s, theta_g, data, idx)
    nm_lik = solver.assemble_jit(lay, r, Js, Jg, idx, jnp.ones_like(r), order=order)
    red0 = solver.reduce_stars(gauge_matrix(lay, nm_lik, theta_s, prior, order, ac_cal_by_prior(card)))
    if gaussian:  # the first step's reduction, dispatched now: XLA computes it while the gauge analysis runs
        nm = solver.add_prior(nm_lik, theta_s, theta_g, prior, False, lay, order)
        red_post = solver.reduce_stars(nm)
    cons, analysis = gauge.analyse(lay, card, red0, np.asarray(theta_s[:, 0]), np.asarray(theta_s[:, 1]),
                                   order=order)
    ca = cons.arrays()
    cp = elimination.split_constraints(lay, order, ca)  # in the elimination order's layout
    tol = card["solver"]["tol_uas"] * C.UAS2RAD
    converged, step, before = False, np.inf, np.inf
    moved = np.inf  # largest prediction change since the last factorisation (sum of steps) [rad]
    it = 0
    bar = _progress(progress, card["solver"]["max_iter"], "Gauss-Newton")
    for it in range(1, card["solver"]["max_iter"] + 1):
        if gaussian and it == 1:
            # a Gauss-Newton step from the gauge analysis' linearisation
            fac, norm = solver.factorize_reduced(red_post, cp)
            theta_s, theta_g, new = solver.step_with(lay, theta_s, theta_g, data, idx, ca, fac, norm, Js, Jg,
                                                     nm.gs, nm.gg, order)
            moved = 0.0
        elif gaussian and moved <= REFACTOR_UAS * C.UAS2RAD and step <= 0.1 * before:
            # chord step: exact gradient, the last factorisation (still valid: see REFACTOR_UAS)
            theta_s, theta_g, new = solver.chord_step(lay, theta_s, theta_g, data, idx, prior, ca, fac, norm, order)
        else:  # Gauss-Newton (IRLS for Student-t / Laplace terms) step, refactorising here
            theta_s, theta_g, new, fac, norm = solver.gn_step_factor(lay, theta_s, theta_g, data, idx, prior, ca,
                                                                        t_df=t_df, order=order)
            moved = 0.0
        before, step = step, float(new)
        moved += step
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"step {step / C.UAS2RAD:.2e} µas")  # the last Gauss-Newton step
        if not np.isfinite(step):
            raise errors.UnderdeterminedError(
                "the normal equations are singular: some parameter block is not determined by the data "
                "(check the gauge mode and the number of stars per CCD)")
        if step < tol:
            converged = True
            break
    if bar is not None:
        bar.close()
    if not converged:
        warnings.warn(f"Gauss-Newton did not reach {card['solver']['tol_uas']} uas in {it} iterations "
                      f"(last step {step / C.UAS2RAD:.3g} µas)", RuntimeWarning, stacklevel=2)
    # the Laplace covariance needs the Fisher matrix (with the priors) at the MAP: for a
    # Gaussian fit the last factorisation is that matrix if no prediction has moved by
    # more than REFACTOR_UAS since; else (and for IRLS weights) it is formed at the MAP
    if not (gaussian and converged and moved <= REFACTOR_UAS * C.UAS2RAD):
        nm = solver.normal_at(lay, theta_s, theta_g, data, idx, prior, t_df=t_df, fisher=True, with_prior=True,
                              order=order)
        fac, _ = solver.factorize(nm, cp)
    _check_rank(fac, lay, cons, order)
    if order == elimination.STARS:
        cov_s, cov_g = solver.covariance(fac, lay.n_global)
        var_g = jnp.diagonal(cov_g)
    else:  # nothing G x G: the marginal variances of the globals only
        (cov_s, var_g), cov_g = solver.marginals(fac, lay, order), None
    return MapResult(lay, data, idx, prior, cons, theta_s, theta_g, cov_s, cov_g, it, converged,
                     step / C.UAS2RAD, t_df, card, analysis, order, var_g, fac)


def _check_rank(fac: solver.Factor, lay: Layout, cons: solver.Constraints, order: str = elimination.STARS) -> None:
    """The constrained system must be non-singular; name the block of any null vector."""
    piv = np.abs(np.diag(np.asarray(fac.lu[0])))
    if np.all(np.isfinite(piv)) and piv.min() > 1e-10 * piv.max():
        return  # LU pivots show a well-conditioned system; else look closer
    R = np.asarray(fac.R)
    ev = np.linalg.eigvalsh(0.5 * (R + R.T))
    sv = np.sort(np.abs(ev))[::-1]
    if sv[-1] > 1e-11 * sv[0]:
        return
    w, vecs = np.linalg.eigh(0.5 * (R + R.T))
    v = np.abs(vecs[: lay.n_global, int(np.argmin(np.abs(w)))])
    k = int(np.argmax(v))
    if order != elimination.STARS:
        what = "star parameters" if k < lay.n_src * lay.ns else "calibration coefficients"
    elif k < lay.n_plate:
        what = f"plate constants of frame {k // lay.n_plate_coef + 1}"
    else:
        what = "calibration coefficients"
    raise errors.UnderdeterminedError(
        f"the constrained normal equations are singular (condition {sv[0] / max(sv[-1], 1e-300):.1e}); the null "
        f"direction lives mostly in the {what}")


def _progress(enabled, total, desc):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, leave=False)


def recorded_card(tree: xr.DataTree) -> dict:
    """The card recorded in a simulation or fit file."""
    text = tree.attrs.get("card")
    if not text:
        raise errors.CardError("the file records no card: pass one with --card")
    return cards.loads(text)


# --- draws and truth in the gauge --------------------------------------------------------------


def laplace_draws(res: MapResult, n_draws: int, seed: int = 0) -> dict:
    """Draws from the constrained Laplace approximation (named arrays, leading dim draw),
    through the factorisation of ``res`` (``MapResult.fac``: the one ``cov_s`` and ``var_g``
    came from, so the draws' covariance is the reported Laplace covariance).

    The standard normals come from ``numpy.random.default_rng(seed)`` (per chunk of 50
    draws: the observations', the stars', the globals'), so the same seed gives the same
    draws."""
    lay = res.layout
    r, Js, Jg = solver.linearize(lay, res.theta_s, res.theta_g, res.data, res.index)
    wf = np.ones(r.shape) if res.t_df is None else solver.obs_weights(r, res.t_df)[1]
    cs_f, cg_f = _fisher_curvatures(res.theta_s, res.theta_g, res.prior)
    fac = res.fac  # the factorisation the Laplace covariance came from: draws with exactly its covariance
    if fac is None:  # a MapResult made by hand
        nm = solver.normal_at(lay, res.theta_s, res.theta_g, res.data, res.index, res.prior, t_df=res.t_df,
                              order=res.order)
        fac, _ = solver.factorize(nm, elimination.split_constraints(lay, res.order, res.constraints.arrays()))
    rng = np.random.default_rng(seed)
    O, (S, ns), G = Js.shape[0], res.theta_s.shape, res.theta_g.shape[0]
    xs, xg = [], []
    chunk = 50
    for start in range(0, n_draws, chunk):
        m = min(chunk, n_draws - start)
        z = (rng.standard_normal((O, 2, m)), rng.standard_normal((S, ns, m)), rng.standard_normal((G, m)))
        if lay.n_seg > 1:  # the walk prior's share of H: drawn after the others (one-segment draws unchanged)
            z = (*z, rng.standard_normal((2, lay.n_seg - 1, lay.n_ccd * 3, m)))
        a, b = solver.perturbation_draws(z, lay, Js, Jg, res.index, wf, cs_f, cg_f, fac, order=res.order,
                                         walk_prec=res.prior.walk_prec)
        xs.append(np.moveaxis(np.asarray(a), -1, 0))
        xg.append(np.moveaxis(np.asarray(b), -1, 0))
    return _unpack_draws(lay, np.concatenate(xs) + np.asarray(res.theta_s)[None],
                         np.concatenate(xg) + np.asarray(res.theta_g)[None])


def truth_vectors(truth: xr.Dataset, lay: Layout, data: PlateData | None = None):
    """The simulator's truth packed in the plate model's layout.  A time-dependent true
    calibration (``cal_al_frame``, ``cal_ac_frame``) enters as its mean over each model
    segment's observations (``data``), or over all of them for one segment."""
    p = {k: np.asarray(truth[k].values) for k in ("eta0", "zeta0", "pm_eta", "pm_zeta", "parallax", "cal_al", "cal_ac")}
    if lay.n_sm_cells:  # the SM AC calibration: the truth's own, or (truth without one) its row's AF1 one
        p["cal_sm"] = np.asarray(truth["cal_sm"].values) if "cal_sm" in truth else p["cal_ac"][:, :, 0, :]
    if "cal_al_frame" in truth and data is not None:
        frame = np.asarray(data.frame)
        seg = np.asarray(data.segment) if data.segment is not None else np.zeros_like(frame)
        for k in ("cal_al", "cal_ac"):
            per_frame = np.asarray(truth[f"{k}_frame"].values)
            mean = np.stack([per_frame[frame[seg == s]].mean(axis=0) for s in range(lay.n_seg)])
            p[k] = mean if lay.n_seg > 1 else mean[0]
    elif lay.n_seg > 1:
        p["cal_al"], p["cal_ac"] = (np.broadcast_to(p[k], lay.cal_shape) for k in ("cal_al", "cal_ac"))
    if lay.quadratic:
        p["plate"] = np.asarray(truth["plate_quadfit_linear"].values)
        p["plate_quad"] = np.asarray(truth["plate_quad"].values)
    else:
        p["plate"] = np.asarray(truth["plate"].values)
    if not lay.pm:
        p["pm_eta"] = p["pm_eta"] * 0
        p["pm_zeta"] = p["pm_zeta"] * 0
    return _pack(lay, p)


def truth_in_gauge(res: MapResult, truth: xr.Dataset, n_iter: int = 6) -> dict:
    """The truth expressed in the fit's gauge.

    The point on the gauge-constraint surface that predicts exactly what the truth
    predicts: a constrained Gauss-Newton fit of the plate model to the truth's own
    noise-free predictions, started at the truth.  Along exactly null directions this
    changes no prediction; along the nearly null ones it is the closest equivalent point
    in the metric of the fit's curvature:

    * ``all_2d`` (and a flat ``priors.cal``): flat priors, the data's weights alone (the
      earlier model's convention; parallax keeps its prior, not a gauge mode);
    * otherwise (:func:`ac_cal_by_prior`, the default ``"gaia"``): every prior of the fit,
      centred at the truth (the calibration random walk between time segments at the truth's
      segment differences), so the metric is the posterior precision ``H = J^T W J + P``.
      Then ``estimate - truth_in_gauge = K (J^T W e - P theta_true)`` with ``K`` the
      constrained inverse of ``H``, whose covariance over the noise ``e`` and a truth drawn
      from the prior is ``K H K = K``, the fit's constrained Laplace covariance: the z-scores
      are calibrated on every direction the priors regularise, weakly seen or not
      (docs/gauge.md, "The gauge with 1-D faint windows")."""
    lay = res.layout
    ts, tg = truth_vectors(truth, lay, res.data)
    if len(res.constraints.names) == 0:
        return _unpack(lay, ts, tg)
    pe, pz = _predict(_unpack(lay, ts, tg), res.data, coords=lay.plate_coordinates)
    data_t = res.data._replace(eta=pe, zeta=pz)
    kind_s, kind_g = np.asarray(res.prior.kind_s), np.asarray(res.prior.kind_g)
    keep = np.zeros(lay.ns, bool)  # parallax is regularised by its prior (not a gauge mode), at the prior's mean
    keep[lay.ns - 1] = lay.parallax
    order = getattr(res, "order", elimination.STARS)
    cal_shift = None  # the random walk's gradient about the truth's segment differences (it has no location of its own)
    if ac_cal_by_prior(res.card):  # the posterior-precision metric: every prior, centred at the truth
        loc_s = np.where(keep[None], np.asarray(res.prior.loc_s), np.asarray(ts))
        metric = res.prior._replace(loc_s=loc_s, loc_g=np.asarray(tg))
        if lay.n_seg > 1:  # the random walk too, centred at the truth's segment differences
            cal_shift = -solver.walk_terms(lay, tg[lay.n_plate:], res.prior.walk_prec)[0]
    else:  # flat priors, except for parallax
        metric = res.prior._replace(kind_s=np.where(keep[None], kind_s, 0).astype(kind_s.dtype),
                                    kind_g=np.zeros_like(kind_g), walk_prec=0.0 * np.asarray(res.prior.walk_prec))
    cons = res.constraints.arrays()
    for _ in range(n_iter):
        ts, tg, step = solver.gn_step(lay, ts, tg, data_t, res.index, metric, cons, order=order, cal_shift=cal_shift)
        if float(step) < 1e-4 * C.UAS2RAD:
            break
    return _unpack(lay, ts, tg)


# --- the fit DataTree ------------------------------------------------------------------------------


def _dims(name, lay):
    if name in ("eta0", "zeta0", "pm_eta", "pm_zeta", "parallax"):
        return ("source",)
    if name == "plate":
        return ("frame", "plate_coeff")
    if name == "plate_quad":
        return ("frame", "quad_coeff")
    if name == "cal_sm":  # fov: the strip (SM1 preceding, SM2 following)
        return ("fov", "ccd_row", "degree")
    return ("segment",) * (lay.n_seg > 1) + ("fov", "ccd_row", "ccd_col", "degree")


def _coords(tree, lay):
    cd = tree["constant_data"]
    return {"source": cd["source"].variable.copy(), "frame": cd["frame"].values, "plate_coeff": PLATE_COEFFS,
            "quad_coeff": QUAD_COEFFS, "fov": cd["fov"].values, "ccd_row": cd["ccd_row"].values,
            "ccd_col": cd["ccd_col"].values, "degree": cd["degree"].values, "segment": np.arange(lay.n_seg)}


def segment_group(tree: xr.DataTree, card: dict) -> dict:
    """The calibration time segments as ``constant_data`` variables: each frame's
    ``frame_segment`` and each segment's first and last frame epoch (empty with one segment)."""
    days = card["model"]["calibration_segment_days"]
    t = tree["constant_data"]["frame_t"].values
    if not card["model"]["calibration"] or frame_segments(t, days).max() == 0:
        return {}
    start, end = segment_bounds(t, days)
    return {"frame_segment": xr.Variable("frame", frame_segments(t, days), {"units": "1"}),
            "segment_start": xr.Variable("segment", start, {"units": "d", "long_name": "first frame epoch"}),
            "segment_end": xr.Variable("segment", end, {"units": "d", "long_name": "last frame epoch"})}


def params_dataset(p: dict, lay: Layout, coords: dict, lead: tuple = (), attrs=None) -> xr.Dataset:
    vars_ = {}
    for k, v in p.items():
        dims = lead + _dims(k, lay)
        vars_[k] = xr.Variable(dims, np.asarray(v), attrs=dict(PLATE_ATTRS) if k == "plate" else {"units": UNITS[k]})
    used = {d for v in vars_.values() for d in v.dims}
    c = {k: v for k, v in coords.items() if k in used}
    for d in lead:
        n = vars_[next(iter(vars_))].sizes[d]
        c[d] = np.arange(n)
    return xr.Dataset(vars_, coords=c, attrs=attrs or {})


def fit_tree(tree: xr.DataTree, res: MapResult, *, n_draws: int | None = None, seed: int = 0) -> xr.DataTree:
    """The fit file: posterior (``n_draws`` Laplace draws, default the card's
    ``solver.n_draws``, on chain 0), log_likelihood (pointwise) and log_prior (per latent
    block) for every one of those draws (same chain and draw coordinates as the
    posterior, so ``arviz.psense_summary`` works on the file as it is; the draws are
    independent, so fewer ``n_draws`` is what thinning would be: the log likelihood takes
    ``n_draws x 2 n_obs x 8`` bytes, 66 MB for the default card's ~20500 observations at
    its default 200 draws), point_estimate, laplace_sd, residuals, observed_data and constant_data
    copied through, truth in the fit's gauge."""
    lay = res.layout
    coords = _coords(tree, lay)
    n_draws = n_draws or res.card["solver"]["n_draws"]
    check_memory(tree, res.card, n_draws)
    draws = laplace_draws(res, n_draws, seed)
    post = params_dataset({k: np.asarray(v)[None] for k, v in draws.items()}, lay, coords, ("chain", "draw"))
    gauge_desc = gauge.description(res.constraints)
    attrs = {"method": "map", "inference_library": "diffastro_bayes structured Gauss-Newton + Laplace",
             "gauge_mode": res.card["gauge"]["mode"], "gauge_constraints": gauge_desc,
             "n_iter": res.n_iter, "converged": int(res.converged), "last_step_uas": res.last_step_uas,
             "likelihood": res.card["model"]["likelihood"]}
    post.attrs.update(attrs)
    point = params_dataset(res.params, lay, coords, attrs=attrs)
    sd = params_dataset(res.sd(), lay, coords)
    re, rz = _residuals(res.params, res.data, coords=lay.plate_coordinates)
    resid = xr.Dataset({"eta": xr.Variable("obs", np.asarray(re), {"units": "rad", "long_name": "observed - fitted"}),
                        "zeta": xr.Variable("obs", np.asarray(rz), {"units": "rad", "long_name": "observed - fitted"})},
                       coords={"obs": tree["observed_data"]["obs"].values})
    truth = None
    if "truth" in tree.children:  # (a MAP fit imports no NumPyro: importing it changes JAX's tracing
        # context, so that every solver program would be traced again)
        truth = params_dataset(truth_in_gauge(res, tree["truth"].to_dataset()), lay, coords,
                               attrs={"gauge": gauge_desc})
    from diffastro_bayes.infer.log_density import log_groups  # no NumPyro

    # log_prior and pointwise log_likelihood for every posterior draw (same chain, draw coordinates)
    log_lik, log_prior = log_groups({k: np.asarray(v)[None] for k, v in draws.items()}, lay, res.prior, res.data,
                                    res.t_df, tree["observed_data"]["obs"].values,
                                    chain=post.chain.values, draw=post.draw.values)
    groups = {"/": xr.Dataset(attrs={**{k: v for k, v in tree.attrs.items()}, "card": cards.dumps(res.card),
                                     "fit_method": "map", "package_version": __version__, KIND_ATTR: "map_fit"}),
              "posterior": post, "log_likelihood": log_lik, "log_prior": log_prior,
              "point_estimate": point, "laplace_sd": sd, "residuals": resid,
              "observed_data": tree["observed_data"].to_dataset(),
              "constant_data": tree["constant_data"].to_dataset().assign(segment_group(tree, res.card))}
    if truth is not None:
        groups["truth"] = truth
        if "effects" in tree["truth"].children:
            groups["truth/effects"] = tree["truth/effects"].to_dataset()
    return xr.DataTree.from_dict(groups)
