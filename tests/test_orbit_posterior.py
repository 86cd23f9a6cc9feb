"""The orbit posterior of a target (infer/orbit.py, analysis/orbit_study.py): the
linearised model against the simulator (the injected orbit's Thiele-Innes constants
recovered by linear least squares at the true period), the detection threshold against
a dense numpy Fisher computation, and (slow) the orbit posterior's calibration and the
issue's done-when: an orbit of 10x the threshold recovered within 3 sd on 18 of 20 seeds."""

import itertools

import numpy as np
import pytest
from test_orbit import _reference_offset

from diffastro_bayes import cards
from diffastro_bayes.analysis import orbit_study as S
from diffastro_bayes.infer import orbit as IO
from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics import orbit as O

TINY = {"scan": {"n_transits": 4, "n_columns": 4}, "scenario": {"gmag_max": 14.0}}  # conftest.TINY
ORBIT = {"a_uas": 2000.0, "period_d": 0.3, "ecc": 0.4, "inc_deg": 40.0, "omega_deg": 30.0, "node_deg": 70.0,
         "tperi_d": 0.05}


def _card(size=TINY, orbit=ORBIT, gmag=14.0, n=1):
    return cards.load_card(None, {**size, "targets": {"n": n, "radius_max_deg": 0.05, "gmag": gmag, "orbit": orbit}})


@pytest.fixture(scope="module")
def tiny_orbit():
    from diffastro_bayes.simulate.forward import simulate

    # every AF window 2-D: with the default 1-D faint windows this G = 14 target's AC comes from
    # 4 Sky Mapper observations only (sd of A..G up to 1.6 mas, above the 2 mas orbit's margin)
    card = cards.override(_card(), {"observations.model": "all_2d"})
    sim = simulate(card, seed=4)
    g = S.orbit_geometry(sim, card)[0]
    return sim, g, S.orbit_data(g)


def test_injected_orbit_in_the_simulation(tiny_orbit):
    """The simulator's orbit displacement (truth/effects/orbit_*) is the orbit of the
    recorded elements (a rotation of the (ra*, dec) offset into field angles: the norms
    agree to ~1e-4 of the 2000 uas), on the target only."""
    sim, g, _ = tiny_orbit
    cd, eff = sim["constant_data"], sim["truth/effects"]
    tgt = cd["is_target"].values[cd["source_idx"].values]
    assert np.all(eff["orbit_eta"].values[~tgt] == 0) and np.all(eff["orbit_zeta"].values[~tgt] == 0)
    tr = S.truth_elements(sim, g.source_id)
    ref = np.hypot(*_reference_offset(cd["t"].values[tgt], *(tr[k] for k in O.ELEMENT_UNITS)))
    got = np.hypot(eff["orbit_eta"].values[tgt], eff["orbit_zeta"].values[tgt])
    assert np.max(np.abs(got - ref)) / C.UAS2RAD < 0.5  # [uas]
    assert np.isnan(sim["truth"]["orbit_a"].values[~cd["is_target"].values]).all()


def test_linearised_model_recovers_the_injected_orbit(tiny_orbit):
    """At the true (period, ecc, tperi) the model is linear: the least-squares A, B, F, G
    must match the simulator's within 4 sd (the sky matrix, signs and the frame's
    covariance all enter)."""
    sim, g, d = tiny_orbit
    tr = S.truth_elements(sim, g.source_id)
    M = np.concatenate([np.asarray(d.Ms), np.asarray(IO.orbit_columns(d, tr["period"], tr["ecc"], tr["tperi"]))], 1)
    cov = np.linalg.inv(M.T @ M)
    beta = cov @ M.T @ np.asarray(d.y)
    ns = d.Ms.shape[1]
    ti_true = np.asarray(O.thiele_innes(tr["a"], tr["inc"], tr["omega"], tr["node"]))
    z = (beta[ns:] - ti_true) / np.sqrt(np.diag(cov)[ns:])
    assert np.all(np.abs(z) < 4.0), z
    # the orbit is well above the noise here: a 2000 uas orbit, sd(A..G) of a few hundred uas at most
    assert np.max(np.sqrt(np.diag(cov)[ns:])) / C.UAS2RAD < 1000.0


