"""Star catalogues: the :class:`Catalogue` arrays, the field window and a synthetic NEP star field.

Files are read and written by :mod:`diffastro_bayes.io.catalogue`.

Edge code (numpy + astropy, no jax).  A :class:`Catalogue` holds float64 arrays in
internal units (``docs/design.md``): ``ra``, ``dec`` in rad (ICRS), ``pmra`` =
mu_alpha* = mu_alpha cos(dec) and ``pmdec`` in rad/day, ``parallax`` in rad, ``gmag``
in mag, plus an int64 ``source_id``.  Files use the Gaia archive column names and
units (``source_id``, ``ra`` [deg], ``dec`` [deg], ``pmra`` [mas/yr], ``pmdec``
[mas/yr], ``parallax`` [mas], ``phot_g_mean_mag`` [mag]).

The field window
----------------
The field is a rectangle in the tangent plane (gnomonic projection, ERFA ``tpxes`` /
``tpsts`` conventions, standard coordinates xi towards east and eta towards north)
about ``(center_ra, center_dec)``.  It has side ``width_al`` along the unit vector
``(xi, eta) = (sin p, cos p)``, ``p = position_angle`` measured from north through
east, and side ``width_ac`` perpendicular to it.  All angles are rad.  Widths are
tangent-plane (gnomonic) lengths; the window "area" used for star densities is the
tangent-plane area ``width_al * width_ac`` (for a 0.6 deg x 0.4 deg field this differs
from the solid angle by ~1e-5 relative) and positions are drawn uniformly in the
tangent plane (the sky density then varies as cos^3 of the distance from the centre:
again ~1e-5 for fields of a degree).

:func:`describe_window` says a window in degrees (for messages and the README).

Epochs
------
:func:`propagate` moves a catalogue by a time along each star's straight-line space
motion (zero radial velocity), as the simulator moves it during the scan; reading a
catalogue uses it to bring positions from their ``ref_epoch`` to the scan start.

Magnitude-count law (``docs/physics.md`` sec. 7)
-----------------------------------------------------
The cumulative count per deg^2, N(<G), is piecewise log-linear in G::

    log10 N(<G) = log10 N13 + 0.39 (G - 13)   for G <= 13
    log10 N(<G) = log10 N13 + 0.30 (G - 13)   for G >  13

The 0.39 dex/mag slope (G 10..13) is the Gaia DR3 (G < 10) count extrapolated to the
paper's 37 stars with G < 13 in 0.24 deg^2 (154 deg^-2); the 0.30 dex/mag slope
(G 13..16) reproduces the UNVERIFIED extrapolation N(<16) ~ 1400 deg^-2, i.e. ~300
stars with G < 16 in 0.24 deg^2 (this law gives 312 for 10 <= G < 16).  Outside
10..16 the end slopes are extrapolated.

Normalisation: the EXPECTED number of stars with ``gmag_min <= G < 13`` in the window
is ``n_g13`` (default 37, the paper's count in its 0.24 deg^2 window), whatever the
window area.  To keep the paper's *density* in a window of another area pass
``density_g13_per_deg2=154`` (stars with ``gmag_min <= G < 13`` per deg^2); it takes
precedence over ``n_g13``.  ``gmag_min`` must therefore be below 13.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from diffastro_bayes.errors import CatalogueError
from diffastro_bayes.physics.constants import DEG2RAD, MAS2RAD, MASYR2RADDAY

__all__ = [
    "Catalogue",
    "CatalogueError",
    "synthetic_field",
    "pm_component_rms",
    "expected_count",
    "in_window",
    "window_coordinates",
    "describe_window",
    "propagate",
    "parallax_median_mas",
    "SLOPE_BRIGHT",
    "SLOPE_FAINT",
    "G_PIVOT",
    "PAPER_N_G13",
    "PAPER_WINDOW_DEG2",
    "PAPER_DENSITY_G13_PER_DEG2",
]

# --- magnitude-count law [docs/physics.md sec. 7] ----------------------------------------
G_PIVOT = 13.0  # mag: normalisation magnitude (paper: 37 stars with G < 13)
SLOPE_BRIGHT = 0.39  # dex/mag, d log10 N(<G) / dG for G <= 13 (G 10..13, D)
SLOPE_FAINT = 0.30  # dex/mag for G > 13 (G 13..16, UNVERIFIED extrapolation)
PAPER_N_G13 = 37.0  # stars with G < 13 in the paper's window [AB]
PAPER_WINDOW_DEG2 = 0.6 * 0.4  # deg^2 (0.6 deg x 0.4 deg) [AB]
PAPER_DENSITY_G13_PER_DEG2 = PAPER_N_G13 / PAPER_WINDOW_DEG2  # ~154 deg^-2

RAD2_TO_DEG2 = (1.0 / DEG2RAD) ** 2

# Parallax option (docs/physics.md sec. 7): lognormal about a median that falls with G,
# median(G) = 1 mas x 10^(-0.12 (G - 13)), log-sigma 0.7.  A homogeneous population in
# Euclidean space gives 0.2 dex/mag; at the NEP (b = +29.8 deg) a faint sample reaches out
# of the thin disc and is made of ever more luminous stars, which flattens the fall.  The
# anchor and slope are round numbers (UNVERIFIED against a Galactic model or Gaia counts);
# G 10: 2.3 mas (Hipparcos, V < 10, 5-15 deg from the NEP: median 4.6 mas), G 16: 0.44 mas.
PARALLAX_MEDIAN_MAS = 1.0  # at G_PIVOT
PARALLAX_SLOPE_DEX = 0.12  # dex/mag
PARALLAX_SIGMA_LN = 0.7


def parallax_median_mas(gmag):
    """Median parallax [mas] of the synthetic field's stars of magnitude ``gmag``."""
    return PARALLAX_MEDIAN_MAS * 10.0 ** (-PARALLAX_SLOPE_DEX * (np.asarray(gmag, float) - G_PIVOT))

