"""Trial of a sparse Cholesky (cholespy, CHOLMOD) against the dense frames-first path
(issue 13, item 1), on one Gauss-Newton system of the default card over DAYS days at N ~ 300.

    pip install --only-binary :all: cholespy      # not a dependency of the package
    python benchmarks/bench_cholespy.py 7

The system is the Jacobi-scaled normal matrix with the priors plus ``C^T C`` of the fit's
gauge constraints (positive definite, what a sparse path would factor).  Both factor it and
solve 8 right-hand sides; prints the times (two repeats), the matrix density and the
largest difference of the solutions (relative to the largest element).
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from diffastro_bayes import cards, simulate, solver
from diffastro_bayes.infer import fit
from diffastro_bayes.solver import order as elimination


def main(days: int) -> None:
    try:
        import cholespy
    except ImportError:
        sys.exit("cholespy is not installed: pip install --only-binary :all: cholespy")
    card = cards.card_from_dict({"scenario": {"n_g13": 37.0 * 300 / 312.0}, "scan": {"n_transits": 8 * days}})
    sim = simulate.simulate(card, seed=1)
    res = fit.solve_map(sim, card)
    lay, data, idx, prior = res.layout, res.data, res.index, res.prior
    order = res.order
    cons = elimination.split_constraints(lay, order, res.constraints.arrays())
    ts, tg = fit.initial_guess(lay, data)
    r, Js, Jg = solver.linearize(lay, ts, tg, data, idx)
    nm = jax.block_until_ready(solver.add_prior(solver.assemble_jit(lay, r, Js, Jg, idx, jnp.ones_like(r), order=order),
                                                ts, tg, prior, False, lay, order))
    D, B, Gg = (np.asarray(a) for a in (nm.D, nm.B, nm.Gg))
    ne, b = D.shape[:2]
    nr, n1 = Gg.shape[0], D.shape[0] * D.shape[1]
    n = n1 + nr
    Cf = np.concatenate([np.asarray(cons.Cs).reshape(len(res.constraints.names), -1), np.asarray(cons.Cg)], 1)
    Bs = sp.csr_matrix(B.reshape(n1, nr))
    H = sp.bmat([[sp.block_diag(list(D)), Bs], [Bs.T, sp.csr_matrix(Gg)]]).tocsr()
    d = 1.0 / np.sqrt(H.diagonal())
    Ct = sp.csr_matrix(Cf * d[None])
    A = (sp.diags(d) @ H @ sp.diags(d) + Ct.T @ Ct).tocsr()
    print(f"{days} days, order {order}: n = {n} ({n1} eliminated + {nr} dense), density {A.nnz / n**2:.3f}")
    rhs = np.random.default_rng(0).standard_normal((n, 8))
    Ac = A.tocoo()
    for _ in range(2):
        t0 = time.perf_counter()
        ch = cholespy.CholeskySolverD(n, Ac.row.astype(np.int32), Ac.col.astype(np.int32), Ac.data.copy(),
                                      cholespy.MatrixType.COO)
        x = np.zeros_like(rhs)
        ch.solve(rhs, x)
        print(f"  cholespy: factor + solve {time.perf_counter() - t0:.2f} s")
    De = np.stack([A[i * b:(i + 1) * b, i * b:(i + 1) * b].toarray() for i in range(ne)])
    Ber, Arr = A[:n1, n1:].toarray().reshape(ne, b, nr), A[n1:, n1:].toarray()
    for _ in range(2):
        t0 = time.perf_counter()
        Li = np.linalg.inv(np.linalg.cholesky(De))
        W = np.einsum("eij,ejk->eik", Li, Ber).reshape(n1, nr)
        cf = sla.cho_factor(Arr - W.T @ W, lower=True)
        ye = np.einsum("eij,ejm->eim", Li, rhs[:n1].reshape(ne, b, -1))
        xr = sla.cho_solve(cf, rhs[n1:] - W.T @ ye.reshape(n1, -1))
        xe = np.einsum("eji,ejm->eim", Li, ye - (W @ xr).reshape(ne, b, -1))
        xd = np.concatenate([xe.reshape(n1, -1), xr])
        print(f"  dense (plates eliminated, Cholesky of the rest): factor + solve {time.perf_counter() - t0:.2f} s")
    print(f"  max |x_cholespy - x_dense| / max |x| = {np.max(np.abs(x - xd)) / np.max(np.abs(xd)):.1e}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("days", type=int, nargs="?", default=7, help="EPSL days at N ~ 300 (default 7)")
    main(ap.parse_args().days)