def test_threshold_against_dense_fisher(tiny_orbit):
    """threshold() = median of 3 / sqrt(Fisher of the amplitude after the target's own
    parameters), against numpy's dense inverse with the covariance K built here."""
    _, g, d = tiny_orbit
    K = np.eye(len(g.r)) + g.k_frame
    Ki = np.linalg.inv(K)
    rng = np.random.default_rng(0)  # the same draws threshold() makes with seed 0
    n = 40
    inc, omega, node, phase = (np.arccos(rng.uniform(-1, 1, n)), rng.uniform(0, 2 * np.pi, n),
                               rng.uniform(0, np.pi, n), rng.uniform(0, 1, n))
    vals = []
    for i, w, nd, ph in zip(inc, omega, node, phase):
        d_ra, d_dec = (np.asarray(v) for v in O.offset(g.t, O.Elements(0.2, 0.0, i, w, nd, ph * 0.2, 1.0)))
        o = g.sky @ np.stack([d_ra, d_dec])  # (2, n) in (eta, zeta)
        u = np.einsum("ni,in->n", g.Js[:, :2], o)
        X = np.concatenate([g.Js, u[:, None]], 1)
        vals.append(3.0 * np.sqrt(np.linalg.inv(X.T @ Ki @ X)[-1, -1]))
    got = S.threshold(d, 0.2, n_orient=n, seed=0)
    assert abs(got - np.median(vals)) / C.UAS2RAD < 1e-3  # [uas]
    # without the frame's covariance the threshold can only be lower
    assert S.threshold(S.orbit_data(g, frame=False), 0.2, n_orient=n, seed=0) <= got
    # a star of another G: the own noise rescaled by Table 1 (G 14 -> 15: AL sigma x 240/151, AC x 2642/1603);
    # with every row's sigma scaled by a factor within [lo, hi] the own-noise threshold scales within it too
    assert S.threshold(S.orbit_data(g, gmag=g.gmag), 0.2, n_orient=n, seed=0) == pytest.approx(got, rel=1e-12)
    from diffastro_bayes.physics.instrument import noise_sigma

    r_al, r_ac = (float(np.ravel(a)[0] / np.ravel(b)[0]) for a, b in zip(noise_sigma(np.array([15.0])),
                                                                         noise_sigma(np.array([14.0]))))
    own = [S.threshold(S.orbit_data(g, gmag=gm, frame=False), 0.2, n_orient=n, seed=0) for gm in (14.0, 15.0)]
    assert min(r_al, r_ac) * (1 - 1e-9) <= own[1] / own[0] <= max(r_al, r_ac) * (1 + 1e-9)


