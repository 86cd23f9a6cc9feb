"""EPSL scanning law: attitude, frame epochs, the NEP on every scan circle."""

import jax.numpy as jnp
import numpy as np
import pytest

from diffastro_bayes import cards
from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics import scanning


@pytest.fixture(scope="module")
def law():
    return scanning.build_scan(cards.load_card("default"))


def test_attitude_is_a_rotation(law):
    A = np.asarray(law.attitude(jnp.linspace(0, 1, 7)))
    np.testing.assert_allclose(A @ np.swapaxes(A, -1, -2), np.broadcast_to(np.eye(3), A.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(A), 1.0, atol=1e-14)


def test_frames_cross_the_nep_at_their_column(law):
    A = law.attitude(jnp.asarray(law.frame_t))
    eta, zeta = scanning.field_angles(jnp.asarray(scanning.NEP_ICRS), A, jnp.asarray(law.frame_fov), law.basic_angle)
    # the frame epoch is the NEP's crossing of the column's fiducial line: 1e-3 uas
    assert np.max(np.abs(np.asarray(eta) - law.frame_eta_ref)) < 1e-3 * C.UAS2RAD
    # EPSL: the spin axis lies in the ecliptic, so every scan circle contains the ecliptic pole
    assert np.max(np.abs(np.asarray(zeta))) < 1e-3 * C.UAS2RAD


def test_transits_alternate_fovs_over_a_day(law):
    assert law.n_frames == 64
    assert list(law.frame_fov[::8]) == [0, 1, 0, 1, 0, 1, 0, 1]
    t_tr = law.frame_t[::8] * C.DAYSEC
    # following FoV sees the NEP Gamma/omega after the preceding one (6393.8 s at the GPDB rate)
    gap = law.basic_angle / (law.omega / C.DAYSEC)
    np.testing.assert_allclose(t_tr[1] - t_tr[0], gap, rtol=2e-4)
    # one revolution = 2 pi / omega (~6 h); 8 transits span ~20 h of the 24 h
    np.testing.assert_allclose(t_tr[2] - t_tr[0], 2 * np.pi / (law.omega / C.DAYSEC), rtol=2e-4)
    # successive AF columns 4.42 s apart (the paper's card value)
    np.testing.assert_allclose(np.diff(law.frame_t[:8]) * C.DAYSEC, 4.42, rtol=1e-4)


def test_scan_direction_turns_with_the_sun(law):
    # the EPSL field rotates about the ecliptic pole at the Sun's mean motion, ~0.986 deg/day
    lam = scanning.nominal_sun_longitude(law.d0 + np.array([0.0, 1.0]))
    assert float(lam[1] - lam[0]) / C.DEG2RAD == pytest.approx(0.986, abs=0.04)
