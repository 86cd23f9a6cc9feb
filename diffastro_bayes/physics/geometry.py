"""Tangent-plane geometry of field angles: gnomonic projection about a frame's field centre and rotations."""

from __future__ import annotations

import jax.numpy as jnp


def to_tangent(eta, zeta, eta_ref):
    """Gnomonic coordinates (x, y) [rad] of field angles about (eta_ref, 0).

    The tangent point is the nominal direction of the field centre (the NEP crosses
    ``eta_ref`` at the frame epoch, on the scan circle ``zeta = 0``).  Frames differ by
    rotations about that point, which are exactly linear in gnomonic coordinates but
    not in field angles (there the ~1 deg/day field rotation leaves a cubic misfit of
    up to ~80 uas at the window's corners)."""
    d = eta - eta_ref
    return jnp.tan(d), jnp.tan(zeta) / jnp.cos(d)


def from_tangent(x, y, eta_ref):
    """Inverse of :func:`to_tangent`."""
    return eta_ref + jnp.arctan(x), jnp.arctan(y / jnp.sqrt(1.0 + x * x))


def rotate(x, y, angle):
    """Rotate tangent-plane coordinates by ``angle`` [rad] about the tangent point."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    return c * x - s * y, s * x + c * y