def _synthetic(amp=3.0, seed=0, period=0.3, ecc=0.3):
    """A target seen in 8 transits over ~0.8 d, paired 106.5 min apart (the two fields of
    view) every 6 h (the spin): 5 AL rows and one AC row (8x the sigma) each, no frame
    covariance, sky = I; an orbit of Thiele-Innes amplitude ``amp`` (whitened units, sigma_AL
    = 1).  At amp 3 (SNR ~13) its period posterior has four aliases of 10-60 % each."""
    rng = np.random.default_rng(seed)
    t, th, sig = [], [], []
    for k in range(8):
        t0 = 0.25 * (k // 2) + (k % 2) * 106.5 / 1440
        t += [t0 + c * 5e-5 for c in range(5)] + [t0]
        th += [0.3 + 0.04 * k] * 5 + [0.3 + 0.04 * k + np.pi / 2]
        sig += [1.0] * 5 + [8.0]
    t, th, sig = map(np.array, (t, th, sig))
    J = np.stack([np.cos(th), np.sin(th)], 1) / sig[:, None]
    Js = np.concatenate([J, J * (t - t.mean())[:, None]], 1)
    n = len(t)
    d0 = IO.make_data(np.zeros(n), Js, np.zeros((n, 1)), t, np.eye(2), np.zeros((1, 1)), np.zeros(4))
    y = np.asarray(IO.orbit_columns(d0, period, ecc, 0.1)) @ np.asarray(O.thiele_innes(amp, 0.9, 0.8, 1.1))
    return d0._replace(y=y + rng.normal(size=n))


def _elements_np(ti):
    """(a, cos i, omega, node) of Thiele-Innes rows (n, 4), in numpy (Binnendijk's inversion,
    written out here; node in [0, pi))."""
    A, B, F, G = ti.T
    u, v = 0.5 * np.sum(ti**2, 1), A * G - B * F
    a = np.sqrt(u + np.sqrt(np.maximum(u**2 - v**2, 0)))
    wpn, wmn = np.arctan2(B - F, A + G), np.arctan2(-B - F, A - G)
    node = (0.5 * (wpn - wmn)) % np.pi
    omega = (0.5 * (wpn + wmn) + np.pi * (0.5 * (wpn - wmn) < 0)) % (2 * np.pi)
    return a, np.clip(v / a**2, -1, 1), omega, node


def test_thiele_innes_volume_element_and_the_priors_it_implies():
    """The Jacobian behind ``infer.orbit.log_weight``: |d(A, B, F, G) / d(a, cos i, omega,
    node)| = a^3 (1 - cos^2 i), against jax's numerical Jacobian of ``thiele_innes`` to
    1e-9 relative; the Gaussian prior's implied density of cos i (unweighted draws) is
    (1 - c^2) / (1 + c^2)^2, not uniform (what biased inc high), and the weighted draws
    have the stated prior: cos i and a uniform (a in [a_min, a_max]), omega and node
    uniform.  Binned densities (10 bins): unweighted within 4 binomial sd of each bin's
    expectation; weighted within 0.015 of 0.1 (the weights ~ 1 / sin^2 i have a heavy
    tail near face-on, so an ESS-based sd (0.002 here) understates the error: 1-5 of
    those seen over 5 seeds; without the weights the face-on bins hold 0.03)."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(3)
    x = np.stack([rng.uniform(0.2, 3.0, 5), rng.uniform(-0.99, 0.99, 5), rng.uniform(0, 6.3, 5), rng.uniform(0, 6.3, 5)], 1)
    J = jax.vmap(jax.jacfwd(lambda v: jnp.stack(O.thiele_innes(v[0], jnp.arccos(v[1]), v[2], v[3]))))(jnp.asarray(x))
    assert np.all(np.abs(np.abs(np.linalg.det(np.asarray(J))) / (x[:, 0] ** 3 * (1 - x[:, 1] ** 2)) - 1.0) < 1e-9)
    prior = IO.OrbitPrior(p_min=0.1, p_max=1.0, ti_sd=1.0, a_min=0.3, a_max=2.0)
    ti = rng.normal(0.0, prior.ti_sd, (200_000, 4))
    a, c, omega, node = _elements_np(ti)
    edges = np.linspace(-1, 1, 11)
    ref = np.diff(edges / (1 + edges**2))  # the integral of (1 - c^2) / (1 + c^2)^2 over each bin (total 1)
    got = np.histogram(c, edges)[0] / len(c)
    assert np.all(np.abs(got - ref) < 4 * np.sqrt(ref * (1 - ref) / len(c)))
    assert got[4] / got[0] > 5  # far from isotropic: 5.6x as many near edge-on as near face-on
    w = np.exp(IO.log_weight(*ti.T, prior))
    ess = w.sum() ** 2 / np.sum(w**2)
    assert ess > 10_000, ess
    for x, lo, hi in ((c, -1, 1), (a, prior.a_min, prior.a_max), (omega, 0, 2 * np.pi), (node, 0, np.pi)):
        p = np.histogram(x, np.linspace(lo, hi, 11), weights=w)[0] / w.sum()
        assert np.all(np.abs(p - 0.1) < 0.015), p
    assert np.all(w[(a < prior.a_min) | (a > prior.a_max)] == 0)
    # the SBC's generator draws the same prior
    a2, c2, _, _ = _elements_np(IO.prior_draws(np.random.default_rng(4), prior, 20_000))
    for x, lo, hi in ((c2, -1, 1), (a2, prior.a_min, prior.a_max)):
        p = np.histogram(x, np.linspace(lo, hi, 11))[0] / len(x)
        assert np.all(np.abs(p - 0.1) < 4 * np.sqrt(0.09 / len(x))), p


def test_orbit_z_scores_calibrated_over_the_isotropic_prior():
    """Truths drawn from the stated prior (isotropic orientation, a uniform in [0, 20]:
    ``infer.orbit.prior_draws``) on the synthetic target (AL sigma 1, AC 8x: the orbit's
    across-scan part is loose), at the true (P, e, tperi) (the Gaussian conditional of
    ``infer.orbit.conditional``, 1000 draws, weighted by ``log_weight``), 150 cases: the
    z-scores of inc and a have mean within +-0.3 and sd 0.8 .. 1.2 (sampling sd 0.08 and
    0.06; -0.1 and 1.0 seen).  Without the weights (the Gaussian Thiele-Innes prior, which
    was the posterior's prior before) they fail: inc's z sd ~2.4 or a's mean z ~ +0.8.
    A fixed truth need not give mean z 0: at i = 50 deg with this loose AC the isotropic
    posterior gives +0.2 .. +0.4 (the Gaussian prior +0.7 .. +1.4)."""
    import jax
    import jax.numpy as jnp

    P, e, tp = 0.3, 0.3, 0.1
    d0 = _synthetic(amp=0.0, seed=0, period=P, ecc=e)
    cols = np.asarray(IO.orbit_columns(d0, P, e, tp))
    rng = np.random.default_rng(11)
    ns = d0.Ms.shape[1]
    priors = {o: IO.OrbitPrior(p_min=0.05, p_max=1.5, ti_sd=10.0, isotropic=o == "isotropic")
              for o in ("isotropic", "gaussian")}
    z = {o: {"a": [], "inc": []} for o in priors}
    cond = jax.jit(IO.conditional, static_argnames=("prior",))  # the same Gaussian conditional for both priors
    for ti in IO.prior_draws(rng, priors["isotropic"], 150):
        a_t, c_t, _, _ = _elements_np(ti[None])
        truth = {"a": a_t[0], "inc": np.arccos(c_t[0])}
        d = d0._replace(y=jnp.asarray(cols @ ti + rng.normal(size=len(d0.y))))
        _, mean, Lq = (np.asarray(v) for v in cond(d, priors["gaussian"], P, e, tp))
        beta = mean + np.linalg.solve(Lq.T, rng.normal(size=(len(mean), 1000))).T
        A, B, F, G = beta[:, ns:].T
        a, c, _, _ = _elements_np(beta[:, ns:])
        el = {"a": a, "inc": np.arccos(c)}
        for o, prior in priors.items():
            w = np.exp(IO.log_weight(A, B, F, G, prior))
            for k in ("a", "inc"):
                m = np.sum(w * el[k]) / w.sum()
                z[o][k].append((m - truth[k]) / np.sqrt(np.sum(w * (el[k] - m) ** 2) / w.sum()))
    stats = {o: {k: (round(float(np.mean(v)), 2), round(float(np.std(v)), 2)) for k, v in zo.items()} for o, zo in z.items()}
    print("z (mean, sd) over 150 truths from the isotropic prior:", stats)
    assert all(abs(m) < 0.3 and 0.8 < sd < 1.2 for m, sd in stats["isotropic"].values()), stats
    assert not all(abs(m) < 0.3 and 0.8 < sd < 1.2 for m, sd in stats["gaussian"].values()), stats


def _dense_log_mass(d, prior, windows, n_lp=300, n_e=12, n_ph=12):
    """Independent reference: the log posterior mass of each log-period window by dense
    quadrature (midpoints in log P and phase, Gauss-Legendre in ecc) of the marginal
    likelihood written out in numpy (8 x 8 normal equations per grid point; sky = I,
    K = I).  At (300, 12, 12) it agrees with (600, 20, 20) to 0.002 in the weights."""
    from diffastro_bayes.physics.orbit import unit_orbit

    y, Ms, Jpos, t = (np.asarray(a) for a in (d.y, d.Ms, d.Jpos, d.t))
    lam = np.concatenate([(prior.s_scale * np.asarray(d.sd_own)) ** 2, np.full(4, prior.ti_sd**2)])
    xg, wg = np.polynomial.legendre.leggauss(n_e)
    ecc, we = 0.5 * prior.e_max * (xg + 1), 0.5 * wg  # the ecc prior's density 1 / e_max times de
    ph = (np.arange(n_ph) + 0.5) / n_ph
    out = []
    for lo, hi in windows:
        lp = lo + (hi - lo) * (np.arange(n_lp) + 0.5) / n_lp
        P, E, PH = (a.ravel() for a in np.meshgrid(np.exp(lp), ecc, ph, indexing="ij"))
        X, Y = (np.asarray(v) for v in unit_orbit(t[None], P[:, None], E[:, None], (P * PH)[:, None]))
        cols = np.stack([Jpos[:, 1] * X, Jpos[:, 0] * X, Jpos[:, 1] * Y, Jpos[:, 0] * Y], -1)  # A, B, F, G
        M = np.concatenate([np.broadcast_to(Ms, (len(P), *Ms.shape)), cols], -1)
        Q = np.einsum("kni,knj->kij", M, M) + np.diag(1 / lam)
        b = np.einsum("kni,n->ki", M, y)
        logml = (0.5 * np.einsum("ki,ki->k", b, np.linalg.solve(Q, b[..., None])[..., 0])
                 - 0.5 * np.linalg.slogdet(Q)[1] - 0.5 * np.sum(np.log(lam)))
        w = np.repeat(we, n_ph)[None].repeat(n_lp, 0).ravel() / n_ph * (hi - lo) / n_lp
        out.append(np.logaddexp.reduce(logml + np.log(w)))
    return np.array(out)


@pytest.mark.slow  # 60 s at load 18 on 2 cores (two compilations of the scan's vmapped likelihood)
def test_marginal_likelihood_against_dense_gaussian():
    """The jitted log marginal likelihood of the period scan (``_grid_logml``) is
    log N(y; 0, I + M Lambda M^T) + y^T y / 2 + n log(2 pi) / 2, with scipy's dense
    density and the design M built here with a bracketing Kepler solve (scipy brentq,
    :func:`_ti_offset`; sky = I, K = I), at three (period, ecc, phase); padded rows
    (``infer.orbit.pad``) change nothing.  Tolerance 1e-6 in log density: the position
    and pm prior's variance (1000 sd)^2 makes the dense covariance's condition ~1e7."""
    import scipy.stats as sps

    d = _synthetic()
    prior = IO.OrbitPrior(p_min=0.05, p_max=1.5, ti_sd=9.0)
    y, Ms, Jpos, t = (np.asarray(a) for a in (d.y, d.Ms, d.Jpos, d.t))
    lam = np.concatenate([(prior.s_scale * np.asarray(d.sd_own)) ** 2, np.full(4, prior.ti_sd**2)])
    pts = np.array([(0.3, 0.3, 0.1 / 0.3), (0.11, 0.0, 0.2), (0.9, 0.7, 0.55)])  # (period, ecc, phase)
    q = np.stack([np.log(pts[:, 0]), pts[:, 1], pts[:, 2]], 1)
    got = np.asarray(IO._grid_logml(d, prior, q)) - 0.5 * y @ y - 0.5 * len(y) * np.log(2 * np.pi)
    padded = np.asarray(IO._grid_logml(IO.pad(d, 64), prior, q)) - 0.5 * y @ y - 0.5 * len(y) * np.log(2 * np.pi)
    for (p, e, ph), g, gp in zip(pts, got, padded):
        cols = []
        for ti in np.eye(4):  # unit A, B, F, G: the offset (d_ra*, d_dec), projected on the rows' directions
            X_ra, X_dec = _ti_offset(t, p, e, ph * p, ti)
            cols.append(Jpos[:, 0] * X_ra + Jpos[:, 1] * X_dec)
        M = np.concatenate([Ms, np.stack(cols, 1)], 1)
        ref = sps.multivariate_normal(np.zeros(len(y)), np.eye(len(y)) + (M * lam) @ M.T).logpdf(y)
        assert abs(g - ref) < 1e-6 and abs(gp - ref) < 1e-6, (g, gp, ref)


def _ti_offset(t, P, e, tp, ti):
    """(d_ra*, d_dec) of Thiele-Innes constants ``ti`` by a bracketing Kepler solve (scipy)."""
    from scipy.optimize import brentq

    E = np.array([brentq(lambda x, m=m: x - e * np.sin(x) - m, m - 1.0, m + 1.0, xtol=1e-13)
                  for m in 2 * np.pi * (t - tp) / P])
    X, Y = np.cos(E) - e, np.sqrt(1 - e * e) * np.sin(E)
    A, B, F, G = ti
    return B * X + G * Y, A * X + F * Y


@pytest.mark.slow
def test_mode_weights_against_dense_grid():
    """The multi-mode posterior (``infer.orbit.sample``) on a synthetic target whose period
    posterior has several aliases: each window's weight (bridge sampling on its NUTS
    draws) within 0.05 of a dense-grid integration of the same windows (weights are
    fractions of the sampled windows' mass; the bridge estimate's error at 400 draws per
    window is a few %), and the grid's mass outside them within 0.03 of the dense
    integral's (~1 min on 2 loaded cores)."""
    d = _synthetic()
    prior = IO.OrbitPrior(p_min=0.05, p_max=1.5, ti_sd=9.0, isotropic=False)  # the reference's prior
    dr = IO.sample(d, prior, seed=0, num_warmup=200, num_samples=200)
    wins = [(m["lo"], m["hi"]) for m in dr["modes"]]
    assert np.all(np.diff(np.ravel(wins)) >= 0) and 2 <= len(wins) <= 8  # disjoint, sorted
    assert any(lo <= np.log(0.3) <= hi for lo, hi in wins)  # the true period's alias is sampled
    got = np.array([m["weight"] for m in dr["modes"]])
    assert np.sum(got > 0.05) >= 3, got  # the case is multimodal
    lz = _dense_log_mass(d, prior, wins)
    ref = np.exp(lz - np.logaddexp.reduce(lz))
    print("weights: sampler", np.round(got, 4), "dense grid", np.round(ref, 4))
    assert np.max(np.abs(got - ref)) < 0.05
    # the full range, to check the grid's estimate of what the windows leave out
    cuts = np.linspace(np.log(prior.p_min), np.log(prior.p_max), 11)
    full = np.logaddexp.reduce(_dense_log_mass(d, prior, list(itertools.pairwise(cuts))))
    outside = 1.0 - np.exp(np.logaddexp.reduce(lz) - full)
    print(f"mass outside the windows: grid {dr['mass_outside']:.4f}, dense {outside:.4f}")
    assert abs(dr["mass_outside"] - outside) < 0.03
    assert dr["r_hat"] < 1.1 and len(dr["period"]) == 400  # 2 chains x 200 draws per window (1.085 seen)


def _sbc_ranks(d, prior, n_sims, seed, nuts):
    rng = np.random.default_rng(seed)
    ns = d.Ms.shape[1]
    names = ("period", "ecc", "inc", "omega", "node", "a", "A", "B", "F", "G")
    ranks = []
    for k in range(n_sims):
        p = float(np.exp(rng.uniform(np.log(prior.p_min), np.log(prior.p_max))))
        e, ph = rng.uniform(0, prior.e_max), rng.uniform()
        ti = IO.prior_draws(rng, prior, 1)[0]
        ds = rng.normal(0, 1, ns) * np.asarray(d.sd_own) * 3.0  # any ds: the posterior is flat in it
        a, inc, omega, node = (float(v) for v in O.elements_from_thiele_innes(*ti))
        truth = {"period": p, "ecc": e, "inc": inc, "omega": omega, "node": node, "a": a,
                 "A": ti[0], "B": ti[1], "F": ti[2], "G": ti[3]}
        M = np.concatenate([np.asarray(d.Ms), np.asarray(IO.orbit_columns(d, p, e, ph * p))], 1)
        y = M @ np.concatenate([ds, ti]) + rng.normal(size=len(d.y))
        dr = IO.sample(d._replace(y=y), prior, seed=seed + k, **nuts)
        thin = slice(None, None, max(1, len(dr["period"]) // 99))
        ranks.append([int(np.sum(dr[nm][thin][:99] < truth[nm])) for nm in names])
        print(f"SBC simulation {k}: {len(dr['modes'])} modes, ESS {dr['ess']:.0f}, ranks {ranks[-1]}", flush=True)
    return np.asarray(ranks), names


@pytest.mark.slow
def test_orbit_sbc():
    """SBC of the orbit posterior (the model's own generative process, on the geometry of
    one simulated target of the default card; the multi-mode sampler, period aliases
    included): PASS or INCONCLUSIVE, never FAIL.  ``ORBIT_SBC_SIMS`` (default 60: a PASS
    needs >= 59; ~7 min on 2 loaded cores) sets the size; the verdict prints how many
    simulations a PASS needs (``infer.sbc.verdict``)."""
    import os

    import scipy.stats as sps

    from diffastro_bayes.infer.sbc import n_bins_for, power_statement, verdict
    from diffastro_bayes.simulate.forward import simulate

    card = _card(size={}, gmag=15.0)
    g = S.orbit_geometry(simulate(card, seed=11), card)[0]
    d = S.orbit_data(g)
    thr = S.threshold(d, 0.3)
    # isotropic orientation, a uniform in [1, 5] x the threshold (the proposal's ti_sd ~ a_max)
    prior = IO.OrbitPrior(p_min=0.15, p_max=0.6, ti_sd=5.0 * thr, a_min=thr, a_max=5.0 * thr)
    n_sims = int(os.environ.get("ORBIT_SBC_SIMS", "60"))
    ranks, names = _sbc_ranks(d, prior, n_sims, seed=7, nuts={"num_warmup": 150, "num_samples": 200,
                                                             "num_chains": 1})
    n_bins = n_bins_for(n_sims, 99)
    counts = np.stack([np.bincount(r * n_bins // 100, minlength=n_bins) for r in ranks.T])
    p = sps.chisquare(counts, axis=1).pvalue
    v = verdict(n_sims, 99, len(names), float(min(1.0, len(p) * p.min())))
    print(f"orbit SBC, {n_sims} simulations, {n_bins} bins: {v['verdict']}; p per element:",
          dict(zip(names, np.round(p, 3))))
    print("rank counts per bin:", {nm: c.tolist() for nm, c in zip(names, counts)})
    print("mean rank / 99 (0.5 when calibrated):", dict(zip(names, np.round(ranks.mean(0) / 99, 3))))
    print(power_statement({**v, "n_sims": n_sims}))
    assert v["verdict"] != "FAIL"


@pytest.mark.slow
def test_orbit_recovered_at_ten_times_threshold():
    """Done-when (issue 14): an injected orbit of 10x the 3-sigma detection threshold is
    recovered with every element within 3 posterior sd in at least 18 of 20 cases
    (default card, 1 day, G = 15 targets, P = 0.3 d, e = 0.3): 2 seeds x 10 targets within
    0.05 deg of the centre (each seed a new field, frame, noise; the 10 targets of a seed
    share the frame's errors, which add a few % at most to an orbit's threshold: README "Injected
    orbits").  The period posterior has aliases (8 transits clustered by the 6 h spin):
    "within 3 sd" is judged in the mode that holds the true period
    (``orbit_study.recovery``), and that mode's posterior mass is printed."""
    ok, top, mass, recs = _recovery(range(2))
    print(f"orbit recovered within 3 sd (in the truth's mode): {sum(ok)} of {len(ok)}; the truth's mode the top "
          f"mode in {sum(top)}; its mass: median {np.median(mass):.3f}, min {np.min(mass):.3f}")
    for key in ("z_mode", "q_mode"):
        zs = [r[key] for r in recs if r[key] is not None]
        print(f"mean {key} per element over {len(zs)}:", {k: round(float(np.mean([z[k] for z in zs])), 2) for k in zs[0]})
    assert sum(ok) >= 18


def _recovery(seeds):
    """The cases of the test above for ``seeds``: (recovered, truth's mode on top, its mass,
    ``orbit_study.recovery``'s dict) lists."""
    from diffastro_bayes.simulate.forward import simulate

    base = _card(size={}, gmag=15.0, orbit={**ORBIT, "a_uas": 0.0}, n=10)
    g0 = S.orbit_geometry(simulate(base, seed=100), base)  # the card's geometry without an orbit
    thr = float(np.median([S.threshold(S.orbit_data(g), 0.3) for g in g0])) / C.UAS2RAD
    orbit = {"a_uas": 10.0 * thr, "period_d": 0.3, "ecc": 0.3, "inc_deg": 50.0, "omega_deg": 50.0,
             "node_deg": 110.0, "tperi_d": 0.1}
    card = cards.override(base, {"targets": {"orbit": orbit}})
    prior = IO.OrbitPrior(p_min=0.05, p_max=1.5, ti_sd=10.0 * thr * C.UAS2RAD)  # isotropic, a in [0, 20 thr]
    ok, top, mass, recs = [], [], [], []
    for seed in seeds:
        sim = simulate(card, seed=seed)
        for g in S.orbit_geometry(sim, card):
            dr = S.posterior(g, prior, seed=seed)
            rec = S.recovery(dr, S.truth_elements(sim, g.source_id))
            ok.append(rec["recovered"])
            top.append(rec["top"])
            mass.append(rec["mode_weight"])
            recs.append(rec)
            z = rec["z_mode"] or rec["z"]
            print(f"seed {seed} target {g.source_id}: threshold {thr:.0f} uas, a = {orbit['a_uas']:.0f} uas, "
                  f"{rec['n_modes']} modes (grid mass outside {dr['mass_outside']:.3f}), the truth's mode "
                  f"{rec['mode']} of mass {rec['mode_weight']:.3f} (top: {rec['top']}), {dr['divergences']} "
                  f"divergences, r_hat {dr['r_hat']:.3f}, ESS {dr['ess']:.0f}, mixture period z {rec['z']['period']:+.1f}; in the mode: " + " ".join(f"{k} {v:+.2f}" for k, v in z.items())
                  + "; quantile z: " + " ".join(f"{k} {v:+.2f}" for k, v in (rec["q_mode"] or {}).items()),
                  flush=True)
    return ok, top, mass, recs


def test_orbit_report_refuses_bad_input_in_one_line(tmp_path, capsys):
    """`python -m diffastro_bayes.report.orbits`: a missing parent folder or a one-transit
    baseline is one error line and exit status 2, nothing written."""
    from diffastro_bayes.report import orbits as R

    for argv in (["--out", str(tmp_path / "no" / "deep")], ["--out", str(tmp_path / "x"), "--transits", "1"]):
        with pytest.raises(SystemExit) as exc:
            R.main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "error:" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []
