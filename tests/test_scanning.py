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


# --- which ecliptic ---------------------------------------------------------------------------


def test_obliquity_is_the_iau1976_value_at_j2000():
    erfa = pytest.importorskip("erfa")
    assert C.OBLIQUITY_RAD == pytest.approx(erfa.obl80(2451545.0, 0.0), abs=1e-14)  # 84381.448"
    assert abs(erfa.obl06(2451545.0, 0.0) / C.AS2RAD - 84381.406) < 1e-6  # IAU 2006: not ours


def test_catalogue_stars_in_astropys_ecliptic_frame():
    """Stars of a synthetic field about the NEP and a spread of all-sky directions: our
    ecliptic coordinates equal astropy's CustomBarycentricEcliptic with our obliquity to
    1 uas, and differ from its BarycentricMeanEcliptic (IAU 2006, J2000 mean equator) by
    one rotation of less than 42 mas (the poles are 41.0 mas apart)."""
    import astropy.units as u
    from astropy.coordinates import BarycentricMeanEcliptic, CustomBarycentricEcliptic, SkyCoord

    from diffastro_bayes.physics.catalogue import synthetic_field

    nep_ra, nep_dec = np.arctan2(scanning.NEP_ICRS[1], scanning.NEP_ICRS[0]), np.arcsin(scanning.NEP_ICRS[2])
    cat = synthetic_field(np.random.default_rng(5), center_ra=float(nep_ra), center_dec=float(nep_dec),
                          position_angle=0.3, width_al=0.01, width_ac=0.01, gmag_max=13.0)
    rng = np.random.default_rng(6)
    ra = np.concatenate([cat.ra, rng.uniform(0, 2 * np.pi, 50)])
    dec = np.concatenate([cat.dec, np.arcsin(rng.uniform(-1, 1, 50))])
    lon, lat = scanning.ecliptic_lonlat(ra, dec)
    c = SkyCoord(ra=ra * u.rad, dec=dec * u.rad, frame="icrs")
    ours = SkyCoord(lon=lon * u.rad, lat=lat * u.rad, frame=CustomBarycentricEcliptic(obliquity=84381.448 * u.arcsec))
    astro = c.transform_to(CustomBarycentricEcliptic(obliquity=84381.448 * u.arcsec))
    assert np.max(astro.separation(ours).to_value(u.uas)) < 1.0
    assert len(cat) > 0 and abs(np.degrees(lat[: len(cat)]).min()) > 89.0  # the field lies at the pole
    mean = c.transform_to(BarycentricMeanEcliptic(equinox="J2000"))
    d = SkyCoord(lon=mean.lon, lat=mean.lat, frame=CustomBarycentricEcliptic(obliquity=84381.448 * u.arcsec))
    sep = d.separation(ours).to_value(u.uas)
    assert np.all(sep < 42_000.0) and sep.max() > 30_000.0  # one rotation by ~41.6 mas
    pole = SkyCoord(lon=0 * u.deg, lat=90 * u.deg, frame=BarycentricMeanEcliptic(equinox="J2000")).icrs
    nep = SkyCoord(x=scanning.NEP_ICRS[0], y=scanning.NEP_ICRS[1], z=scanning.NEP_ICRS[2],
                   representation_type="cartesian", frame="icrs")
    assert pole.separation(nep).to_value(u.uas) == pytest.approx(40_999.4, abs=1.0)
