"""Time-dependent calibration: the calibration per time segment with a Gaussian random-walk
prior between segments (``model.calibration_segment_days``, ``priors.cal_walk``), and the
simulator's drifting truth (``truth.calibration_drift_mas_per_day``, ``_jump_*``)."""

import _small_fits
import numpy as np
import pytest
import reference
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from conftest import TINY

from diffastro_bayes import cards, simulate, solver
from diffastro_bayes.infer import fit
from diffastro_bayes.physics import constants as C
from diffastro_bayes.plate import frame_segments, residuals
from diffastro_bayes.solver import gauge

TWO = {"model": {"calibration_segment_days": 0.25}}
"""The tiny card's 16 frames (4 transits over 0.32 day) in two segments of two transits."""
FLAT = {"priors": {k: {"family": "flat"} for k in ("positions", "pm", "plate_linear", "plate_offset", "cal")}}
FIELD = 0.3 * C.DEG2RAD  # lever arm of a dimensionless plate constant at the field edge


def _card(*parts):
    d = {}
    for p in (TINY, *parts):
        for k, v in p.items():
            d.setdefault(k, {}).update(v)
    return cards.card_from_dict(d)


@pytest.fixture(scope="module")
def two_flat(tiny_sim):
    """Two segments, flat priors but for the walk (0.5 mas per segment)."""
    return fit.solve_map(tiny_sim, _card(TWO, FLAT))


def test_segments_follow_the_frame_epochs(tiny_sim):
    t = tiny_sim["constant_data"]["frame_t"].values
    assert list(frame_segments(t, 0.25)) == [0] * 8 + [1] * 8
    assert not frame_segments(t, 0).any() and not frame_segments(t, 10.0).any()


def test_one_segment_is_todays_model_exactly(tiny_sim, tiny_card):
    """A segment longer than the span is one segment: the default model, to 1e-6 uas."""
    a = fit.solve_map(tiny_sim, tiny_card)
    b = fit.solve_map(tiny_sim, _card({"model": {"calibration_segment_days": 10.0}}))
    assert b.layout.n_seg == 1 and a.constraints.names == b.constraints.names
    np.testing.assert_allclose(np.asarray(b.theta_s[:, :2]), np.asarray(a.theta_s[:, :2]), rtol=0, atol=1e-6 * C.UAS2RAD)
    np.testing.assert_allclose(np.asarray(b.theta_g[a.layout.n_plate:]), np.asarray(a.theta_g[a.layout.n_plate:]),
                               rtol=0, atol=1e-6 * C.UAS2RAD)


def _walk_rows(lay, walk):
    """The random-walk prior as residual rows (c[s] - c[s-1]) / walk, built from
    ``Layout.cal_index`` (not from the solver's walk terms)."""
    n = lay.n_src * lay.ns + lay.n_global
    rows, cols, vals = [], [], []
    k = 0
    for d in range(2):
        for s in range(1, lay.n_seg):
            for f in range(2):
                for r in range(lay.n_rows):
                    for c in range(lay.n_cols):
                        for deg in range(3):
                            hi = lay.n_src * lay.ns + int(lay.cal_index(d, f, r, c, deg, segment=s))
                            lo = lay.n_src * lay.ns + int(lay.cal_index(d, f, r, c, deg, segment=s - 1))
                            rows += [k, k]
                            cols += [hi, lo]
                            vals += [1.0 / walk, -1.0 / walk]
                            k += 1
    return sp.csr_matrix((vals, (rows, cols)), shape=(k, n))


