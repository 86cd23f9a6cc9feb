"""The frame's covariance of target quantities through the solver's factorisation (issue 14,
item 4 at 28 days, where the frames-first solver never forms the (G, G) ``cov_g``), slow
checks on the detection study's own 1-day configuration (default card, 3 targets within
0.1 deg of the field centre, seed 1).  The default-run checks are
``test_solver::test_frame_covariance_products_through_the_frames_first_factorisation``
and ``test_targets::test_held_out_laplace_through_the_factorisation_equals_dense_cov_g``.

* ``MapResult.cov_g_times`` and ``orbit_study.frame_row_cov`` in either elimination
  order against an independent numpy inverse of the dense, prior-included KKT matrix
  (the sparse Jacobian and constraint rows of ``tests/reference.py``, the normal priors'
  curvature ``1 / scale^2``), with the factorisation formed at the MAP;
* ``orbit_geometry`` / ``threshold`` with the frame solved frames first equal those of
  the stars-first solve with its dense ``cov_g``.

Tolerance: 1e-10 of the largest entry of the reference (thresholds: 1e-8 relative)."""

import dataclasses

import numpy as np
import pytest
import reference

from diffastro_bayes import cards, solver
from diffastro_bayes.analysis import orbit_study as S
from diffastro_bayes.analysis import targets
from diffastro_bayes.infer import fit
from diffastro_bayes.solver import order as elimination

pytestmark = pytest.mark.slow

REL = 1e-10


def _rel(got, ref):
    got, ref = np.asarray(got), np.asarray(ref)
    return float(np.max(np.abs(got - ref)) / np.max(np.abs(ref)))


@pytest.fixture(scope="module")
def study():
    """The detection study's 1-day simulation, and its frame solved in both orders."""
    from diffastro_bayes.simulate.forward import simulate

    card = cards.override(cards.default_card(), {"targets": {"n": 3, "pattern": "disc", "radius_max_deg": 0.1,
                                                              "gmag": 15.0, "orbit": {"a_uas": 0.0}}})
    sim = simulate(card, seed=1)
    ref_tree = targets.subset(sim, ~targets.target_mask(sim))
    maps = {o: fit.solve_map(ref_tree, cards.override(card, {"solver": {"elimination": o}})) for o in ("stars", "frames")}
    assert maps["stars"].cov_g is not None and maps["frames"].cov_g is None
    return card, sim, maps


def _factor_at_map(res):
    """``res`` with its factorisation formed at the MAP (the MAP's own is from its last
    refactorisation point, ~1e-6 away), to compare with a dense inverse at the MAP."""
    lay = res.layout
    nm = solver.normal_at(lay, res.theta_s, res.theta_g, res.data, res.index, res.prior, t_df=res.t_df,
                          order=res.order)
    fac, _ = solver.factorize(nm, elimination.split_constraints(lay, res.order, res.constraints.arrays()))
    return dataclasses.replace(res, fac=fac)


def _dense_cov_g(res):
    """The globals' block of the dense constrained inverse at the MAP (numpy)."""
    lay, p = res.layout, res.prior
    assert res.t_df is None and lay.n_seg == 1  # Gaussian likelihood, no calibration walk
    _, J = reference.sparse_jacobian(lay, res.theta_s, res.theta_g, res.data, res.index)
    kind = np.concatenate([np.ravel(p.kind_s), np.ravel(p.kind_g)])
    scale = np.concatenate([np.ravel(p.scale_s), np.ravel(p.scale_g)])
    assert np.isin(kind, (solver.FLAT, solver.NORMAL)).all()
    H = (J.T @ J).toarray() + np.diag(np.where(kind == solver.NORMAL, 1.0 / scale**2, 0.0))
    Cm = reference.constraint_matrix(lay, res.constraints).toarray()
    d = 1.0 / np.sqrt(np.diag(H))
    Cs = Cm * d[None]
    kkt = np.block([[H * d[:, None] * d[None], Cs.T], [Cs, np.zeros((len(Cm), len(Cm)))]])
    n_s = lay.n_src * lay.ns
    return (np.linalg.inv(kkt)[: H.shape[0], : H.shape[0]] * d[:, None] * d[None])[n_s:, n_s:]


def _target_rows(card, sim, res, at_estimate=False):
    """The first target's rows: frame Jacobian (n, k), its globals (n, k), and dense (n, G),
    at the targets' data-only start, or at their estimate given the frame (dense ``cov_g``)."""
    tp = targets.problem(targets.subset(sim, targets.target_mask(sim)), card)
    s = targets.laplace(tp, res.theta_g, res.cov_g)[0] if at_estimate else targets.start(tp)
    _, _, Jg = (np.asarray(a) for a in solver.linearize(tp.lay, s, res.theta_g, tp.data, tp.idx))
    rows = np.nonzero((np.asarray(tp.data.source) == 0)[:, None] & np.asarray(tp.data.observed))
    jg, gidx = Jg[rows], np.asarray(tp.idx.gidx)[rows[0]]
    G = res.layout.n_global
    dense = np.zeros((len(jg), G + 1))
    np.add.at(dense, (np.arange(len(jg))[:, None], gidx), jg)
    return tp, jg, gidx, dense[:, :G]


@pytest.mark.parametrize("order", ["stars", "frames"])
def test_products_equal_a_dense_kkt_inverse(order, study):
    card, sim, maps = study
    res = _factor_at_map(maps[order])
    tp, jg, gidx, dense = _target_rows(card, sim, res)
    ref = _dense_cov_g(res)
    assert _rel(res.cov_g_times(dense.T), ref @ dense.T) < REL
    assert _rel(S.frame_row_cov(res, jg, gidx, chunk=48), dense @ ref @ dense.T) < REL
    _, _, frame = targets.laplace(tp, res.theta_g, res.cov_g_times)
    _, _, frame_ref = targets.laplace(tp, res.theta_g, ref)
    assert _rel(frame, frame_ref) < REL


def test_orbit_geometry_frames_first_equals_stars_first(study):
    card, sim, maps = study
    gs, gf = (S.orbit_geometry(sim, card, res=maps[o]) for o in ("stars", "frames"))
    _, _, _, dense = _target_rows(card, sim, maps["stars"], at_estimate=True)
    for a, b in zip(gs, gf):
        assert a.source_id == b.source_id
        assert _rel(b.k_frame, a.k_frame) < REL
        # the two MAPs agree to the solver's tolerance, not to rounding: residuals and
        # Jacobians (whitened) to 1e-8 sigma (~2e-6 uas at G = 15's 240 uas AL sigma)
        np.testing.assert_allclose(b.r, a.r, rtol=0, atol=1e-8)
        np.testing.assert_allclose(b.Js, a.Js, rtol=1e-8, atol=0)
    # the first target's k_frame is today's dense product (the stars-first MAP's cov_g)
    assert _rel(gs[0].k_frame, dense @ np.asarray(maps["stars"].cov_g) @ dense.T) < REL
    for a, b in zip(gs, gf):
        for p in (0.25, 1.0):
            ta, tb = S.threshold(S.orbit_data(a), p, n_orient=50), S.threshold(S.orbit_data(b), p, n_orient=50)
            assert abs(tb - ta) < 1e-8 * ta
