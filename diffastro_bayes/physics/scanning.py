"""Ecliptic Pole Scanning Law (EPSL): attitude versus time and the frame epochs.

Attitude (``docs/physics.md`` sec. 2, Lindegren SAG-LL-35 as coded in GaiaLab)::

    A(t) = Rx(eps) Rz(lambda_s) Rx(nu - pi/2) Ry(pi/2 - xi) Rz(Omega)

columns = SRS axes x, y, z in ICRS; a direction ``u`` (ICRS) has SRS components
``s = A^T u``.  Under the EPSL the precession phase ``nu`` is frozen (180 deg in the
paper), so the spin axis lies in the ecliptic, every scan circle crosses both
ecliptic poles and ``Omega(t) = Omega_0 + omega (t - t_0)`` exactly.  ``lambda_s`` is
the nominal solar longitude of GaiaSky's ``NslSun``.

Field angles [DR2-3.3.6, Eq. 3.115]: ``phi = atan2(s_y, s_x)``,
``zeta = atan2(s_z, hypot(s_x, s_y))``, ``eta = phi - f Gamma/2`` with ``f = +1`` for the
preceding and ``-1`` for the following field of view.

Time: days (TCB) since the card's ``scan.start``.  ``Omega_0`` is chosen so that the
(geometric) North Ecliptic Pole crosses the fiducial line of AF1 in the first field
of view at ``t = 0``: frame 0 (the reference frame) has epoch 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from astropy.time import Time

from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics import instrument

J2000_JD = 2451545.0


def rot_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([o, z, z], -1), jnp.stack([z, c, -s], -1), jnp.stack([z, s, c], -1)], -2)


def rot_y(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, z, s], -1), jnp.stack([z, o, z], -1), jnp.stack([-s, z, c], -1)], -2)


def rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2)


def nominal_sun_longitude(d):
    """Nominal solar longitude [rad] at ``d`` days since J2000 (GaiaSky NslSun)."""
    L = (280.4665 - 20.49122 / 3600.0 + 0.98560903 * d) * C.DEG2RAD
    M = (357.529 + 0.98560020 * d) * C.DEG2RAD
    e = 0.01671
    return L + 2.0 * e * jnp.sin(M) + 2.5 * e * e * jnp.sin(M) * jnp.cos(M)


NEP_ICRS = np.array([0.0, -np.sin(C.OBLIQUITY_RAD), np.cos(C.OBLIQUITY_RAD)])
"""Unit vector of the North Ecliptic Pole (RA 18h, Dec 90 deg - eps) in ICRS (the
package's ecliptic: see :data:`constants.OBLIQUITY_RAD`)."""


def ecliptic_lonlat(ra, dec):
    """Ecliptic longitude in [0, 2 pi) and latitude [rad] of ICRS ``ra``, ``dec`` [rad], in
    the package's ecliptic (the ICRS rotated about x by :data:`constants.OBLIQUITY_RAD`)."""
    ra, dec = np.asarray(ra, float), np.asarray(dec, float)
    x, y, z = np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)
    ce, se = np.cos(C.OBLIQUITY_RAD), np.sin(C.OBLIQUITY_RAD)
    ye, ze = ce * y + se * z, -se * y + ce * z
    return np.mod(np.arctan2(ye, x), 2 * np.pi), np.arctan2(ze, np.hypot(x, ye))


@dataclass(frozen=True)
class ScanLaw:
    """EPSL parameters (internal units) and the frame layout of one scenario."""

    d0: float  # days from J2000 to t = 0
    omega: float  # inertial spin rate [rad/day]
    omega0: float  # spin phase at t = 0 [rad]
    nu: float  # precession phase [rad]
    xi: float  # solar-aspect angle [rad]
    basic_angle: float  # [rad]
    column_pitch: float  # AL angle between successive AF columns [rad]
    window: float  # +-window around the NEP crossing [day]
    first_fov: int  # 0 preceding, 1 following
    frame_t: np.ndarray  # (frame,) epoch of the NEP crossing [day]
    frame_transit: np.ndarray  # (frame,)
    frame_col: np.ndarray  # (frame,) 0-based AF column
    frame_fov: np.ndarray  # (frame,) 0 preceding / 1 following
    frame_eta_ref: np.ndarray  # (frame,) nominal AL field angle of the column [rad]
    start_jd: float

    @property
    def n_frames(self) -> int:
        return len(self.frame_t)

    def attitude(self, t):
        """Attitude matrix A(t), shape (..., 3, 3)."""
        return attitude(t, self.d0, self.omega, self.omega0, self.nu, self.xi)

    def jd(self, t):
        return self.start_jd + np.asarray(t)