def _reference_solve(res, walk):
    """Gauss-Newton with scipy: data rows (reference.sparse_jacobian) plus the walk rows,
    the gauge constraints in a sparse KKT system (SuperLU)."""
    lay, data, idx = res.layout, res.data, res.index
    ts, tg = (np.asarray(a).copy() for a in fit.initial_guess(lay, data))
    Pw = _walk_rows(lay, walk)
    Cm = reference.constraint_matrix(lay, res.constraints)
    for _ in range(8):
        r, J = reference.sparse_jacobian(lay, ts, tg, data, idx)
        x = np.concatenate([ts.reshape(-1), tg])
        Ja = sp.vstack([J, Pw]).tocsr()
        ra = np.concatenate([r, Pw @ x])
        d = 1.0 / np.sqrt(np.maximum(np.asarray(Ja.multiply(Ja).sum(axis=0)).ravel(), 1e-300))
        Jd, Cd = Ja @ sp.diags(d), Cm @ sp.diags(d)
        kkt = sp.bmat([[Jd.T @ Jd, Cd.T], [Cd, None]], format="csc")
        step = spla.spsolve(kkt, np.concatenate([-(Jd.T @ ra), -(Cm @ x)]))[: x.size] * d
        x = x + step
        ts, tg = x[: ts.size].reshape(ts.shape), x[ts.size:]
        if np.max(np.abs(J @ step)) < 1e-8:
            break
    return ts, tg


def test_two_segments_equal_scipy_with_the_walk_as_residual_rows(two_flat):
    res = two_flat
    lay = res.layout
    assert lay.n_seg == 2 and res.params["cal_al"].shape == (2, 2, 6, 4, 3)
    # each observation reads its own segment's calibration (the gidx of the solver's rows)
    seg = np.asarray(res.data.segment)
    want = lay.cal_index(0, np.asarray(res.data.fov), np.asarray(res.data.row), np.asarray(res.data.col), 0, seg)
    assert np.array_equal(np.asarray(res.index.gidx)[:, lay.n_plate_coef], want)
    ts, tg = _reference_solve(res, 0.5 * C.MAS2RAD)
    tol = 0.01 * C.UAS2RAD  # 0.01 micro-arcsecond
    np.testing.assert_allclose(np.asarray(res.theta_s[:, :2]), ts[:, :2], rtol=0, atol=tol)
    np.testing.assert_allclose(np.asarray(res.theta_s[:, 2:]), ts[:, 2:], rtol=0, atol=tol)  # over a day
    np.testing.assert_allclose(np.asarray(res.theta_g[lay.n_plate:]), tg[lay.n_plate:], rtol=0, atol=tol)
    np.testing.assert_allclose(np.asarray(res.theta_g[: lay.n_plate]) * FIELD, tg[: lay.n_plate] * FIELD,
                               rtol=0, atol=tol)
    # the plate model's own prediction (plate.predict) agrees with the solver's residuals
    re, _ = residuals(res.params, res.data)
    r, _, _ = solver.linearize(lay, res.theta_s, res.theta_g, res.data, res.index)
    np.testing.assert_allclose(np.asarray(re), -np.asarray(r[:, 0]) * np.asarray(res.data.sigma_eta),
                               rtol=0, atol=1e-6 * C.UAS2RAD)


def test_two_segment_gauge_each_constraint_frees_a_direction(two_flat):
    """Every segment's null directions are fixed by named constraints (their copies per
    segment), and dropping any one of them leaves a null direction free."""
    res = two_flat
    lay = res.layout
    nm = solver.normal_at(lay, res.theta_s, res.theta_g, res.data, res.index, res.prior, fisher=True,
                          with_prior=False)
    ts0, _ = fit.initial_guess(lay, res.data)
    _, Cs, Cg = gauge.candidate_rows(lay, np.asarray(ts0[:, 0]), np.asarray(ts0[:, 1]))
    rel, Ns, Ng, ds, dg = gauge.null_space(nm, Cs, Cg, gauge.NULL_THRESHOLD_SEGMENTED)
    k = Ng.shape[0]
    assert rel[k - 1] < gauge.NULL_THRESHOLD_SEGMENTED < rel[k] and rel[k] / rel[k - 1] > 100
    names = res.constraints.names
    assert len(names) == k
    assert any(n.endswith("segment 1") for n in names) and any(n.endswith("segment 2") for n in names)
    M = np.einsum("ksi,nsi->kn", np.asarray(res.constraints.Cs) * ds[None], Ns) \
        + (np.asarray(res.constraints.Cg) * dg[None]) @ Ng.T
    Mn = M / np.linalg.norm(M, axis=1, keepdims=True)
    sv = np.linalg.svd(Mn, compute_uv=False)
    assert sv[-1] / sv[0] > 1e-3
    # dropping constraint j frees the null direction x_j (M x_j = e_j): it satisfies every
    # other constraint and changes no prediction, and no other constraint fixes it
    X = np.linalg.solve(Mn, np.eye(k))
    for j in range(k):
        others = np.delete(Mn, j, axis=0) @ X[:, j]
        assert np.linalg.norm(others) < 1e-8 * np.linalg.norm(X[:, j]), names[j]
        assert abs(Mn[j] @ X[:, j] - 1.0) < 1e-8, names[j]