# =====================================================================================
# Catalogue
# =====================================================================================
_FIELDS = ("source_id", "ra", "dec", "pmra", "pmdec", "parallax", "gmag")


@dataclass(frozen=True, eq=False)
class Catalogue:
    """Stars in internal units; arrays are 1-D, equal length, copied and read-only.

    ``source_id`` int64; ``ra``, ``dec`` rad (ICRS); ``pmra`` = mu_alpha* (rad/day,
    includes cos dec); ``pmdec`` rad/day; ``parallax`` rad; ``gmag`` mag.
    """

    source_id: np.ndarray
    ra: np.ndarray
    dec: np.ndarray
    pmra: np.ndarray
    pmdec: np.ndarray
    parallax: np.ndarray
    gmag: np.ndarray

    def __post_init__(self) -> None:
        n = None
        for name in _FIELDS:
            raw = np.asarray(getattr(self, name))
            if name == "source_id":
                if raw.size and not np.issubdtype(raw.dtype, np.integer):
                    raise CatalogueError(
                        f"source_id must be integer, got dtype {raw.dtype}"
                    )
                arr = np.array(raw, dtype=np.int64, copy=True)
            else:
                arr = np.array(raw, dtype=np.float64, copy=True)
            if arr.ndim != 1:
                raise CatalogueError(f"Catalogue.{name} must be 1-D, got shape {arr.shape}")
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise CatalogueError(
                    f"Catalogue.{name} has length {arr.shape[0]}, expected {n}"
                )
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.source_id.shape[0])

    def select(self, mask) -> "Catalogue":
        """Sub-catalogue for a boolean mask (length ``len(self)``) or an index array."""
        idx = np.asarray(mask)
        if idx.dtype == bool and idx.shape != (len(self),):
            raise CatalogueError(
                f"select: boolean mask has shape {idx.shape}, expected ({len(self)},)"
            )
        return Catalogue(**{name: getattr(self, name)[idx] for name in _FIELDS})

    def to_table(self):
        """astropy Table with Gaia archive column names and units."""
        import astropy.units as u
        from astropy.table import Table

        t = Table()
        t["source_id"] = np.array(self.source_id, dtype=np.int64)
        t["ra"] = (self.ra / DEG2RAD) * u.deg
        t["dec"] = (self.dec / DEG2RAD) * u.deg
        t["pmra"] = (self.pmra / MASYR2RADDAY) * (u.mas / u.yr)
        t["pmdec"] = (self.pmdec / MASYR2RADDAY) * (u.mas / u.yr)
        t["parallax"] = (self.parallax / MAS2RAD) * u.mas
        t["phot_g_mean_mag"] = np.array(self.gmag, dtype=np.float64)
        t["phot_g_mean_mag"].unit = u.mag
        return t


# =====================================================================================
# Tangent-plane window
# =====================================================================================
def _gnomonic(ra, dec, ra0, dec0):
    """(xi, eta, ok): standard coordinates about (ra0, dec0) (ERFA tpxes); ok=False
    for stars 90 deg or more from the tangent point."""
    ra = np.asarray(ra, dtype=np.float64)
    dec = np.asarray(dec, dtype=np.float64)
    sd, cd = np.sin(dec), np.cos(dec)
    sd0, cd0 = math.sin(dec0), math.cos(dec0)
    dra = ra - ra0
    cdra = np.cos(dra)
    denom = sd * sd0 + cd * cd0 * cdra
    ok = denom > 0.0
    safe = np.where(ok, denom, 1.0)
    xi = cd * np.sin(dra) / safe
    eta = (sd * cd0 - cd * sd0 * cdra) / safe
    return xi, eta, ok


