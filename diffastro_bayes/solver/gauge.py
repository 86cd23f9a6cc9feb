"""The gauge of differential astrometry: what the data cannot see, and how it is fixed.

Differential (overlapping-frame) astrometry measures positions relative to the frames,
whose plate constants are free.  Some parameter combinations change no prediction
(exactly, or to below 1e-3 micro-arcsecond for any realistic parameter values) and
must be fixed by a convention.  Measured on the default card (see
``tests/test_gauge.py``, ``docs/gauge.md``) they are, per field of view ``f`` and AF
column ``n`` (absorbed by the plate constants of every frame of that column and FoV,
and for the reference frame's own column by the reference positions):

====================  ===============================================  ==========================
direction             physical meaning                                 constraint (default gauge)
====================  ===============================================  ==========================
AL offset  (f, n)     common AL shift of all CCDs of a column          sum_rows cal_al[f,:,n,0] = 0
AL zeta-slope (f, n)  AL shift linear in zeta across the column        sum_rows (u_r c0 + c1/2) = 0
AC offset  (f, n)     common AC shift of the column                    sum_rows cal_ac[f,:,n,0] = 0
AC zeta-slope (f, n)  AC scale across the column                       sum_rows (u_r c0 + c1/2) = 0
AL/AC zeta^2 (f, n)   curvature across the column (quadratic plates)   sum_rows (...)  = 0
proper-motion field   mean pm and its gradients (6): frame drift       sum_j pm_j (1, u_j, v_j) = 0
  (quadratic plates)  + its second derivatives (6)                     sum_j pm_j (u^2, uv, v^2) = 0
====================  ===============================================  ==========================

parallax field (3)    mean parallax and its gradients (model.parallax)  sum_j plx_j (1, u_j, v_j) = 0

With ``model.parallax`` the parallax factor of every star of the field is nearly the
same (it varies over the 0.5 deg field by ~1e-2 of itself, linearly to ~1e-4), so a
common parallax shift, or one linear in position, moves every star of a frame alike
and the plates absorb it (offsets c, f; a, b, d, e), at any baseline: differential
astrometry measures parallaxes relative to the field's mean (and its gradient), as it
measures proper motions.  Within a few days the parallax is also nearly degenerate star
by star with position and proper motion (the parallax factor changes almost linearly in
time): that lies in the star blocks, so the analysed matrix includes the parallax prior
(``fit.gauge_matrix``), which also regularises the 3 field modes; they are therefore
not searched for but always fixed, by :func:`parallax_rows` (that they are null
directions of the likelihood, and that each constraint is needed, is tested on a
multi-day card, ``tests/test_parallax.py``; docs/gauge.md, "Parallax").

``u_r`` is the row's offset from the centre of the calibrated rows in units of the row
pitch; ``(u_j, v_j)`` are the stars' positions in the reference frame (from the data,
in units of 0.1 deg).  The slope modes are exactly null up to a second-order coupling
with the AC calibration itself (``slope x C_AC`` ~ 1e-6 of the field), the offset
modes are exactly null, the pm modes are null up to ``pm x gradient x dt^2``.
The constraints fix each mode by a zero-sum convention, never by fixing a coefficient
the data can see: calibration is relative to the mean of each column, proper motions
are relative to the mean motion (and its linear gradient) of the field's stars.

With ``gauge.mode = "prior"`` no constraint is applied and the priors alone make the
posterior proper (prior-only regularisation; slow to sample, for comparison).
"""

from __future__ import annotations

import logging

import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

from diffastro_bayes.errors import UnderdeterminedError
from diffastro_bayes.plate import Layout
from diffastro_bayes.solver.normal_equations import Constraints, Reduced, reduce_stars
from diffastro_bayes.solver.order import STARS, split_rows

logger = logging.getLogger(__name__)

POS_UNIT = np.radians(0.1)  # positions in the pm constraints are in units of 0.1 deg


NULL_THRESHOLD = 1e-5
"""Relative eigenvalue (Jacobi-scaled Schur complement) below which a direction counts as
unseen by the data.  Measured on the default card: 96 eigenvalues lie below 3e-6 (77 of
them below 3e-11), the next is 1.1e-3; see docs/gauge.md."""


NULL_THRESHOLD_SEGMENTED = 1e-7
"""The same for a calibration in time segments (``model.calibration_segment_days``): each
segment's copy of a one-segment gauge mode is exactly null (relative eigenvalue <= 7e-10 on
a two-segment tiny card), but the differences between segments of some of them (the
row-common modes of degrees 1, 2) are weakly seen (2.6e-6 .. 5e-5, then a gap to 3e-2):
they are left to the data and the random-walk prior (docs/gauge.md)."""


SINGULAR_RCOND = 1e-9
"""LAPACK's reciprocal condition estimate of ``Sc + X X^T`` below which a null direction is
taken to lie outside every candidate constraint (:func:`null_space` then falls back to the
dense decomposition and the fit stops with UnderdeterminedError).  Measured: ~1e-4 on the
default card with all candidates, ~1e-16 without the proper-motion candidates."""


def candidate_rows(lay: Layout, pos_eta: np.ndarray, pos_zeta: np.ndarray):
    """Physically named candidate gauge constraints, in order of preference.

    Returns names, star rows (K, src, ns) and global rows (K, G)."""
    S, ns, G = lay.n_src, lay.ns, lay.n_global
    names, rows_s, rows_g = [], [], []

    def add(name, cs=None, cg=None):
        names.append(name)
        rows_s.append(np.zeros((S, ns)) if cs is None else cs)
        rows_g.append(np.zeros(G) if cg is None else cg)

    if lay.pm:
        u, v = pos_eta / POS_UNIT, pos_zeta / POS_UNIT
        field = [("mean", np.ones(S)), ("d/d eta0", u), ("d/d zeta0", v)]
        if lay.quadratic:  # quadratic plate terms drifting in time absorb a quadratic pm field
            field += [("d2/d eta0^2", u * u), ("d2/d eta0 d zeta0", u * v), ("d2/d zeta0^2", v * v)]
        for comp, k in (("eta", 2), ("zeta", 3)):
            for label, w in field:
                cs = np.zeros((S, ns))
                cs[:, k] = w / S
                add(f"pm_{comp} {label}", cs=cs)
    p_names, p_cs, _ = parallax_rows(lay, pos_eta, pos_zeta)
    for name, cs in zip(p_names, p_cs):
        add(name, cs=cs)
    if lay.calibration:
        ur = np.arange(lay.n_rows) - 0.5 * (lay.n_rows - 1)
        modes = [("offset", np.stack([np.ones_like(ur), 0 * ur, 0 * ur], 1)),
                 ("zeta-slope", np.stack([ur, 0.5 + 0 * ur, 0 * ur], 1))]
        if lay.quadratic:
            modes.append(("zeta^2", np.stack([ur**2 + 1.0 / 12.0, ur, 1.0 / 6.0 + 0 * ur], 1)))
        fov_name = ("preceding", "following")

        def base(d, f, r, n, s):
            return int(lay.cal_index(d, f, r, n, segment=s))

        # every calibration time segment has its own copies (each is absorbed by the plates of
        # its own frames); with one segment the names are today's
        segs = [(s, f" segment {s + 1}" if lay.n_seg > 1 else "") for s in range(lay.n_seg)]
        for s, tag in segs:
            for d, direction in enumerate(("al", "ac")):
                for f in range(2):
                    for n in range(lay.n_cols):
                        for label, mvec in modes:
                            cg = np.zeros(G)
                            for r in range(lay.n_rows):
                                cg[base(d, f, r, n, s) : base(d, f, r, n, s) + 3] = mvec[r]
                            add(f"cal_{direction} column {label} {fov_name[f]} AF{n + 1}{tag}", cg=cg)
        for s, tag in segs:
            for d, direction in enumerate(("al", "ac")):
                for k in range(3):
                    for r in range(lay.n_rows):
                        cg = np.zeros(G)
                        for f in range(2):
                            for n in range(lay.n_cols):
                                cg[base(d, f, r, n, s) + k] = 1.0
                        add(f"cal_{direction} row-common degree {k} row {r + 1}{tag}", cg=cg)
    K = len(names)
    Cs = np.stack(rows_s) if K else np.zeros((0, S, ns))
    Cg = np.stack(rows_g) if K else np.zeros((0, G))
    return names, Cs, Cg


