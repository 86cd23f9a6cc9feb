"""The structured Gauss-Newton MAP against an independent scipy sparse solution, its
convergence, and its Laplace covariance against a dense inverse."""

import numpy as np
import pytest
import reference

from diffastro_bayes import cards, solver
from diffastro_bayes.infer import fit
from diffastro_bayes.physics import constants as C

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
    _, _, step = solver.gn_step(res.layout, res.theta_s, res.theta_g, res.data, res.index, res.prior,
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
    corr = lambda c: c / np.sqrt(np.outer(np.diag(c), np.diag(c)))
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


def test_laplace_draws_through_the_stored_factorisation_equal_a_fresh_one(tiny_map):
    """``laplace_draws`` reuses ``MapResult.fac`` (the factorisation the covariance came
    from, possibly a step before the MAP: ``fit.REFACTOR_UAS``); the same seed through a
    factorisation made afresh at the MAP gives the same draws to 1e-8 of each block's sd."""
    import dataclasses

    a = fit.laplace_draws(tiny_map, 20, seed=5)
    b = fit.laplace_draws(dataclasses.replace(tiny_map, fac=None), 20, seed=5)
    sd = tiny_map.sd()
    for name in a:
        scale = float(np.max(np.asarray(sd[name]))) if name in sd else 1.0
        assert np.max(np.abs(np.asarray(a[name]) - np.asarray(b[name]))) <= 1e-8 * scale, name


@pytest.mark.parametrize("order", ["stars", "frames"])
@pytest.mark.parametrize("model", [{}, {"quadratic": True, "parallax": True}, {"calibration": False, "proper_motion": False}])
def test_structured_assembly_equals_sparse_normal_matrix(tiny_sim, model, order):
    """The segment-sum assembly of the block-arrow normal equations equals J^T W J and
    J^T W r of the scipy sparse Jacobian (reference.py), for several layouts and both
    elimination orders (stars first: D the star blocks; frames first: D the plate blocks
    of frames 1.., the dense block over the stars and the calibration)."""
    from diffastro_bayes.plate import data_from, layout_from

    card = cards.card_from_dict({**__import__("conftest").TINY, "model": model})
    lay, data = layout_from(tiny_sim, card), data_from(tiny_sim)
    idx = solver.build_index(lay, data)
    ts, tg = fit.initial_guess(lay, data)
    r, Js, Jg = solver.linearize(lay, ts, tg, data, idx)
    w = np.random.default_rng(0).uniform(0.5, 2.0, size=np.shape(r))
    nm = solver.assemble(lay, r, Js, Jg, idx, w, order)
    rv, J = reference.sparse_jacobian(lay, ts, tg, data, idx)
    H = (J.T @ (J.multiply(w.reshape(-1)[:, None]))).toarray()
    g = J.T @ (w.reshape(-1) * rv)
    n_s = lay.n_src * lay.ns
    if order == "stars":
        e, b = np.arange(n_s), lay.ns
        rest = np.arange(n_s, n_s + lay.n_global)
    else:
        e, b = n_s + np.arange(lay.n_plate), lay.n_plate_coef
        rest = np.concatenate([np.arange(n_s), n_s + lay.n_plate + np.arange(lay.n_cal)])
    n_e = e.size // b
    D_ref = np.stack([H[np.ix_(e[i * b:(i + 1) * b], e[i * b:(i + 1) * b])] for i in range(n_e)])
    import scipy.linalg

    assert np.all(H[np.ix_(e, e)] == scipy.linalg.block_diag(*D_ref)), "the eliminated blocks must not couple"
    for ours, ref in ((nm.D, D_ref), (nm.B, H[np.ix_(e, rest)].reshape(n_e, b, -1)), (nm.Gg, H[np.ix_(rest, rest)]),
                      (nm.gs, g[e].reshape(n_e, b)), (nm.gg, g[rest])):
        # summation order differs: agreement to rounding of the largest element
        np.testing.assert_allclose(np.asarray(ours), ref, rtol=0, atol=1e-13 * np.max(np.abs(ref)))


def test_chunked_assembly_equals_one_piece(tiny_sim, monkeypatch):
    """The assembly summed over chunks of observations (a scan, and a shorter tail chunk)
    equals the one-piece sums to rounding (the 28-day EPSL's memory: ASSEMBLY_CHUNK)."""
    from diffastro_bayes.plate import data_from, layout_from
    from diffastro_bayes.solver import normal_equations as ne

    card = cards.card_from_dict(__import__("conftest").TINY)
    lay, data = layout_from(tiny_sim, card), data_from(tiny_sim)
    idx = solver.build_index(lay, data)
    ts, tg = fit.initial_guess(lay, data)
    r, Js, Jg = solver.linearize(lay, ts, tg, data, idx)
    w = np.random.default_rng(1).uniform(0.5, 2.0, size=np.shape(r))
    whole = solver.assemble(lay, r, Js, Jg, idx, w, "frames")  # the multi-day order; the sums are the same
    chunk = r.shape[0] // 3 - 7  # three full chunks and a tail
    monkeypatch.setattr(ne, "ASSEMBLY_CHUNK", chunk)
    parts = solver.assemble(lay, r, Js, Jg, idx, w, "frames")
    for ours, ref in zip(parts, whole):
        ref = np.asarray(ref)
        np.testing.assert_allclose(np.asarray(ours), ref, rtol=0, atol=1e-13 * np.max(np.abs(ref)))


def test_chord_steps_reach_the_gauss_newton_map(tiny_sim, monkeypatch):
    """solve_map (Gauss-Newton steps until they are tiny, then chord steps with the last
    factorisation, which also serves the covariance) ends at the point that full
    Gauss-Newton steps reach, with informative priors too; a stalling chord step
    triggers a refactorisation."""
    card = cards.card_from_dict({**__import__("conftest").TINY, "priors": {"pm": {"scale": 5.0}, "cal": {"scale": 0.5}}})
    import jax

    n_fact = []  # factorisations solve_map asks for: direct, or inside a Gauss-Newton step

    def counting(f):
        def wrapper(*a, **k):
            if not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(a)):
                n_fact.append(1)  # a call, not the tracing of an enclosing jitted function
            return f(*a, **k)
        return wrapper

    for name in ("factorize", "factorize_reduced", "gn_step_factor"):
        monkeypatch.setattr(solver, name, counting(getattr(solver, name)))
    chord = solver.chord_step
    n_chord = []
    monkeypatch.setattr(solver, "chord_step", lambda *a: n_chord.append(1) or chord(*a))
    res = fit.solve_map(tiny_sim, card)
    # the first step's, the second (Gauss-Newton) step's; the covariance reuses the latter
    assert res.converged and len(n_fact) == 2 and len(n_chord) >= 1
    ts, tg = fit.initial_guess(res.layout, res.data)
    for _ in range(6):
        ts, tg, step = solver.gn_step(res.layout, ts, tg, res.data, res.index, res.prior, res.constraints.arrays())
    assert float(step) < 1e-4 * C.UAS2RAD
    tol = 0.01 * C.UAS2RAD
    np.testing.assert_allclose(np.asarray(res.theta_s[:, :2]), np.asarray(ts[:, :2]), rtol=0, atol=tol)
    np.testing.assert_allclose(np.asarray(res.theta_g[res.layout.n_plate:]), np.asarray(tg[res.layout.n_plate:]),
                               rtol=0, atol=tol)
    # the reused factorisation gives the covariance of the Fisher matrix at the MAP
    nm = solver.normal_at(res.layout, res.theta_s, res.theta_g, res.data, res.index, res.prior)
    cov_s, cov_g = solver.covariance(solver.factorize(nm, res.constraints.arrays())[0], res.layout.n_global)
    np.testing.assert_allclose(np.asarray(res.cov_s), np.asarray(cov_s), rtol=1e-8, atol=0)
    np.testing.assert_allclose(np.diag(np.asarray(res.cov_g)), np.diag(np.asarray(cov_g)), rtol=1e-8)

    # a chord step that reports no contraction: the next step refactorises
    def stalling(*a):
        out = chord(*a)
        n_chord.append(1)
        return (*out[:2], out[2] * 1e6) if len(n_chord) == 1 else out

    monkeypatch.setattr(solver, "chord_step", stalling)
    n_fact.clear()
    n_chord.clear()
    res2 = fit.solve_map(tiny_sim, card)
    assert res2.converged and len(n_fact) == 3
    np.testing.assert_allclose(np.asarray(res2.theta_s[:, :2]), np.asarray(res.theta_s[:, :2]), rtol=0, atol=tol)