def _inverse_gnomonic(xi, eta, ra0, dec0):
    """(ra, dec) of standard coordinates about (ra0, dec0) (ERFA tpsts); ra in [0, 2pi)."""
    sd0, cd0 = math.sin(dec0), math.cos(dec0)
    d = cd0 - eta * sd0
    ra = np.mod(np.arctan2(xi, d) + ra0, 2.0 * math.pi)
    ra = np.where(ra >= 2.0 * math.pi, 0.0, ra)  # mod can round up to 2 pi
    dec = np.arctan2(sd0 + eta * cd0, np.hypot(xi, d))
    return ra, dec


def _window_axes(position_angle):
    s, c = math.sin(position_angle), math.cos(position_angle)
    # along-scan unit vector (xi, eta) = (s, c); across-scan (c, -s)
    return s, c


def window_coordinates(ra, dec, center_ra, center_dec, position_angle):
    """(u_al, u_ac, ok): tangent-plane coordinates (rad) along/across the window axes.

    ``u_al = xi sin p + eta cos p`` (along the direction of position angle p),
    ``u_ac = xi cos p - eta sin p``; ``ok`` is False in the far hemisphere.
    """
    xi, eta, ok = _gnomonic(ra, dec, center_ra, center_dec)
    s, c = _window_axes(position_angle)
    return xi * s + eta * c, xi * c - eta * s, ok


# Tolerance on the half-widths so that stars drawn in the window survive the
# projection round trip (1e-12 relative: ~1e-4 uas for a 0.6 deg side).
_WINDOW_RTOL = 1e-12


def in_window(cat: Catalogue, center_ra, center_dec, position_angle, width_al, width_ac):
    """Boolean mask: which stars of ``cat`` lie in the tangent-plane rectangle."""
    u_al, u_ac, ok = window_coordinates(cat.ra, cat.dec, center_ra, center_dec, position_angle)
    h_al = 0.5 * width_al * (1.0 + _WINDOW_RTOL)
    h_ac = 0.5 * width_ac * (1.0 + _WINDOW_RTOL)
    return ok & (np.abs(u_al) <= h_al) & (np.abs(u_ac) <= h_ac)


def describe_window(center_ra, center_dec, position_angle, width_al, width_ac) -> str:
    """The window in words (degrees), for messages: size, centre and orientation."""
    pa = math.degrees(position_angle) % 180.0  # the rectangle is the same at p and p + 180 deg
    return (f"{math.degrees(width_al):.4g} x {math.degrees(width_ac):.4g} deg rectangle (along x across scan) "
            f"centred at RA {math.degrees(center_ra):.4f}, Dec {math.degrees(center_dec):.4f} deg (ICRS), "
            f"its along-scan side at position angle {pa:.2f} deg (north through east)")


# =====================================================================================
# Epoch propagation
# =====================================================================================
def propagate(cat: Catalogue, dt) -> Catalogue:
    """``cat`` moved by ``dt`` days (a scalar or one value per star) along its space motion.

    Straight-line motion at constant velocity with zero radial velocity, the model of the
    simulator (``simulate.star_direction``): the direction at ``t0 + dt`` is
    ``normalise(u0 + mu dt)`` with ``mu = pmra e_alpha + pmdec e_delta`` (per unit
    distance); the proper motions are those of the same motion at the new epoch (the
    velocity divided by the new distance ``|u0 + mu dt|`` and projected on the new
    ``e_alpha``, ``e_delta``), the parallax scales by ``1 / |u0 + mu dt|``.  This is
    astropy's ``SkyCoord.apply_space_motion`` with ``radial_velocity = 0`` (ERFA
    ``pmsafe``) up to its light-time terms, ~1e-6 uas here (``tests/test_catalogue.py``).
    """
    n = len(cat)
    dt = np.broadcast_to(np.asarray(dt, dtype=np.float64), (n,))
    if not np.all(np.isfinite(dt)):
        raise CatalogueError("propagate: the epoch differences must be finite")

    def basis(ra, dec):
        ca, sa, cd, sd = np.cos(ra), np.sin(ra), np.cos(dec), np.sin(dec)
        u = np.stack([cd * ca, cd * sa, sd], -1)
        e_a = np.stack([-sa, ca, np.zeros_like(ra)], -1)
        e_d = np.stack([-sd * ca, -sd * sa, cd], -1)
        return u, e_a, e_d

    u, e_a, e_d = basis(cat.ra, cat.dec)
    v = cat.pmra[:, None] * e_a + cat.pmdec[:, None] * e_d  # rad/day at unit distance
    q = u + v * dt[:, None]
    r = np.linalg.norm(q, axis=-1)
    d = q / r[:, None]
    ra = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2.0 * math.pi)
    ra = np.where(ra >= 2.0 * math.pi, 0.0, ra)
    dec = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    _, e_a1, e_d1 = basis(ra, dec)
    vt = v / r[:, None]
    return Catalogue(source_id=cat.source_id, ra=ra, dec=dec, pmra=np.sum(vt * e_a1, -1),
                     pmdec=np.sum(vt * e_d1, -1), parallax=cat.parallax / r, gmag=cat.gmag)


