"""``model.plate_coordinates``: the default (gnomonic + intra-frame rotation) against the
paper's literal Eq. 6 in field angles (plate/equations.py, docs/physics.md sec. 8).

On noiseless data (8 transits x 4 columns, G < 14; the default card's 24 h of field
rotation), the floor each choice leaves is measured independently of the package's
solver: a per-frame weighted least-squares affine map (numpy) from each frame's
calibrated coordinates onto the truth's reference-frame positions plus proper motion.
Then the MAP fit: it absorbs the field-angle floor into the proper motions (AL), which
the z-like errors show; its residuals do not.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from diffastro_bayes import cards, simulate
from diffastro_bayes.errors import CardError
from diffastro_bayes.infer import fit
from diffastro_bayes.physics import instrument
from diffastro_bayes.physics.constants import RAD2UAS
from diffastro_bayes.physics.geometry import rotate, to_tangent
from diffastro_bayes.plate import predict_local
from diffastro_bayes.plate.equations import predict_local_field_angles

NOISELESS = {"effects.noise": False, "scan.n_columns": 4, "scenario.gmag_max": 14.0,
             "observations.model": "all_2d",  # the floors below were measured with every AF window 2-D
             # and with the weakly informative 1000 mas/yr pm prior: the default card's population
             # prior (45 mas/yr) shrinks noiseless proper motions by ~(sd / 45 mas/yr)^2, which
             # alone gives ~0.24 sd rms here and would hide what the plate coordinates do
             "priors.pm.population": False}


@pytest.fixture(scope="module")
def sim():
    return simulate.simulate(cards.load_card("default", NOISELESS), seed=1)


def test_field_angle_plate_is_linear_in_field_angles():
    rng = np.random.default_rng(0)
    n = 50
    X, Y, eta_ref = rng.normal(size=n) * 3e-3, rng.normal(size=n) * 3e-3, rng.normal(size=n) * 1e-2
    plate = np.array([1.0 + 1e-4, 2e-5, 3e-6, -1e-5, 1.0 - 2e-4, -4e-6])
    leg = rng.normal(size=(n, 3))
    ca, cc = rng.normal(size=3) * 1e-8, rng.normal(size=3) * 1e-8
    eta, zeta = (np.asarray(a) for a in predict_local_field_angles(X, Y, plate, None, ca, cc, leg, eta_ref))
    # invert by hand: X = a x + b y + c with x = eta' - eta_ref, y = zeta'
    x, y = eta + leg @ ca - eta_ref, zeta + leg @ cc
    np.testing.assert_allclose(plate[0] * x + plate[1] * y + plate[2], X, rtol=0, atol=1e-17)  # rounding of the 2x2 inverse, 2e-6 uas
    np.testing.assert_allclose(plate[3] * x + plate[4] * y + plate[5], Y, rtol=0, atol=1e-17)  # rounding of the 2x2 inverse, 2e-6 uas
    same = predict_local(X, Y, plate, None, ca, cc, leg, eta_ref, np.ones(n), coords="field_angles")
    np.testing.assert_array_equal(np.asarray(same[0]), eta)
    with pytest.raises(CardError, match="plate_coordinates"):
        cards.load_card("default", {"model.plate_coordinates": "tangent"})


def lsq_floor(sim, coords):
    """rms (AL, AC) and max [uas] of the best per-frame affine plate onto the truth."""
    cd, od, tr = sim["constant_data"], sim["observed_data"], sim["truth"]
    src, fr = cd["source_idx"].values, cd["frame_idx"].values
    fov, row, col = cd["fov_idx"].values, cd["ccd_row_idx"].values, cd["ccd_col_idx"].values
    leg = np.asarray(instrument.legendre_star(jnp.asarray(cd["mu"].values)))
    eta = od["eta"].values + np.sum(tr["cal_al"].values[fov, row, col] * leg, -1)
    zeta = od["zeta"].values + np.sum(tr["cal_ac"].values[fov, row, col] * leg, -1)
    eref = cd["frame_eta_ref"].values[fr]
    t = cd["t"].values
    if coords == "gnomonic":
        spin = float(cd["field_rotation_rate"]) * (t - cd["frame_t"].values[fr])
        x, y = (np.asarray(a) for a in rotate(*to_tangent(eta, zeta, eref), spin))
    else:
        x, y = eta - eref, zeta
    assert np.all(np.bincount(src) == cd.sizes["frame"])  # every star in every frame, frame 0 included
    m0 = fr == 0
    X0, Y0 = np.zeros(cd.sizes["source"]), np.zeros(cd.sizes["source"])
    X0[src[m0]], Y0[src[m0]] = x[m0], y[m0]
    dt = t - cd["frame_t"].values[0]
    target = (X0[src] + tr["pm_eta"].values[src] * dt, Y0[src] + tr["pm_zeta"].values[src] * dt)
    res = np.zeros((2, len(x)))
    for k in np.unique(fr):
        m = fr == k
        M = np.stack([x[m], y[m], np.ones(m.sum())], 1)
        for i, (tg, s) in enumerate(zip(target, (cd["sigma_eta"].values, cd["sigma_zeta"].values))):
            w = 1.0 / s[m]
            coef = np.linalg.lstsq(M * w[:, None], tg[m] * w, rcond=None)[0]
            res[i, m] = tg[m] - M @ coef
    res *= RAD2UAS
    return np.sqrt(np.mean(res**2, axis=1)), np.abs(res).max()


def test_misfit_floor_of_each_choice(sim):
    """Measured 2026-12-15 (this config; the default card gives the same to 0.3 uas):
    gnomonic + rotation 0.45 / 0.43 uas rms (AL / AC); field angles 13.5 / 5.4 uas rms,
    61 uas max (all 10.2 uas rms)."""
    (g_al, g_ac), _ = lsq_floor(sim, "gnomonic")
    np.testing.assert_allclose(np.sqrt(np.mean(sim["truth/effects"]["model_misfit_eta"].values ** 2)) * RAD2UAS,
                               g_al, rtol=0.05)  # the simulator's own misfit, independently
    (f_al, f_ac), f_max = lsq_floor(sim, "field_angles")
    print(f"\nmisfit floor: gnomonic {g_al:.2f} / {g_ac:.2f} uas rms; field angles {f_al:.2f} / {f_ac:.2f} uas rms, "
          f"max {f_max:.1f} uas")
    assert g_al < 1.0 and g_ac < 1.0
    assert 5.0 < f_al < 30.0 and 2.0 < f_ac < 15.0 and f_max > 30.0


def test_fit_in_field_angles_moves_the_floor_into_proper_motions(sim):
    """Noiseless data: the MAP fit with field angles reproduces the data about as well
    as the default (the star parameters absorb the slowly changing distortion), but its
    AL proper motions are off by ~0.5 posterior sd rms (default: < 0.05)."""
    card0 = cards.load_card("default", NOISELESS)
    err = {}
    for coords in ("gnomonic", "field_angles"):
        card = cards.override(card0, {"model.plate_coordinates": coords})
        res = fit.solve_map(sim, card)
        assert res.layout.plate_coordinates == coords
        truth = fit.truth_in_gauge(res, sim["truth"].to_dataset())
        d = (np.asarray(res.params["pm_eta"]) - np.asarray(truth["pm_eta"])) / np.asarray(res.sd()["pm_eta"])
        err[coords] = float(np.sqrt(np.mean(d**2)))
        print(f"\n{coords}: AL proper-motion error / sd, rms {err[coords]:.3f}")
    assert err["gnomonic"] < 0.1
    assert err["field_angles"] > 0.3 and err["field_angles"] > 5 * err["gnomonic"]