def parallax_rows(lay: Layout, pos_eta: np.ndarray, pos_zeta: np.ndarray):
    """The parallax-field constraints ``sum_j plx_j (1, u_j, v_j) / S = 0`` (names, star rows
    (3, src, ns), global rows (3, G)), or none without ``model.parallax``: a parallax field
    linear in position moves every star of a frame alike and the plates absorb it (offsets
    c, f; a, b, d, e), at any baseline.  Candidates (:func:`candidate_rows`) that
    :func:`analyse` always applies."""
    S, ns, G = lay.n_src, lay.ns, lay.n_global
    if not lay.parallax:
        return [], np.zeros((0, S, ns)), np.zeros((0, G))
    u, v = pos_eta / POS_UNIT, pos_zeta / POS_UNIT
    Cs = np.zeros((3, S, ns))
    for k, w in enumerate((np.ones(S), u, v)):
        Cs[k, :, ns - 1] = w / S
    return ["parallax mean", "parallax d/d eta0", "parallax d/d zeta0"], Cs, np.zeros((3, G))


def _effective_rows(red, Cs, Cg):
    """The candidate constraints restricted to the solutions of the star equations,
    in the Jacobi-scaled global coordinates: a direction ``g`` of the globals with the
    star part ``s = -Dt^-1 Bt g`` satisfies candidate ``k`` iff ``X[:, k] @ g = 0``.
    Returns X (G, K) with unit columns (zero where a candidate has no such part)."""
    ds, dg, Linv, W = (np.asarray(a) for a in (red.ds, red.dg, red.Linv, red.W))
    S, ns, G = W.shape
    Cs_t, Cg_t = Cs * ds[None], Cg * dg[None]
    Wc = np.einsum("sij,ksj->sik", Linv, Cs_t).reshape(S * ns, -1)  # (S ns, K)
    X = Cg_t.T - W.reshape(S * ns, G).T @ Wc
    nx = np.linalg.norm(X, axis=0)
    return X / np.where(nx > 0, nx, 1.0)[None]


RITZ_WINDOW = 0.5
"""The Rayleigh-Ritz step of :func:`null_space` runs on the eigenvectors ``a`` of
``P = X^T M^-1 X`` with eigenvalue ``p > RITZ_WINDOW``: a null vector ``n`` of ``Sc`` has
``P X^T n = X^T n`` (``p = 1``); a direction in the span of the eigenvectors with
``p <= 1/2`` has a Rayleigh quotient of at least ``lambda_min(M) / 2`` (``||M^-1 X a||^2 <=
|Z a|^2 / lambda_min(M)``).  That the window loses nothing is tested against the dense
decomposition (``tests/test_gauge.py``, ``tests/test_tdcal.py``)."""


