"""Tests for physics.catalogue (synthetic NEP field) and io.catalogue (ECSV/CSV files)."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from diffastro_bayes.errors import CatalogueError
from diffastro_bayes.io.catalogue import load_catalogue, save_catalogue
from diffastro_bayes.physics.catalogue import (
    Catalogue,
    expected_count,
    in_window,
    synthetic_field,
    window_coordinates,
)
from diffastro_bayes.physics.constants import DEG2RAD, MAS2RAD, MASYR2RADDAY

# the paper's NEP window: 0.6 deg x 0.4 deg (0.24 deg^2)
WINDOW = dict(
    center_ra=270.0 * DEG2RAD,
    center_dec=66.56071 * DEG2RAD,
    position_angle=0.7,
    width_al=0.6 * DEG2RAD,
    width_ac=0.4 * DEG2RAD,
)


def field(seed, **kw):
    return synthetic_field(np.random.default_rng(seed), **{**WINDOW, **kw})


@pytest.fixture(scope="module")
def many_fields():
    return [field(seed) for seed in range(200)]


# --- synthetic field -------------------------------------------------------------------
def test_determinism():
    a, b, c = field(123), field(123), field(124)
    for name in ("source_id", "ra", "dec", "pmra", "pmdec", "parallax", "gmag"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert len(a) != len(c) or not np.array_equal(a.ra, c.ra)


def test_expected_count_law():
    lam13 = expected_count(width_al=WINDOW["width_al"], width_ac=WINDOW["width_ac"], gmag_max=13.0)
    assert lam13 == pytest.approx(37.0, rel=1e-12)
    lam16 = expected_count(width_al=WINDOW["width_al"], width_ac=WINDOW["width_ac"])
    # 37 * (10**0.9 - 10**-1.17) / (1 - 10**-1.17)
    assert lam16 == pytest.approx(37.0 * (10**0.9 - 10**-1.17) / (1 - 10**-1.17), rel=1e-12)
    assert 290.0 < lam16 < 330.0
    # density option: 154 deg^-2 in 0.24 deg^2 -> 36.96; doubles with the area
    dens = expected_count(
        width_al=WINDOW["width_al"], width_ac=WINDOW["width_ac"], gmag_max=13.0,
        density_g13_per_deg2=154.0,
    )
    assert dens == pytest.approx(154.0 * 0.24, rel=1e-12)
    dens2 = expected_count(
        width_al=2 * WINDOW["width_al"], width_ac=WINDOW["width_ac"], gmag_max=13.0,
        density_g13_per_deg2=154.0,
    )
    assert dens2 == pytest.approx(2 * dens, rel=1e-12)
    # n_g13 does not scale with the area
    big = expected_count(width_al=2 * WINDOW["width_al"], width_ac=WINDOW["width_ac"], gmag_max=13.0)
    assert big == pytest.approx(37.0, rel=1e-12)
    with pytest.raises(ValueError, match="gmag_min must be < 13"):
        expected_count(width_al=0.01, width_ac=0.01, gmag_min=13.5)


def test_counts_g13_mean_and_poisson_scatter(many_fields):
    n13 = np.array([np.count_nonzero(c.gmag < 13.0) for c in many_fields])
    mean, var = n13.mean(), n13.var(ddof=1)
    se = math.sqrt(37.0 / n13.size)
    assert abs(mean - 37.0) < 3 * se, (mean, se)
    # Poisson: var/mean = 1; with 200 seeds its sd is ~sqrt(2/199) ~ 0.1
    assert 0.6 < var / mean < 1.5, var / mean


def test_total_count_g16(many_fields):
    nt = np.array([len(c) for c in many_fields])
    assert 250.0 < nt.mean() < 360.0, nt.mean()
    lam = expected_count(width_al=WINDOW["width_al"], width_ac=WINDOW["width_ac"])
    assert abs(nt.mean() - lam) < 3 * math.sqrt(lam / nt.size)


def test_all_inside_window_and_mag_bounds(many_fields):
    for c in many_fields[:50]:
        assert in_window(c, **WINDOW).all()
        assert np.all((c.gmag >= 10.0) & (c.gmag <= 16.0))
        assert np.all(np.diff(c.gmag) >= 0.0)
        np.testing.assert_array_equal(c.source_id, np.arange(1, len(c) + 1))
        assert np.all((c.ra >= 0.0) & (c.ra < 2 * math.pi))
        np.testing.assert_array_equal(c.parallax, 0.0)


def test_window_fills_rectangle():
    c = field(5, n_g13=3700.0)
    u_al, u_ac, ok = window_coordinates(
        c.ra, c.dec, WINDOW["center_ra"], WINDOW["center_dec"], WINDOW["position_angle"]
    )
    assert ok.all()
    assert np.max(np.abs(u_al)) == pytest.approx(0.5 * WINDOW["width_al"], rel=1e-3)
    assert np.max(np.abs(u_ac)) == pytest.approx(0.5 * WINDOW["width_ac"], rel=1e-3)
    # a narrower window (or the same one rotated by 90 deg) rejects stars
    assert not in_window(c, **{**WINDOW, "width_al": 0.3 * DEG2RAD}).all()
    assert not in_window(c, **{**WINDOW, "position_angle": WINDOW["position_angle"] + math.pi / 2}).all()
    # rotating by 180 deg gives the same rectangle
    assert in_window(c, **{**WINDOW, "position_angle": WINDOW["position_angle"] + math.pi}).all()


def test_position_angle_orientation():
    # position angle 0: the along side points north (eta); 90 deg: east (xi)
    kw = dict(center_ra=1.0, center_dec=0.2, width_al=0.02, width_ac=0.002)
    for pa, along_dec in ((0.0, True), (math.pi / 2, False)):
        c = synthetic_field(np.random.default_rng(0), position_angle=pa, n_g13=500.0, **kw)
        ddec = np.ptp(c.dec)
        dra = np.ptp(c.ra) * math.cos(0.2)
        assert (ddec > 5 * dra) == along_dec


def test_in_window_far_hemisphere():
    cat = Catalogue(
        source_id=np.array([1, 2], dtype=np.int64),
        ra=np.array([WINDOW["center_ra"], WINDOW["center_ra"] + math.pi]),
        dec=np.array([WINDOW["center_dec"], -WINDOW["center_dec"]]),
        pmra=np.zeros(2), pmdec=np.zeros(2), parallax=np.zeros(2), gmag=np.array([12.0, 12.0]),
    )
    np.testing.assert_array_equal(in_window(cat, **WINDOW), [True, False])


def test_proper_motion_distribution():
    c = field(7, n_g13=3700.0)  # ~31000 stars
    mu = np.hypot(c.pmra, c.pmdec) / MASYR2RADDAY
    assert len(c) > 25000
    assert 12.0 < np.median(mu) < 30.0
    assert np.percentile(mu, 99) > 100.0
    assert mu.max() <= 1000.0 * (1 + 1e-12)
    # isotropic directions
    assert abs(np.mean(c.pmra / MASYR2RADDAY / mu)) < 0.03
    assert abs(np.mean(c.pmdec / MASYR2RADDAY / mu)) < 0.03


def test_parallax_option():
    c = field(3, parallax=True, n_g13=370.0)
    plx_mas = c.parallax / MAS2RAD
    assert np.all(plx_mas > 0.0)
    assert 0.8 < np.median(plx_mas) < 1.25


def test_catalogue_select_and_immutability():
    c = field(11)
    sel = c.select(c.gmag < 13.0)
    assert len(sel) == np.count_nonzero(c.gmag < 13.0)
    assert np.all(sel.gmag < 13.0)
    sub = c.select(np.array([0, 2]))
    np.testing.assert_array_equal(sub.source_id, [1, 3])
    with pytest.raises(ValueError):
        c.ra[0] = 0.0
    with pytest.raises(AttributeError):
        c.ra = np.zeros(len(c))
    with pytest.raises(CatalogueError, match="length"):
        Catalogue(source_id=[1, 2], ra=[0.0], dec=[0.0, 0.0], pmra=[0.0, 0.0],
                  pmdec=[0.0, 0.0], parallax=[0.0, 0.0], gmag=[1.0, 2.0])


def test_to_table_units():
    c = field(2, parallax=True)
    t = c.to_table()
    assert t.colnames == ["source_id", "ra", "dec", "pmra", "pmdec", "parallax", "phot_g_mean_mag"]
    assert str(t["ra"].unit) == "deg" and str(t["dec"].unit) == "deg"
    assert t["pmra"].unit.to_string() == "mas / yr"
    assert str(t["parallax"].unit) == "mas" and str(t["phot_g_mean_mag"].unit) == "mag"
    assert t["source_id"].dtype == np.int64
    np.testing.assert_allclose(t["ra"], np.degrees(c.ra), rtol=1e-14)
    np.testing.assert_allclose(t["pmdec"], c.pmdec / MASYR2RADDAY, rtol=1e-14)


# --- files --------------------------------------------------------------------------------
def assert_same(a, b, rtol=1e-12):
    np.testing.assert_array_equal(a.source_id, b.source_id)
    for name in ("ra", "dec", "pmra", "pmdec", "parallax", "gmag"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=rtol, atol=0)


def test_ecsv_round_trip(tmp_path):
    c = field(9, parallax=True)
    p = tmp_path / "cat.ecsv"
    save_catalogue(c, p)
    assert_same(c, load_catalogue(p))
    # overwrite atomically: no temporary files left behind
    save_catalogue(c.select(c.gmag < 12), p)
    assert len(load_catalogue(p)) == np.count_nonzero(c.gmag < 12)
    assert os.listdir(tmp_path) == ["cat.ecsv"]
    with pytest.raises(CatalogueError, match="must end in .ecsv"):
        save_catalogue(c, tmp_path / "cat.csv")


def test_ecsv_unit_conversion(tmp_path):
    import astropy.units as u

    c = field(4, parallax=True)
    t = c.to_table()
    t["ra"] = t["ra"].quantity.to(u.rad)
    t["pmra"] = t["pmra"].quantity.to(u.arcsec / u.yr)
    t["pmdec"] = t["pmdec"].quantity.to(u.rad / u.day)
    t["parallax"] = t["parallax"].quantity.to(u.uarcsec)
    p = tmp_path / "units.ecsv"
    t.write(p, format="ascii.ecsv")
    assert_same(c, load_catalogue(p))

    t["dec"].unit = u.m
    t.write(p, format="ascii.ecsv", overwrite=True)
    with pytest.raises(CatalogueError, match="column 'dec' has unit 'm', not convertible"):
        load_catalogue(p)


def write_csv(path, rows, header="source_id,ra,dec,pmra,pmdec,parallax,phot_g_mean_mag"):
    path.write_text(header + "\n" + "".join(r + "\n" for r in rows))
    return path


def test_csv_plain_columns(tmp_path):
    p = write_csv(tmp_path / "g.csv", [
        "4611686018427387905,270.5,66.5,10.0,-20.0,1.5,12.25",
        "2,269.9,66.6,0.0,3.0,-0.2,15.5",
    ])
    c = load_catalogue(p)
    np.testing.assert_array_equal(c.source_id, [4611686018427387905, 2])
    np.testing.assert_allclose(c.ra, np.radians([270.5, 269.9]), rtol=1e-15)
    np.testing.assert_allclose(c.dec, np.radians([66.5, 66.6]), rtol=1e-15)
    np.testing.assert_allclose(c.pmra, np.array([10.0, 0.0]) * MASYR2RADDAY, rtol=1e-15)
    np.testing.assert_allclose(c.pmdec, np.array([-20.0, 3.0]) * MASYR2RADDAY, rtol=1e-15)
    np.testing.assert_allclose(c.parallax, np.array([1.5, -0.2]) * MAS2RAD, rtol=1e-15)
    np.testing.assert_allclose(c.gmag, [12.25, 15.5])

    q = write_csv(tmp_path / "noplx.CSV", ["1,10.0,-5.0,1.0,2.0,13.0"],
                  header="source_id,ra,dec,pmra,pmdec,phot_g_mean_mag")
    np.testing.assert_array_equal(load_catalogue(q).parallax, [0.0])


GOOD = "1,270.0,66.5,1.0,2.0,0.5,12.0"


@pytest.mark.parametrize(
    "rows, header, match",
    [
        (["1,270.0,66.5,1.0,2.0,0.5,12.0"], "source_id,ra,dec,pmdec,parallax,phot_g_mean_mag,x",
         r"missing required column\(s\): pmra$"),
        (["1,270.0,66.5,1.0"], "source_id,ra,dec,parallax",
         r"missing required column\(s\): pmra, pmdec, phot_g_mean_mag"),
        ([], None, "empty catalogue"),
        ([GOOD, "2,nan,66.5,1.0,2.0,0.5,12.0", "3,nan,66.5,1.0,2.0,0.5,12.0"], None,
         r"column 'ra' has 2 NaN/inf"),
        ([GOOD, "2,270.0,66.5,inf,2.0,0.5,12.0"], None, r"column 'pmra' has 1 NaN/inf"),
        ([GOOD, "2,270.0,66.5,1.0,2.0,,12.0"], None, r"column 'parallax' has 1 NaN/inf/missing"),
        ([GOOD, "7,270.0,66.5,1.0,2.0,0.5,12.0", "7,270.1,66.5,1.0,2.0,0.5,12.0"], None,
         "duplicated source_id 7"),
        ([GOOD, "2,270.0,91.0,1.0,2.0,0.5,12.0"], None, r"dec outside \[-90, 90\] deg"),
        ([GOOD, "2,-10.0,60.0,1.0,2.0,0.5,12.0"], None, r"ra outside \[0, 360\] deg"),
        ([GOOD, "2.5,270.0,60.0,1.0,2.0,0.5,12.0"], None, "source_id' must hold integers"),
        ([GOOD, "abc,270.0,60.0,1.0,2.0,0.5,12.0"], None, "source_id' must hold integers"),
        ([GOOD, "2,270.0,north,1.0,2.0,0.5,12.0"], None, "column 'dec' is not numeric"),
    ],
)
def test_validation_errors(tmp_path, rows, header, match):
    p = write_csv(tmp_path / "bad.csv", rows,
                  header=header or "source_id,ra,dec,pmra,pmdec,parallax,phot_g_mean_mag")
    with pytest.raises(CatalogueError, match=match):
        load_catalogue(p)


def test_file_errors(tmp_path):
    with pytest.raises(CatalogueError, match="catalogue file not found"):
        load_catalogue(tmp_path / "nope.ecsv")
    txt = tmp_path / "cat.txt"
    txt.write_text("source_id,ra\n1,2\n")
    with pytest.raises(CatalogueError, match="unknown catalogue format '.txt'"):
        load_catalogue(txt)
    bad = tmp_path / "bad.ecsv"
    bad.write_text("this is not ECSV\n1 2 3\n")
    with pytest.raises(CatalogueError, match="cannot read .* as ECSV"):
        load_catalogue(bad)
    assert issubclass(CatalogueError, ValueError)


def test_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.ecsv"
    bad.write_text("# %ECSV 1.0\n# ---\n# datatype:\n# - {name: a\n")
    with pytest.raises(CatalogueError) as info:
        load_catalogue(bad)
    assert "\n" not in str(info.value)


# --- property: any centre (poles, ra wrap) and orientation --------------------------------
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    ra0=st.floats(0.0, 2 * math.pi, exclude_max=True),
    dec0=st.floats(-math.pi / 2, math.pi / 2),
    pa=st.floats(-2 * math.pi, 2 * math.pi),
    w_al=st.floats(1e-5, 0.05),
    w_ac=st.floats(1e-5, 0.05),
)
def test_window_property(seed, ra0, dec0, pa, w_al, w_ac):
    win = dict(center_ra=ra0, center_dec=dec0, position_angle=pa, width_al=w_al, width_ac=w_ac)
    c = synthetic_field(np.random.default_rng(seed), n_g13=20.0, gmag_max=14.0, **win)
    assert in_window(c, **win).all()
    assert np.all((c.ra >= 0.0) & (c.ra < 2 * math.pi))
    assert np.all(np.abs(c.dec) <= math.pi / 2)
    assert np.all((c.gmag >= 10.0) & (c.gmag <= 14.0))