def attitude(t, d0, omega, omega0, nu, xi):
    t = jnp.asarray(t, dtype=jnp.float64)
    lam = nominal_sun_longitude(d0 + t)
    eps = jnp.full_like(t, C.OBLIQUITY_RAD)
    return (
        rot_x(eps)
        @ rot_z(lam)
        @ rot_x(jnp.full_like(t, nu - 0.5 * jnp.pi))
        @ rot_y(jnp.full_like(t, 0.5 * jnp.pi - xi))
        @ rot_z(omega0 + omega * t)
    )


def field_angles(u, A, fov, basic_angle):
    """Field angles (eta, zeta) [rad] of ICRS unit vectors ``u`` (..., 3) under attitude A."""
    s = jnp.einsum("...ji,...j->...i", A, u)
    phi = jnp.arctan2(s[..., 1], s[..., 0])
    zeta = jnp.arctan2(s[..., 2], jnp.hypot(s[..., 0], s[..., 1]))
    f = 1.0 - 2.0 * jnp.asarray(fov, dtype=jnp.float64)
    eta = phi - f * 0.5 * basic_angle
    eta = jnp.mod(eta + jnp.pi, 2.0 * jnp.pi) - jnp.pi
    return eta, zeta


def build_scan(card: dict) -> ScanLaw:
    """Scan law and frame epochs for a validated card."""
    scan = card["scan"]
    start_jd = float(Time(scan["start"], scale="tcb").jd)
    d0 = start_jd - J2000_JD
    omega = scan["spin_rate_as_s"] * C.AS2RAD * C.DAYSEC
    nu = scan["precession_phase_deg"] * C.DEG2RAD
    xi = scan["solar_aspect_deg"] * C.DEG2RAD
    gamma = card["instrument"]["basic_angle_deg"] * C.DEG2RAD
    pitch = omega * scan["column_interval_s"] / C.DAYSEC
    first = 0 if scan["first_fov"] == "preceding" else 1
    n_tr, n_col = scan["n_transits"], scan["n_columns"]

    nep = jnp.asarray(NEP_ICRS)
    # Omega_0: NEP on AF1 of the first field of view at t = 0.
    A0 = attitude(0.0, d0, omega, 0.0, nu, xi)
    phi0, _ = field_angles(nep, A0, 0, 0.0)
    eta_af1 = float(instrument.column_eta(0, pitch))
    f = 1.0 - 2.0 * first
    omega0 = float(phi0) - (f * 0.5 * gamma + eta_af1)

    transit = np.repeat(np.arange(n_tr), n_col)
    col = np.tile(np.arange(n_col), n_tr)
    fov = (first + transit) % 2
    eta_ref = np.asarray(instrument.column_eta(col, pitch))
    # first guess: revolutions, basic angle, column offset (d eta/dt = -omega)
    period = 2.0 * np.pi / omega
    n_rev = (first + transit) // 2 - 0  # revolution counter of each transit
    rev = np.where(first == 0, transit // 2, (transit + 1) // 2)
    base = rev * period + np.where(fov == 1, gamma / omega, 0.0) - (first == 1) * gamma / omega
    t = base + (eta_af1 - eta_ref) / omega
    del n_rev

    @jax.jit
    def newton(t):
        for _ in range(4):
            A = attitude(t, d0, omega, omega0, nu, xi)
            eta, _ = field_angles(nep, A, fov, gamma)
            t = t + (eta - eta_ref) / omega
        return t

    frame_t = np.asarray(newton(jnp.asarray(t)))
    frame_t = frame_t - frame_t[0]  # exactly 0 for the reference frame
    return ScanLaw(
        d0=d0, omega=omega, omega0=omega0, nu=nu, xi=xi, basic_angle=gamma, column_pitch=pitch,
        window=scan["window_s"] / C.DAYSEC, first_fov=first, frame_t=frame_t,
        frame_transit=transit, frame_col=col, frame_fov=fov, frame_eta_ref=eta_ref, start_jd=start_jd,
    )