def null_space(nm, Cs, Cg, threshold: float = NULL_THRESHOLD, lazy: bool = False):
    """Near-null directions of the unconstrained problem, in Jacobi-scaled coordinates,
    found in the subspace the candidate constraints ``Cs`` (K, src, ns), ``Cg`` (K, G) fix.

    Returns (relative Ritz values of the candidate subspace, ascending; null vectors
    (n_null, src, ns), (n_null, G); the scalings ds, dg).  Every null direction has a
    global part (a pure star-parameter change always changes that star's predictions),
    so it is a null vector g of the scaled Schur complement ``Sc`` with star part
    ``s = -D^-1 B g``.  No eigen-decomposition of ``Sc``: with ``X`` the candidates
    restricted to those solutions (:func:`_effective_rows`), ``M = Sc + X X^T`` is
    positive definite iff the candidates fix every null direction, and then every null
    vector ``n`` lies in ``range(M^-1 X)`` (``M n = X X^T n``).  So one Cholesky
    factorisation ``M = L L^T`` (and LAPACK's condition estimate, the definiteness check),
    one triangular solve ``Z = L^-1 X`` with the ``K`` candidates, the eigenvectors ``a`` of
    the small ``P = Z^T Z = X^T M^-1 X`` (a null vector has ``X^T n`` as an eigenvector
    with eigenvalue 1), and a Rayleigh-Ritz step on the subspace ``M^-1 X a`` of the
    eigenvectors with ``p`` > :data:`RITZ_WINDOW` give the null vectors and their
    eigenvalues.  The Ritz matrix needs no product with ``Sc``: ``Sc M^-1 X = X (I - P)``,
    so in that basis it is ``diag(p (1 - p))`` against the Gram matrix of ``M^-1 X a``
    (exact for a backward-stable factor: the Ritz values of ``Sc`` perturbed by
    ~1e-16 ``|M|``).  If ``M`` is not positive definite (a null direction no candidate
    fixes: the fit will stop with :class:`UnderdeterminedError`) the dense
    eigen-decomposition (:func:`null_space_dense`) counts the null directions.
    ``nm``: the normal equations or their :func:`solver.reduce_stars` reduction.
    ``lazy``: return, in place of the relative spectrum, a function that computes it (the
    first eigenvalue above the null space costs ~30 Cholesky solves that the fit itself
    does not need: :class:`GaugeAnalysis` computes it when its spectrum is first read)."""
    red = nm if isinstance(nm, Reduced) else reduce_stars(nm)  # the solver's Schur complement
    Sc = np.asarray(red.Sc)
    Sc = 0.5 * (Sc + Sc.T)
    G = Sc.shape[0]
    ev_max = _lanczos_max(lambda v: Sc @ v, G)
    X = _effective_rows(red, np.asarray(Cs), np.asarray(Cg))
    M = Sc + X @ X.T
    try:
        cho = sla.cho_factor(M, lower=True, check_finite=True)
        # LAPACK's condition estimate of M (1-norm, O(G^2)): a null direction outside every
        # candidate's reach makes M singular (relative eigenvalue ~1e-11 and below)
        rcond = sla.lapack.dpocon(cho[0], np.max(np.sum(np.abs(M), axis=0)), uplo="L")[0]
    except (sla.LinAlgError, ValueError):
        rcond = 0.0
    if not rcond > SINGULAR_RCOND:
        logger.info("gauge: the candidate constraints leave a null direction free (rcond %.1e of Sc + X X^T): "
                    "dense eigen-decomposition of the %d x %d Schur complement", rcond, G, G)
        out = null_space_dense(red, threshold)
        return ((lambda: out[0]), *out[1:]) if lazy else out
    del M
    Z = sla.solve_triangular(cho[0], X, lower=True, check_finite=False)  # L^-1 X
    p, A = np.linalg.eigh(Z.T @ Z)  # P = X^T M^-1 X: eigenvalues in [0, 1]
    w = p > RITZ_WINDOW
    Yw = sla.solve_triangular(cho[0], Z @ A[:, w], lower=True, trans="T", check_finite=False)  # M^-1 X a
    # the generalised Ritz problem diag(p (1 - p)) c = theta Gram c (Jacobi-scaled; the Gram
    # matrix is positive definite: |Z a| = p^1/2 > 0.7 and L^-T is regular), one LAPACK call
    Gram = Yw.T @ Yw
    d = np.sqrt(np.maximum(np.diagonal(Gram), 1e-300))
    Bw = np.maximum(p[w] * (1.0 - p[w]), 0.0) / d**2
    theta, V = sla.eigh(np.diag(Bw), Gram / d[:, None] / d[None, :]) if d.size else (np.zeros(0), np.zeros((0, 0)))
    rel = np.maximum(theta, 0.0) / ev_max
    k = int(np.sum(rel < threshold))
    Ng = (Yw @ (V[:, :k] / d[:, None])).T  # Gram-orthonormal combinations: orthonormal rows

    def spectrum():  # the Ritz values and the first eigenvalue above the null space
        return np.sort(np.append(rel, _first_seen(cho, X, Z, Ng, ev_max) / ev_max))

    return (spectrum if lazy else spectrum()), _star_part(red, Ng), Ng, np.asarray(red.ds), np.asarray(red.dg)