# =====================================================================================
# Synthetic field
# =====================================================================================
def _cum_shape(g):
    """N(<G) / N(<13): 10**(0.39 (G-13)) below 13, 10**(0.30 (G-13)) above."""
    dg = np.asarray(g, dtype=np.float64) - G_PIVOT
    return 10.0 ** np.where(dg <= 0.0, SLOPE_BRIGHT * dg, SLOPE_FAINT * dg)


def _inv_cum_shape(y):
    """Inverse of :func:`_cum_shape`."""
    lg = np.log10(y)
    return G_PIVOT + np.where(lg <= 0.0, lg / SLOPE_BRIGHT, lg / SLOPE_FAINT)


def pm_component_rms(pm_median_masyr: float, pm_sigma_ln: float, pm_max_masyr: float) -> float:
    """rms of one proper-motion component [mas/yr] of :func:`synthetic_field`'s draw.

    ``|mu| = m exp(s N(0, 1))`` redrawn above the cap ``c`` is a lognormal truncated at
    ``c``; with ``L = ln(c / m)``, ``E[|mu|^2] = m^2 exp(2 s^2) Phi(L/s - 2 s) / Phi(L/s)``,
    and a uniform direction gives each component half of it:
    ``rms = m exp(s^2) sqrt(Phi(L/s - 2 s) / (2 Phi(L/s)))`` (45.3 mas/yr for median 20,
    log-sigma 1.1, cap 1000; 47.4 without the cap)."""
    m, s, c = float(pm_median_masyr), float(pm_sigma_ln), float(pm_max_masyr)
    if s == 0.0:
        return m / math.sqrt(2.0)
    phi = lambda x: 0.5 * math.erfc(-x / math.sqrt(2.0))
    L = math.log(c / m)
    return m * math.exp(s * s) * math.sqrt(phi(L / s - 2.0 * s) / (2.0 * phi(L / s)))


def _check_finite_positive(name, value):
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")


def expected_count(
    *,
    width_al: float,
    width_ac: float,
    gmag_min: float = 10.0,
    gmag_max: float = 16.0,
    density_g13_per_deg2: float | None = None,
    n_g13: float = PAPER_N_G13,
) -> float:
    """Expected number of stars with gmag_min <= G < gmag_max in the window.

    Normalised so that the expectation for gmag_min <= G < 13 is ``n_g13`` or, when
    given, ``density_g13_per_deg2 * width_al * width_ac`` (widths in rad, area in deg^2).
    """
    _check_finite_positive("width_al", width_al)
    _check_finite_positive("width_ac", width_ac)
    if not (math.isfinite(gmag_min) and math.isfinite(gmag_max) and gmag_min < gmag_max):
        raise ValueError(f"need finite gmag_min < gmag_max, got {gmag_min!r}, {gmag_max!r}")
    if not gmag_min < G_PIVOT:
        raise ValueError(
            f"gmag_min must be < {G_PIVOT} (the law is normalised on gmag_min <= G < 13),"
            f" got {gmag_min!r}"
        )
    if density_g13_per_deg2 is not None:
        if not (math.isfinite(density_g13_per_deg2) and density_g13_per_deg2 >= 0.0):
            raise ValueError(
                f"density_g13_per_deg2 must be finite and >= 0, got {density_g13_per_deg2!r}"
            )
        n_norm = density_g13_per_deg2 * width_al * width_ac * RAD2_TO_DEG2
    else:
        if not (math.isfinite(n_g13) and n_g13 >= 0.0):
            raise ValueError(f"n_g13 must be finite and >= 0, got {n_g13!r}")
        n_norm = float(n_g13)
    f_lo = float(_cum_shape(gmag_min))
    f_hi = float(_cum_shape(gmag_max))
    return n_norm * (f_hi - f_lo) / (1.0 - f_lo)