def test_covariance_from_a_factorisation_near_the_map(tiny_sim, monkeypatch):
    """fit.REFACTOR_UAS: a factorisation formed where no prediction is more than that from
    the MAP serves the Laplace covariance.  The solve is started a few uas from the MAP (its
    star positions moved by up to 5 uas, its proper motions by 5 uas per day: a first step of
    ~6 uas, below REFACTOR_UAS), so the factorisation made there is reused for the chord
    steps and the covariance: that must equal the covariance factorised at the MAP to 1e-8
    relative (measured on the 7-day card: ~5e-10 per uas of distance)."""
    card = cards.card_from_dict({**__import__("conftest").TINY, "priors": {"pm": {"scale": 5.0}, "cal": {"scale": 0.5}}})
    res = fit.solve_map(tiny_sim, card)
    lay = res.layout
    d_s = np.random.default_rng(0).uniform(-1, 1, res.theta_s.shape) * 5 * C.UAS2RAD
    start = (res.theta_s + d_s, res.theta_g)
    monkeypatch.setattr(fit, "initial_guess", lambda lay, data: start)
    n_fact = []
    gnf = solver.gn_step_factor
    monkeypatch.setattr(solver, "gn_step_factor", lambda *a, **k: n_fact.append(1) or gnf(*a, **k))
    near = fit.solve_map(tiny_sim, card)
    assert near.last_step_uas < 0.01 and near.converged and near.n_iter >= 2 and not n_fact  # the first step's factorisation, then chord steps
    tol = 0.01 * C.UAS2RAD
    np.testing.assert_allclose(np.asarray(near.theta_s[:, :2]), np.asarray(res.theta_s[:, :2]), rtol=0, atol=tol)
    nm = solver.normal_at(lay, near.theta_s, near.theta_g, near.data, near.index, near.prior)
    cov_s, cov_g = solver.covariance(solver.factorize(nm, near.constraints.arrays())[0], lay.n_global)
    np.testing.assert_allclose(np.einsum("sii->si", np.asarray(near.cov_s)), np.einsum("sii->si", np.asarray(cov_s)),
                               rtol=1e-8, atol=0)
    np.testing.assert_allclose(np.diag(np.asarray(near.cov_g)), np.diag(np.asarray(cov_g)), rtol=1e-8)