def _first_seen(cho, X, Z, Ng, ev_max):
    """The smallest eigenvalue of ``Sc`` above its null space: Lanczos on the inverse of
    ``A = Sc + ev_max Ng^T Ng`` (the null directions moved to the top), applied through
    the Cholesky factor of ``M = Sc + X X^T`` and the Woodbury identity
    (``A = M + U C U^T`` with ``U = [X, Ng^T]``, ``C = diag(-1, ev_max)``; ``Z = L^-1 X``)."""
    G, K = X.shape
    Uw = np.concatenate([X, Ng.T], axis=1)
    MU = np.concatenate([sla.solve_triangular(cho[0], Z, lower=True, trans="T"), sla.cho_solve(cho, Ng.T)], axis=1)
    inner = sla.lu_factor(np.diag(np.concatenate([-np.ones(K), np.full(Ng.shape[0], 1.0 / ev_max)])) + Uw.T @ MU)

    def apply(v):
        w = sla.cho_solve(cho, v)
        return w - MU @ sla.lu_solve(inner, Uw.T @ w)

    return 1.0 / _lanczos_max(apply, G)


def _lanczos_max(apply, n: int, steps: int = 30) -> float:
    """The largest eigenvalue of a symmetric positive operator: the largest Ritz value of
    ``steps`` Lanczos steps (full reorthogonalisation, fixed start: reproducible).  It
    converges fast at the extreme of a wide spectrum; a lower bound."""
    steps = min(steps, n)
    Qk = np.zeros((n, steps))
    q = np.random.default_rng(0).standard_normal(n)
    q /= np.linalg.norm(q)
    T = np.zeros((steps, steps))
    for j in range(steps):
        Qk[:, j] = q
        w = apply(q)
        T[j, j] = q @ w
        w -= Qk[:, : j + 1] @ (Qk[:, : j + 1].T @ w)
        w -= Qk[:, : j + 1] @ (Qk[:, : j + 1].T @ w)
        beta = np.linalg.norm(w)
        if j + 1 == steps or beta < 1e-12 * abs(T[j, j]):
            T = T[: j + 1, : j + 1]
            break
        T[j, j + 1] = T[j + 1, j] = beta
        q = w / beta
    return float(np.linalg.eigvalsh(T)[-1])


def _star_part(red, Ng):
    """The star part ``s = -Dt^-1 Bt g = -Linv^T (Linv Bt) g`` of global directions (n, G)."""
    W = np.asarray(red.W)
    # one matrix product: numpy's batched (src x ns x G) @ (G x n) made ~ns-row BLAS calls, 48 s
    # against 1 s at 7 days with daily calibration segments (G = 5647, n = 422) under load
    WN = (W.reshape(-1, W.shape[2]) @ Ng.T).reshape(W.shape[0], W.shape[1], -1)
    return -np.einsum("sji,sjn->nsi", np.asarray(red.Linv), WN)


def null_space_dense(nm, threshold: float = NULL_THRESHOLD):
    """:func:`null_space` by the dense eigen-decomposition of the whole scaled Schur
    complement (cost ~G^3: the error path of :func:`null_space`, and the tests'
    reference).  Its spectrum holds all G relative eigenvalues."""
    red = nm if isinstance(nm, Reduced) else reduce_stars(nm)
    Sc = np.asarray(red.Sc)
    Sc = 0.5 * (Sc + Sc.T)
    ev = sla.eigvalsh(Sc, driver="ev")  # all eigenvalues (cheap), eigenvectors only of the null ones
    rel = ev / ev[-1]
    k = int(np.sum(rel < threshold))
    G = Sc.shape[0]
    Ng = sla.eigh(Sc, subset_by_index=(0, k - 1))[1].T if k else np.zeros((0, G))
    return rel, _star_part(red, Ng), Ng, np.asarray(red.ds), np.asarray(red.dg)


def select_constraints(names, Cs, Cg, Ns, Ng, ds, dg, tol: float = 0.05):
    """Greedily keep the candidates that fix a new null direction, until all are fixed.

    A constraint fixes the gauge without touching what the data see iff the kept set,
    restricted to the null space, is square and well conditioned; so candidates are taken
    in order while at least a fraction ``tol`` of their null-space part is new (a
    candidate that adds only a sliver would be satisfied by huge null moves and in
    effect constrain what the data see).  Returns the kept indices."""
    n_star = ds.size
    CN = (Cs * ds[None]).reshape(Cs.shape[0], n_star) @ Ns.reshape(Ns.shape[0], n_star).T + (Cg * dg[None]) @ Ng.T
    norms = np.sqrt(np.sum((Cs * ds[None]) ** 2, axis=(1, 2)) + np.sum((Cg * dg[None]) ** 2, axis=1))
    CN = CN / np.maximum(norms, 1e-300)[:, None]
    basis: list[np.ndarray] = []
    kept = []
    for i, row in enumerate(CN):
        r = row.copy()
        for q in basis:
            r -= (q @ r) * q
        nr = np.linalg.norm(r)
        if nr > tol * max(np.linalg.norm(row), 1e-300):
            basis.append(r / nr)
            kept.append(i)
        if len(kept) == Ng.shape[0]:
            break
    return kept