def test_fit_file_numpyro_model_and_truth_have_the_segments(two_flat, tiny_sim):
    """The fit file: cal_al / cal_ac on a ``segment`` axis, the segments' frames and epochs in
    constant_data, the walk's log prior; the NumPyro model's log density moves with the
    solver's objective (the walk included); units parse with astropy."""
    import astropy.units as u

    from diffastro_bayes.infer import model

    res = two_flat
    tree = fit.fit_tree(tiny_sim, res, n_draws=2)
    for group in ("posterior", "point_estimate", "laplace_sd", "truth"):
        assert tree[group]["cal_al"].dims[-5:] == ("segment", "fov", "ccd_row", "ccd_col", "degree"), group
    cd = tree["constant_data"]
    assert list(cd["frame_segment"].values) == list(frame_segments(cd["frame_t"].values, 0.25))
    assert np.all(cd["segment_start"].values <= cd["segment_end"].values)
    assert cd["segment_end"].values[0] < cd["segment_start"].values[1]
    assert "cal_walk" in tree["log_prior"]
    for node in tree.subtree:
        for var in node.dataset.data_vars.values():
            u.Unit(var.attrs["units"])  # raises if it does not parse
    lay = res.layout
    step = np.zeros(lay.n_global)
    step[lay.n_plate:] = 0.05 * C.MAS2RAD * np.random.default_rng(1).standard_normal(lay.n_cal)
    pts = [(res.theta_s, res.theta_g), (res.theta_s, res.theta_g + step)]
    lj = [float(model.log_joint(ts, tg, res.data, lay, res.card)) for ts, tg in pts]
    ob = [float(solver.objective(lay, ts, tg, res.data, res.index, res.prior)) for ts, tg in pts]
    np.testing.assert_allclose(lj[1] - lj[0], -(ob[1] - ob[0]), rtol=1e-9)


def test_walk_scale_to_zero_is_the_one_segment_fit(tiny_sim, tiny_card):
    """With a stiff walk (1e-4 mas per segment) the two segments are one: the one-segment
    MAP to 1e-3 uas (the difference shrinks as the scale squared)."""
    one = fit.solve_map(tiny_sim, tiny_card)
    stiff = fit.solve_map(tiny_sim, _card(TWO, {"priors": {"cal_walk": {"scale": 1e-4}}}))
    tol = 1e-3 * C.UAS2RAD
    np.testing.assert_allclose(np.asarray(stiff.theta_s[:, :2]), np.asarray(one.theta_s[:, :2]), rtol=0, atol=tol)
    for k in ("cal_al", "cal_ac"):
        a, b = np.asarray(one.params[k]), np.asarray(stiff.params[k])
        np.testing.assert_allclose(b, np.broadcast_to(a, b.shape), rtol=0, atol=tol)


