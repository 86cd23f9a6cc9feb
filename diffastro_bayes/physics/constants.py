"""Numbers in internal units (rad, day, au, v/c), each with its source.

Internal units are used everywhere inside jitted code: angles in radians,
times in days (TCB) since the scenario's reference epoch, distances in au,
velocities as v/c, proper motions in rad/day.  See ``docs/physics.md``.
"""

from __future__ import annotations

import math

# --- angle conversions -------------------------------------------------------
DEG2RAD = math.pi / 180.0
AS2RAD = DEG2RAD / 3600.0  # arcsec -> rad
MAS2RAD = AS2RAD * 1e-3
UAS2RAD = AS2RAD * 1e-6
RAD2UAS = 1.0 / UAS2RAD

# --- time --------------------------------------------------------------------
DAYSEC = 86400.0  # s per day
JULIAN_YEAR_DAYS = 365.25
MASYR2RADDAY = MAS2RAD / JULIAN_YEAR_DAYS  # mas/yr -> rad/day

# --- physical (IAU 2012 / ERFA values) ---------------------------------------
C_M_S = 299792458.0  # speed of light, m/s (exact)
AU_M = 149597870700.0  # astronomical unit, m (IAU 2012 B2, exact)
C_AU_DAY = C_M_S * DAYSEC / AU_M  # = ERFA_CMPS*DAYSEC/ERFA_DAU ~ 173.1446 au/day
# Schwarzschild radius of the Sun in au, ERFA_SRS (erfam.h): 2 GM_sun / c^2
SRS_AU = 1.97412574336e-8
# Sun/(Earth+Moon) mass ratio (IAU 2009: 328900.56); L2 offset h=(mu/3)^(1/3)
SUN_EMB_MASS_RATIO = 328900.56
# Earth/Moon mass ratio (IAU 2009 System of Astronomical Constants: 81.30057);
# EMB = Earth + (r_Moon - r_Earth) / (1 + EARTH_MOON_MASS_RATIO)
EARTH_MOON_MASS_RATIO = 81.30057

# --- ecliptic [docs/physics.md sec. 2] --------------------------------------------
# The package's ecliptic is the ICRS rotated about its x axis by the IAU 1976 mean
# obliquity of J2000, 84381.448" (Lieske et al. 1977; erfa.obl80 at J2000), the
# convention of the Hipparcos catalogue (ESA 1997, Vol. 1, sec. 1.5.3) and of GaiaLab:
# astropy's CustomBarycentricEcliptic(obliquity=84381.448 arcsec), to < 1 uas
# (tests/test_scanning.py).  It is not astropy's BarycentricMeanEcliptic (IAU 2006
# obliquity, 84381.406", on the J2000 mean equator and equinox, i.e. with the ICRS frame
# bias): the poles of the two are 41.0 mas apart, which moves only where the scanning law
# points and no differential quantity.
OBLIQUITY_RAD = 84381.448 * AS2RAD  # 23d26'21.448"

# --- Gaia instrument [docs/physics.md sec. 1] ------------------------------------------
BASIC_ANGLE_RAD = 106.5 * DEG2RAD
SCAN_RATE_GPDB_AS_S = 59.9641857803  # inertial spin rate, arcsec/s [GPDB]
SCAN_RATE_PAPER_AS_S = 59.9605  # as quoted by Abbas et al. (2017)
SOLAR_ASPECT_ANGLE_RAD = 45.0 * DEG2RAD  # xi [GPDB]
TDI_PERIOD_S = 0.9828e-3
CCD_AL_PIXELS = 4500
CCD_AC_PIXELS = 1966
PIXEL_AL_RAD = 58.933 * MAS2RAD
PIXEL_AC_RAD = 176.798 * MAS2RAD
MU_MIN = 13.5  # AC pixel coordinate range [DR2-3.3.6]
MU_MAX = 1979.5
MU_SPAN = 1966.0
CCD_ROW_GAP_AS = 9.0  # gap between CCD rows, arcsec (D, docs/physics.md)
N_CCD_ROWS = 7
N_AF_COLUMNS = 9