class GaugeAnalysis:
    """What :func:`analyse` found: the spectrum, the null count and the kept constraints.
    ``spectrum`` may be given as a function: it is then computed when first read."""

    def __init__(self, spectrum, n_null, names, rejected, threshold=NULL_THRESHOLD):
        self._spectrum, self.n_null, self.names, self.rejected = spectrum, n_null, names, rejected
        self.threshold = threshold

    @property
    def spectrum(self) -> np.ndarray:
        if callable(self._spectrum):
            self._spectrum = self._spectrum()
        return self._spectrum

    def summary(self) -> str:
        nxt = self.spectrum[self.n_null] if self.n_null < len(self.spectrum) else float("nan")
        return (f"{self.n_null} null directions (relative eigenvalue < {self.threshold:g}; next {nxt:.2g}); "
                f"{len(self.names)} constraints")


def analyse(lay: Layout, card: dict, nm, pos_eta, pos_zeta, order: str = STARS):
    """Find the null directions at a data-only linearisation and choose named constraints.

    ``nm``: the likelihood's normal equations or their :func:`solver.reduce_stars`
    reduction, laid out for the elimination ``order`` (:mod:`solver.order`)."""
    if card["gauge"]["mode"] != "constraints":
        G = lay.n_global
        return Constraints((), jnp.zeros((0, lay.n_src, lay.ns)), jnp.zeros((0, G))), None
    names, Cs, Cg = candidate_rows(lay, pos_eta, pos_zeta)
    Cs_o, Cg_o = (np.asarray(a) for a in split_rows(lay, order, Cs, Cg))
    threshold = NULL_THRESHOLD if lay.n_seg == 1 else NULL_THRESHOLD_SEGMENTED
    rel, Ns, Ng, ds, dg = null_space(nm, Cs_o, Cg_o, threshold, lazy=True)
    kept = select_constraints(names, Cs_o, Cg_o, Ns, Ng, ds, dg)
    if len(kept) < Ng.shape[0]:
        raise UnderdeterminedError(
            f"{Ng.shape[0] - len(kept)} of {Ng.shape[0]} unseen directions are not gauge modes of "
            "differential astrometry (no candidate constraint fixes them): some parameter block is not "
            "determined by the data; fewer calibration unknowns or more stars are needed")
    # the parallax field: a gauge mode of the likelihood, which a parallax prior in the analysed
    # matrix (fit.gauge_matrix) regularises; fixed explicitly where the analysis did not, so that
    # parallaxes are relative to the field's (docs/gauge.md, "Parallax")
    kept += [i for i, n in enumerate(names) if n.startswith("parallax ") and i not in set(kept)]
    rejected = [names[i] for i in range(len(names)) if i not in set(kept)]
    cons = Constraints(tuple(names[i] for i in kept), jnp.asarray(Cs[kept]), jnp.asarray(Cg[kept]))
    return cons, GaugeAnalysis(rel, Ng.shape[0], cons.names, rejected, threshold)


def description(cons: Constraints) -> str:
    """The gauge as recorded in fit and sweep files (``posterior.attrs["gauge_constraints"]``):
    the constraint names joined by ``"; "``, or a note that there are none."""
    return "; ".join(cons.names) if cons.names else "none (prior-only regularisation)"


def drop(cons: Constraints, k: int) -> Constraints:
    """The constraints without row ``k`` (for rank tests)."""
    keep = np.array([i for i in range(len(cons.names)) if i != k], dtype=int)
    return Constraints(tuple(cons.names[i] for i in keep), cons.Cs[keep], cons.Cg[keep])


def relative_spectrum(nm) -> np.ndarray:
    """All eigenvalues of the Jacobi-scaled Schur complement relative to the largest
    (ascending; dense, cost ~G^3: for studies of small cards, not used by the fit)."""
    return null_space_dense(nm)[0]