def test_drift_and_jumps_have_the_documented_statistics():
    """draw_drift: linear rates N(0, drift_r^2) per coefficient, Poisson jump epochs, steps
    N(0, jump_r^2) of every coefficient at each (3000 coefficients per degree: the sd to
    5 %, 4 sigma; ~400 jumps: the count to 4 sigma)."""
    t = np.linspace(0.0, 200.0, 201)
    rng = np.random.default_rng(7)
    drift = cards.card_from_dict({"truth": {"calibration_drift_mas_per_day": [0.2, 0.1, 0.05]}})
    d_al, d_ac, epochs = simulate.draw_drift(drift, rng, t, shape=(3000, 3))
    assert d_al.shape == (201, 3000, 3) and len(epochs) == 0 and np.all(d_al[0] == 0)
    for d in (d_al, d_ac):
        rate = d[-1] / t[-1] / C.MAS2RAD
        np.testing.assert_allclose(d / C.MAS2RAD, t[:, None, None] * rate[None], rtol=1e-12, atol=1e-12)  # linear
        np.testing.assert_allclose(rate.std(axis=0), [0.2, 0.1, 0.05], rtol=0.05)
        assert np.all(np.abs(rate.mean(axis=0)) < 4 * np.array([0.2, 0.1, 0.05]) / np.sqrt(3000))
    jumps = cards.card_from_dict({"truth": {"calibration_jump_rate_per_day": 2.0,
                                            "calibration_jump_sigma_mas": [0.5, 0.0, 0.25]}})
    d_al, d_ac, epochs = simulate.draw_drift(jumps, rng, t, shape=(3000, 3))
    assert abs(len(epochs) - 400) < 4 * 20 and np.all((epochs > 0) & (epochs < 200))
    # piecewise constant: the change between two frame epochs is the jumps between them
    n_between = np.diff(np.searchsorted(epochs, t))
    assert np.all((np.abs(np.diff(d_al[:, 0, 0])) > 0) == (n_between > 0))
    for d in (d_al, d_ac):
        sd = (d[-1] / C.MAS2RAD).std(axis=0) / np.sqrt(np.searchsorted(epochs, t[-1]))
        np.testing.assert_allclose(sd, [0.5, 0.0, 0.25], rtol=0.05)


def test_simulated_drift_truth_and_default_unchanged(tiny_sim, tiny_card):
    """The drifting truth is recorded per frame; without drift the file is today's (the new
    random stream is appended at the end of the spawn list)."""
    drift = {"truth": {"calibration_drift_mas_per_day": [1.0, 0.5, 0.0], "calibration_jump_rate_per_day": 4.0,
                       "calibration_jump_sigma_mas": [0.3, 0.0, 0.0]}}
    sim = simulate.simulate(_card(drift), seed=0)
    tr, tr0 = sim["truth"], tiny_sim["truth"]
    assert tr["cal_al_frame"].dims == ("frame", "fov", "ccd_row", "ccd_col", "degree")
    assert tr["cal_al_frame"].attrs["units"] == "rad"
    # the constant part is today's draw (same stream): the frame-0 value equals today's cal_al
    np.testing.assert_array_equal(tr["cal_al_frame"].values[0], tr0["cal_al"].values)
    np.testing.assert_array_equal(tr["cal_al"].values, tr["cal_al_frame"].values.mean(axis=0))
    # the stars and the noise are today's: only the calibration moved the observations
    np.testing.assert_array_equal(sim["truth"]["eta0"].values, tr0["eta0"].values)
    assert np.abs(sim["observed_data"]["eta"].values - tiny_sim["observed_data"]["eta"].values).max() > 1 * C.UAS2RAD


