"""An independent reference solver: the same weighted least-squares problem assembled
as one scipy.sparse matrix and solved with SuperLU, for tests and benchmarks.

It shares only the plate model's residual and Jacobian rows (``solver.linearize``);
the assembly, the constraint handling (a sparse KKT system) and the linear algebra
are scipy's, and no block structure is exploited.  Priors are ignored (flat)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from diffastro_bayes import solver
from diffastro_bayes.physics import constants as C


def sparse_jacobian(lay, theta_s, theta_g, data, idx):
    """Whitened residual vector (2 obs,) and sparse Jacobian (2 obs, n) at a point."""
    r, Js, Jg = (np.asarray(a) for a in solver.linearize(lay, theta_s, theta_g, data, idx))
    O, ns, nl = Js.shape[0], lay.ns, Jg.shape[2]
    n_s = lay.n_src * ns
    src = np.asarray(idx.src)
    gidx = np.asarray(idx.gidx)
    rows = np.repeat(np.arange(2 * O).reshape(O, 2), ns + nl, axis=1).reshape(O, 2, ns + nl)
    cols_s = src[:, None] * ns + np.arange(ns)[None]
    cols_g = np.where(gidx < lay.n_global, n_s + gidx, -1)
    cols = np.concatenate([cols_s, cols_g], axis=1)[:, None, :].repeat(2, axis=1)
    vals = np.concatenate([Js, Jg], axis=2)
    keep = cols >= 0
    J = sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(2 * O, n_s + lay.n_global))
    return r.reshape(-1), J


def constraint_matrix(lay, cons):
    Cs = np.asarray(cons.Cs).reshape(len(cons.names) if cons.names else cons.Cs.shape[0], -1)
    return sp.csr_matrix(np.concatenate([Cs, np.asarray(cons.Cg)], axis=1))


def solve(lay, data, idx, cons, theta_s, theta_g, *, max_iter=20, tol_uas=1e-6):
    """Gauss-Newton with a sparse KKT solve per step; returns theta_s, theta_g, iterations."""
    Cm = constraint_matrix(lay, cons)
    K = Cm.shape[0]
    ts, tg = np.asarray(theta_s).copy(), np.asarray(theta_g).copy()
    for it in range(1, max_iter + 1):
        r, J = sparse_jacobian(lay, ts, tg, data, idx)
        colnorm = np.sqrt(np.asarray(J.multiply(J).sum(axis=0))).ravel()
        d = 1.0 / np.where(colnorm > 0, colnorm, 1.0)
        Js = J @ sp.diags(d)
        Cs = Cm @ sp.diags(d)
        x = np.concatenate([ts.reshape(-1), tg])
        rc = -(Cm @ x)
        kkt = sp.bmat([[Js.T @ Js, Cs.T], [Cs, None]], format="csc")
        rhs = np.concatenate([-(Js.T @ r), rc])
        step = spla.spsolve(kkt, rhs)[: J.shape[1]] * d
        x = x + step
        ts, tg = x[: ts.size].reshape(ts.shape), x[ts.size :]
        dpred = np.abs(J @ step) * np.concatenate([np.asarray(data.sigma_eta)[:, None],
                                                    np.asarray(data.sigma_zeta)[:, None]], 1).reshape(-1)
        if dpred.max() < tol_uas * C.UAS2RAD:
            break
    del K
    return ts, tg, it


def dense_covariance(lay, data, idx, cons, theta_s, theta_g):
    """Constrained Laplace covariance (flat priors): top-left block of the dense KKT inverse."""
    _, J = sparse_jacobian(lay, theta_s, theta_g, data, idx)
    H = (J.T @ J).toarray()
    Cm = constraint_matrix(lay, cons).toarray()
    d = 1.0 / np.sqrt(np.diag(H))
    Hs = H * d[:, None] * d[None]
    Cs = Cm * d[None]
    K = Cs.shape[0]
    kkt = np.block([[Hs, Cs.T], [Cs, np.zeros((K, K))]])
    inv = np.linalg.inv(kkt)[: H.shape[0], : H.shape[0]]
    return inv * d[:, None] * d[None]