def synthetic_field(
    rng: np.random.Generator,
    *,
    center_ra: float,
    center_dec: float,
    position_angle: float,
    width_al: float,
    width_ac: float,
    gmag_min: float = 10.0,
    gmag_max: float = 16.0,
    density_g13_per_deg2: float | None = None,
    n_g13: float = PAPER_N_G13,
    pm_median_masyr: float = 20.0,
    pm_sigma_ln: float = 1.1,
    pm_max_masyr: float = 1000.0,
    parallax: bool = False,
) -> Catalogue:
    """Draw a synthetic star field in the tangent-plane rectangle (see module doc).

    * count ~ Poisson(:func:`expected_count`);
    * G by inverse CDF of the piecewise log-linear N(<G) law in [gmag_min, gmag_max];
    * positions uniform in the rectangle (tangent plane);
    * |mu| lognormal (median ``pm_median_masyr``, log-sigma ``pm_sigma_ln``), values
      above ``pm_max_masyr`` redrawn; direction uniform; pmra is mu_alpha*;
    * parallax 0, or with ``parallax=True`` lognormal with median :func:`parallax_median_mas`
      (1 mas at G = 13, falling 0.12 dex/mag), log-sigma 0.7;
    * ``source_id`` = 1..N in order of increasing G (stable).

    Fully determined by ``rng`` (draw order: count, G, positions, |mu|, direction,
    parallax).
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if not (math.isfinite(center_ra) and math.isfinite(center_dec)):
        raise ValueError("center_ra and center_dec must be finite")
    if abs(center_dec) > 0.5 * math.pi:
        raise ValueError(f"center_dec must lie in [-pi/2, pi/2] rad, got {center_dec!r}")
    if not math.isfinite(position_angle):
        raise ValueError("position_angle must be finite")
    _check_finite_positive("pm_median_masyr", pm_median_masyr)
    _check_finite_positive("pm_max_masyr", pm_max_masyr)
    if not (math.isfinite(pm_sigma_ln) and pm_sigma_ln >= 0.0):
        raise ValueError(f"pm_sigma_ln must be finite and >= 0, got {pm_sigma_ln!r}")
    if pm_median_masyr > pm_max_masyr and pm_sigma_ln == 0.0:
        raise ValueError("pm_median_masyr exceeds pm_max_masyr with pm_sigma_ln = 0")
    lam = expected_count(
        width_al=width_al,
        width_ac=width_ac,
        gmag_min=gmag_min,
        gmag_max=gmag_max,
        density_g13_per_deg2=density_g13_per_deg2,
        n_g13=n_g13,
    )

    n = int(rng.poisson(lam))

    # magnitudes: inverse CDF within [gmag_min, gmag_max]
    f_lo = float(_cum_shape(gmag_min))
    f_hi = float(_cum_shape(gmag_max))
    y = f_lo + (f_hi - f_lo) * rng.random(n)
    gmag = np.clip(_inv_cum_shape(np.maximum(y, f_lo)), gmag_min, gmag_max)
    gmag = np.sort(gmag, kind="stable")

    # positions: uniform in the rectangle
    u_al = (rng.random(n) - 0.5) * width_al
    u_ac = (rng.random(n) - 0.5) * width_ac
    s, c = _window_axes(position_angle)
    xi = u_al * s + u_ac * c
    eta = u_al * c - u_ac * s
    ra, dec = _inverse_gnomonic(xi, eta, center_ra, center_dec)

    # proper motions: truncated lognormal modulus, uniform direction
    mu = pm_median_masyr * np.exp(pm_sigma_ln * rng.standard_normal(n))
    bad = mu > pm_max_masyr
    while np.any(bad):
        k = int(bad.sum())
        mu[bad] = pm_median_masyr * np.exp(pm_sigma_ln * rng.standard_normal(k))
        bad = mu > pm_max_masyr
    theta = rng.random(n) * (2.0 * math.pi)  # position angle of the motion (N through E)
    pmra = mu * np.sin(theta) * MASYR2RADDAY
    pmdec = mu * np.cos(theta) * MASYR2RADDAY

    if parallax:
        plx = parallax_median_mas(gmag) * np.exp(PARALLAX_SIGMA_LN * rng.standard_normal(n)) * MAS2RAD
    else:
        plx = np.zeros(n)

    return Catalogue(
        source_id=np.arange(1, n + 1, dtype=np.int64),
        ra=ra,
        dec=dec,
        pmra=pmra,
        pmdec=pmdec,
        parallax=plx,
        gmag=gmag,
    )

