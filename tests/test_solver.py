"""The structured Gauss-Newton MAP against an independent scipy sparse solution, its
convergence, and its Laplace covariance against a dense inverse."""

import numpy as np
import pytest

from diffastro_bayes import cards, fit, reference, solver
from diffastro_bayes import constants as C

FLAT = {"priors": {k: {"family": "flat"} for k in ("positions", "pm", "plate_linear", "plate_offset", "cal")}}
FIELD = 0.3 * C.DEG2RAD  # lever arm converting a dimensionless plate constant into an angle at the field edge


@pytest.fixture(scope="module")
def flat_map(small_sim):
    card = cards.card_from_dict({**__import__("conftest").SMALL, **FLAT})
    return fit.solve_map(small_sim, card)


def test_map_converges_to_0p01_uas(flat_map):
    res = flat_map
    assert res.converged and res.n_iter <= 6
    # one more Gauss-Newton step moves no prediction by more than 0.01 uas
    _, _, step, _ = solver.gn_step(res.layout, res.theta_s, res.theta_g, res.data, res.index, res.prior,
                                   res.constraints.arrays())
    assert float(step) < 0.01 * C.UAS2RAD


def test_map_equals_scipy_sparse_solution(flat_map):
    res = flat_map
    lay = res.layout
    ts0, tg0 = fit.initial_guess(lay, res.data)
    ts, tg, _ = reference.solve(lay, res.data, res.index, res.constraints, ts0, tg0)
    tol = 0.01 * C.UAS2RAD  # 0.01 micro-arcsecond on positions and calibration
    np.testing.assert_allclose(np.asarray(res.theta_s[:, :2]), ts[:, :2], rtol=0, atol=tol)
    n_pl = lay.n_plate
    np.testing.assert_allclose(np.asarray(res.theta_g[n_pl:]), tg[n_pl:], rtol=0, atol=tol)
    # plate constants: 0.01 uas at the field edge; proper motions: 0.01 uas over a day
    np.testing.assert_allclose(np.asarray(res.theta_g[:n_pl]) * FIELD, tg[:n_pl] * FIELD, rtol=0, atol=tol)
    np.testing.assert_allclose(np.asarray(res.theta_s[:, 2:]), ts[:, 2:], rtol=0, atol=tol)


def test_laplace_covariance_equals_dense_kkt_inverse(flat_map):
    res = flat_map
    lay = res.layout
    cov = reference.dense_covariance(lay, res.data, res.index, res.constraints, res.theta_s, res.theta_g)
    n_s = lay.n_src * lay.ns
    sd_ref = np.sqrt(np.diag(cov))
    sd_s = np.sqrt(np.einsum("sii->si", np.asarray(res.cov_s))).reshape(-1)
    sd_g = np.sqrt(np.diag(np.asarray(res.cov_g)))
    np.testing.assert_allclose(sd_s, sd_ref[:n_s], rtol=1e-6)
    np.testing.assert_allclose(sd_g, sd_ref[n_s:], rtol=1e-6)
    # a star block's full correlation matrix: the dense KKT inverse (condition ~1e10) is
    # itself good to ~1e-6, so correlations are compared to 1e-5
    blk = slice(5 * lay.ns, 6 * lay.ns)
    ours, ref = np.asarray(res.cov_s[5]), cov[blk, blk]
    corr = lambda c: c / np.sqrt(np.outer(np.diag(c), np.diag(c)))  # noqa: E731
    np.testing.assert_allclose(corr(ours), corr(ref), rtol=0, atol=1e-5)


def test_laplace_draws_reproduce_the_covariance(small_map):
    draws = fit.laplace_draws(small_map, 400, seed=1)
    sd = small_map.sd()
    for name in ("eta0", "pm_eta", "cal_al", "cal_ac"):
        ratio = np.asarray(draws[name]).std(axis=0) / np.asarray(sd[name])
        # 400 draws: the sd of a sample sd is ~1/sqrt(800) = 3.5%; the median of many such ratios is tighter
        assert abs(np.median(ratio) - 1) < 0.03, name
    # draws satisfy the gauge constraints exactly (to rounding)
    lay = small_map.layout
    from diffastro_bayes.plate import pack

    ts, tg = pack(lay, {k: v[0] for k, v in draws.items()})
    viol = np.einsum("ksi,si->k", np.asarray(small_map.constraints.Cs), np.asarray(ts)) + np.asarray(small_map.constraints.Cg) @ np.asarray(tg)
    assert np.max(np.abs(viol)) < 1e-6 * C.UAS2RAD