@pytest.fixture(scope="module")
def frames_map(small_sim):
    card = cards.card_from_dict({**__import__("conftest").SMALL, **FLAT, "solver": {"elimination": "frames"}})
    return fit.solve_map(small_sim, card)


def test_frames_first_elimination_equals_stars_first_and_scipy(flat_map, frames_map):
    """The frames-first elimination (plates eliminated, stars and calibration dense) finds
    the same gauge, the same MAP as the stars-first solver and as scipy's sparse
    Gauss-Newton (reference.py) to 0.01 uas, and the same Laplace sd."""
    res, ref_res = frames_map, flat_map
    lay = res.layout
    assert res.order == "frames" and ref_res.order == "stars" and res.cov_g is None
    assert res.constraints.names == ref_res.constraints.names
    ts0, tg0 = fit.initial_guess(lay, res.data)
    ts_sp, tg_sp, _ = reference.solve(lay, res.data, res.index, res.constraints, ts0, tg0)
    tol = 0.01 * C.UAS2RAD  # 0.01 micro-arcsecond on positions, calibration, plates at the field edge, pm over a day
    n_pl = lay.n_plate
    for ts, tg in ((np.asarray(ref_res.theta_s), np.asarray(ref_res.theta_g)), (ts_sp, tg_sp)):
        np.testing.assert_allclose(np.asarray(res.theta_s), ts, rtol=0, atol=tol)
        np.testing.assert_allclose(np.asarray(res.theta_g[n_pl:]), tg[n_pl:], rtol=0, atol=tol)
        np.testing.assert_allclose(np.asarray(res.theta_g[:n_pl]) * FIELD, tg[:n_pl] * FIELD, rtol=0, atol=tol)
    # marginal sd of every latent: the stars-first dense inverse and the dense KKT inverse
    cov = reference.dense_covariance(lay, res.data, res.index, res.constraints, res.theta_s, res.theta_g)
    n_s = lay.n_src * lay.ns
    sd_ref = np.sqrt(np.diag(cov))
    np.testing.assert_allclose(np.sqrt(np.einsum("sii->si", np.asarray(res.cov_s))).reshape(-1), sd_ref[:n_s], rtol=1e-6)
    np.testing.assert_allclose(np.sqrt(np.asarray(res.var_g)), sd_ref[n_s:], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(res.cov_s), np.asarray(ref_res.cov_s), rtol=0,
                               atol=1e-8 * np.max(np.abs(np.asarray(ref_res.cov_s))))
    np.testing.assert_allclose(np.asarray(res.var_g), np.diag(np.asarray(ref_res.cov_g)), rtol=1e-8)