@pytest.mark.slow
def test_epsl7_tdcal_z_scores_over_20_seeds():
    """The issue's target on models/epsl7_tdcal.toml (7 days, drifting calibration fitted per
    day with the random walk, parallax on): z = (MAP - truth in the fit's gauge) / Laplace sd
    over every free latent, mean within +-0.05, sd 0.95..1.05; normalised residual std
    0.93..1.05 in AL and AC.  Reduced field (``TDCAL_GMAG_MAX``, default G < 15, ~170 stars)
    to fit the time: ``pytest -m slow tests/test_tdcal.py -k z_scores -s``."""
    import os

    gmax = float(os.environ.get("TDCAL_GMAG_MAX", "15"))
    n_seeds = int(os.environ.get("TDCAL_SEEDS", "20"))
    card = cards.load_card("epsl7_tdcal", [f"scenario.gmag_max={gmax}"])
    rec = _small_fits.recover(card, range(n_seeds), verbose=True)
    z, norm = rec.z, rec.norm
    print(f"\nepsl7_tdcal (G < {gmax}), {n_seeds} seeds: {z.size} z-scores: mean {z.mean():+.4f}, sd {z.std():.4f}; "
          f"normalised residual sd AL {norm[:, 0].min():.3f}..{norm[:, 0].max():.3f}, "
          f"AC {norm[:, 1].min():.3f}..{norm[:, 1].max():.3f}")
    print("\n".join(rec.block_lines()))
    assert np.all((0.93 < norm) & (norm < 1.05))
    assert abs(z.mean()) < 0.05
    assert 0.95 < z.std() < 1.05


def _short_cell(lay, data, j, left):
    """``data`` with the segment-2 cell that has the most stars measured in direction ``j``
    (0 AL, 1 AC) left with measurements from ``left`` of them; and that cell's index."""
    seg, src = np.asarray(data.segment), np.asarray(data.source)
    cells = seg * lay.n_ccd + lay.ccd_index(data.fov, data.row, data.col)
    obs = np.array(data.observed, bool)
    n = fit.ccd_counts(lay, data, per_segment=True)[1][j]
    c = lay.n_ccd + int(np.argmax(n[lay.n_ccd:]))
    assert n[c] > 3
    in_cell = (cells == c) & obs[:, j]
    obs[in_cell & ~np.isin(src, np.unique(src[in_cell])[:left]), j] = False
    return data._replace(observed=obs), c


@pytest.mark.parametrize("what, ac_cal_prior, left, refused",
                         [("AC", False, 2, True), ("AL", True, 2, True), ("AC", True, 0, False)])
def test_a_segment_cell_with_too_few_stars_is_named(tiny_sim, what, ac_cal_prior, left, refused):
    """check_determined counts stars per (time segment, CCD) cell, not only per CCD: a cell of
    segment 2 measured by ``left`` < 3 stars is refused, naming it, though the whole CCD has
    enough stars over both segments; except AC where the AC calibration is left to the priors
    (``ac_cal_prior``): there the random walk regularises a later segment's cell as
    ``priors.cal`` does the first's (both are in the gauge analysis' matrix, next test), so no
    AC count is required (the epsl7_tdcal seed-3 case, one AC star per cell on days 6 and 7,
    which the analysis without the walk met as 23 unexplained null directions)."""
    card = _card(TWO)
    lay, data = fit.layout_from(tiny_sim, card), fit.data_from(tiny_sim, card)
    fit.check_determined(lay, data, ac_cal_prior=ac_cal_prior)  # as simulated: determined
    j = ["AL", "AC"].index(what)
    short, c = _short_cell(lay, data, j, left)
    assert fit.ccd_counts(lay, short)[1][j][c - lay.n_ccd] >= 3  # the CCD over both segments has enough
    if not refused:
        fit.check_determined(lay, short, ac_cal_prior=ac_cal_prior)
        return
    f, rem = divmod(c - lay.n_ccd, lay.n_rows * lay.n_cols)
    r, col = divmod(rem, lay.n_cols)
    with pytest.raises(fit.errors.UnderdeterminedError,
                       match=f"1 of {2 * lay.n_ccd} .segment, CCD. cells have fewer than 3 stars measured {what}.*"
                             f"segment 2 {['preceding', 'following'][f]} FoV row {r + 1} AF{col + 1}: {left}"):
        fit.check_determined(lay, short, ac_cal_prior=ac_cal_prior)


