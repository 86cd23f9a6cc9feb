"""Noise model (Abbas et al. 2017, Table 1) and focal-plane geometry."""

import numpy as np
import pytest

from diffastro_bayes import errors
from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics import instrument

# Table 1 transcribed from the paper (seed text), micro-arcseconds per CCD observation
PAPER_TABLE1 = {10: (71, 367), 11: (79, 411), 12: (60, 311), 13: (95, 493), 14: (151, 1603),
                15: (240, 2642), 16: (383, 4950)}


def test_noise_reproduces_table1_exactly():
    g = np.array(sorted(PAPER_TABLE1), dtype=float)
    al, ac = instrument.noise_sigma(g)
    np.testing.assert_allclose(al / C.UAS2RAD, [PAPER_TABLE1[k][0] for k in sorted(PAPER_TABLE1)], rtol=1e-12)
    np.testing.assert_allclose(ac / C.UAS2RAD, [PAPER_TABLE1[k][1] for k in sorted(PAPER_TABLE1)], rtol=1e-12)


def test_noise_interpolates_log_linearly_between_magnitudes():
    al, ac = instrument.noise_sigma(np.array([13.5, 15.25]))
    np.testing.assert_allclose(al[0] / C.UAS2RAD, np.sqrt(95 * 151), rtol=1e-12)  # geometric mean at mid-point
    np.testing.assert_allclose(ac[1] / C.UAS2RAD, 2642 * (4950 / 2642) ** 0.25, rtol=1e-12)


def test_noise_outside_table_is_an_error_unless_extrapolating():
    with pytest.raises(errors.MagnitudeRangeError, match="outside the noise model"):
        instrument.noise_sigma([9.5])
    with pytest.raises(errors.MagnitudeRangeError, match="outside the noise model"):
        instrument.noise_sigma([16.01])
    al, _ = instrument.noise_sigma([17.0], allow_extrapolation=True)
    assert al[0] / C.UAS2RAD == pytest.approx(383 * 383 / 240, rel=1e-12)


def test_focal_plane_geometry():
    # mu runs over [13.5, 1979.5] across each row, continuous, and inverts exactly
    for row in range(1, 8):
        lo = float(instrument.row_zeta(row) - 0.5 * instrument.ROW_PITCH_RAD)
        hi = float(instrument.row_zeta(row) + 0.5 * instrument.ROW_PITCH_RAD)
        assert float(instrument.mu_of_zeta(lo, row)) == pytest.approx(C.MU_MIN)
        assert float(instrument.mu_of_zeta(hi, row)) == pytest.approx(C.MU_MAX)
        mid = 0.5 * (lo + hi)
        assert int(instrument.row_of_zeta(mid)) == row
        assert float(instrument.zeta_of_mu(instrument.mu_of_zeta(mid, row), row)) == pytest.approx(mid, abs=1e-18)
    # 7 rows x (1966 px x 176.798 mas + 9 arcsec gap) = 0.693 deg, as the GPDB's 0.69079 deg
    assert 7 * instrument.ROW_PITCH_RAD / C.DEG2RAD == pytest.approx(0.6934, abs=1e-3)
    # AF5 (index 4) at eta = 0, AF1 crossed first (largest eta)
    assert float(instrument.column_eta(4, 1e-3)) == 0.0 and float(instrument.column_eta(0, 1e-3)) > 0


def test_shifted_legendre_basis():
    mu = np.array([C.MU_MIN, C.MU_MIN + C.MU_SPAN / 2, C.MU_MAX])
    L = np.asarray(instrument.legendre_star(mu))
    np.testing.assert_allclose(L, [[1, -1, 1], [1, 0, -0.5], [1, 1, 1]], atol=1e-14)
    # orthogonal on [0, 1]
    x = np.linspace(0, 1, 20001)
    Lx = np.asarray(instrument.legendre_star(C.MU_MIN + C.MU_SPAN * x))
    gram = np.trapezoid(Lx[:, :, None] * Lx[:, None, :], x, axis=0)
    np.testing.assert_allclose(gram, np.diag([1, 1 / 3, 1 / 5]), atol=1e-6)