def test_frames_first_laplace_draws_reproduce_the_covariance(frames_map):
    draws = fit.laplace_draws(frames_map, 400, seed=2)
    sd = frames_map.sd()
    for name in ("eta0", "pm_eta", "plate", "cal_al", "cal_ac"):
        s = np.asarray(sd[name])
        ok = s > 0  # the reference frame's plate is fixed
        ratio = np.asarray(draws[name]).std(axis=0)[ok] / s[ok]
        # 400 draws: the sd of a sample sd is ~3.5%; the median of many such ratios is tighter
        assert abs(np.median(ratio) - 1) < 0.03, name
    from diffastro_bayes.plate import pack

    ts, tg = pack(frames_map.layout, {k: v[0] for k, v in draws.items()})
    cons = frames_map.constraints
    viol = np.einsum("ksi,si->k", np.asarray(cons.Cs), np.asarray(ts)) + np.asarray(cons.Cg) @ np.asarray(tg)
    assert np.max(np.abs(viol)) < 1e-6 * C.UAS2RAD


def test_frame_covariance_products_through_the_frames_first_factorisation(flat_map, frames_map):
    """A target's frame covariance ``Jg Sigma_g Jg^T`` (and ``Sigma_g rhs``) through the
    frames-first MAP's factorisation (``MapResult.cov_g_times``, ``orbit_study.frame_row_cov``:
    what the 28-day detection study needs; that order forms no ``cov_g``) equals the product
    with the stars-first MAP's dense ``cov_g`` to 1e-10 of its largest entry (a star's 64
    rows as the target's; 24 right-hand sides per solve: two full chunks and a zero-padded
    one).  Stars first: ``test_targets``; both orders against a dense KKT inverse with the
    priors: ``test_detection28`` (slow)."""
    from diffastro_bayes.analysis.orbit_study import frame_row_cov

    res = flat_map
    _, _, Jg = (np.asarray(a) for a in solver.linearize(res.layout, res.theta_s, res.theta_g, res.data, res.index))
    rows = np.nonzero((np.asarray(res.data.source) == 5)[:, None] & np.asarray(res.data.observed))
    jg, gidx = Jg[rows], np.asarray(res.index.gidx)[rows[0]]
    G = res.layout.n_global
    dense = np.zeros((len(jg), G + 1))
    np.add.at(dense, (np.arange(len(jg))[:, None], gidx), jg)
    dense = dense[:, :G]
    cov_g = np.asarray(res.cov_g)
    ref, ref_k = cov_g @ dense.T, dense @ cov_g @ dense.T
    assert len(jg) % 24 and len(jg) > 48
    got, got_k = np.asarray(frames_map.cov_g_times(dense.T, chunk=24)), frame_row_cov(frames_map, jg, gidx, chunk=24)
    assert np.max(np.abs(got - ref)) < 1e-10 * np.max(np.abs(ref))
    assert np.max(np.abs(got_k - ref_k)) < 1e-10 * np.max(np.abs(ref_k))