def _gauge_matrices(tiny_sim):
    """The tiny card in two segments, every window 2-D: the layout, data, start, the prior, and
    ``matrix(data, prior)``, the gauge analysis' matrix with the AC calibration left to the
    priors (``ac_cal``), in the stars-first order."""
    import jax.numpy as jnp

    from diffastro_bayes.solver import order as elimination

    card, stars = _card(TWO), elimination.STARS
    lay, data = fit.layout_from(tiny_sim, card), fit.data_from(tiny_sim, card)
    idx, prior = solver.build_index(lay, data), solver.prior_vectors(card, lay)
    ts, tg = fit.initial_guess(lay, data)

    def matrix(d, pr):
        r, Js, Jg = solver.linearize(lay, ts, tg, d, idx)
        nm = solver.assemble_jit(lay, r, Js, Jg, idx, jnp.ones_like(r), order=stars)
        return fit.gauge_matrix(lay, nm, ts, pr, stars, ac_cal=True)

    return lay, data, prior, matrix


def test_the_walk_is_in_the_gauge_matrix_where_ac_calibration_is_left_to_the_prior(tiny_sim):
    """With the AC calibration left to the priors (``ac_cal``) the gauge analysis reads the AC
    half of the random walk as it reads segment 1's ``priors.cal``: the matrix gains exactly
    the walk's AC Hessian (built here from ``Layout.cal_index``, ``_walk_rows``; to 1e-9 of the
    walk's precision), and nothing in AL."""
    lay, data, prior, matrix = _gauge_matrices(tiny_sim)
    walk = 0.5 * C.MAS2RAD  # the default priors.cal_walk.scale
    assert float(prior.walk_prec) == pytest.approx(walk**-2, rel=1e-12)
    Pw = _walk_rows(lay, walk).tocsc()[:, lay.n_src * lay.ns:]
    Pac = Pw[Pw.shape[0] // 2:]  # the AC rows (direction 1)
    diff = np.asarray(matrix(data, prior).Gg) - np.asarray(matrix(data, prior._replace(walk_prec=0.0 * prior.walk_prec)).Gg)
    np.testing.assert_allclose(diff, (Pac.T @ Pac).toarray(), rtol=0, atol=1e-9 * walk**-2)


@pytest.mark.slow
def test_the_walk_lifts_the_later_segments_ac_modes_and_one_star_cells(tiny_sim):
    """In two segments (tiny card, every window 2-D, ``ac_cal``) the walk in the gauge matrix
    lifts exactly segment 2's copies of the AC column modes (offset and zeta-slope per FoV and
    column: 2 x 2 x 4 = 16 directions), and a segment-2 cell measured AC by one star, which
    without the walk leaves its 2 unseen coefficients as 2 more null directions, adds none
    (counted by the dense eigen-decomposition, below gauge.NULL_THRESHOLD_SEGMENTED, with a gap
    of > 100 above; ~6-9 s under load, hence slow)."""
    lay, data, prior, matrix = _gauge_matrices(tiny_sim)
    no_walk = prior._replace(walk_prec=0.0 * prior.walk_prec)
    short, _ = _short_cell(lay, data, 1, 1)

    def n_null(nm):  # the dense eigen-decomposition of the Jacobi-scaled Schur complement
        rel = gauge.relative_spectrum(solver.reduce_stars(nm))
        k = int(np.sum(rel < gauge.NULL_THRESHOLD_SEGMENTED))
        assert rel[k] / rel[k - 1] > 100  # a clean gap at the segmented threshold
        return k

    n_full, n_short, n_short_0 = n_null(matrix(data, prior)), n_null(matrix(short, prior)), n_null(matrix(short, no_walk))
    assert n_short == n_full
    assert n_short_0 - n_short == 2 * 2 * lay.n_cols + 2
