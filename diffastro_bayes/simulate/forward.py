"""Gaia-like EPSL simulator: a pure, jitted, differentiable JAX forward model.

For every (star, frame) pair the forward model finds the time at which the star's
proper direction crosses the (calibrated) fiducial line of the frame's CCD column,
by Newton iteration on ``eta(t) = eta_n + C_AL(mu)`` (``d eta/dt = -omega``), and
returns what the analyst measures (``docs/physics.md`` sec. 2 and 6):

* AL: ``eta_obs = eta_n + omega (t_obs - t_frame)``, the transit time turned into
  an along-scan field angle at the frame epoch (the NEP's crossing, as in the paper);
* AC: ``zeta_obs = zeta_nominal(mu)``, the nominal field angle of the AC pixel
  coordinate ``mu`` at which the star crossed.

Both differ from the true field angles by the calibration ``C(mu)`` (shifted
Legendre series of degree 0..2 per CCD and field of view).  The chain for the
direction is: catalogue position + proper motion (+ parallax) -> planetary light
deflection (``erfa.ldn``, card switch ``effects.planets``) -> solar light deflection
(``erfa.ldsun``) -> stellar aberration (``erfa.ab``) -> attitude (nominal EPSL, times
the card's attitude errors, ``physics/attitude.py``).  A target's photocentre orbit
(card ``targets.orbit``, ``physics/orbit.py``) is added to its barycentric direction.

:func:`forward` is the differentiable core (arrays in, arrays out);
:func:`simulate` wraps it with the card, catalogue, ephemeris, noise, truth and the
output :class:`xarray.DataTree`.  This module never imports numpyro.
"""

from __future__ import annotations

import functools
import logging
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from diffastro_bayes import __version__, cards, memory
from diffastro_bayes.errors import SimulationError
from diffastro_bayes.io.catalogue import read_catalogue
from diffastro_bayes.io.trees import (  # noqa: F401 (PLATE_COEFFS: re-exported)
    KIND_ATTR,
    PLATE_ATTRS,
    PLATE_COEFFS,
    QUAD_COEFFS,
    SOURCE_COORD_ATTRS,
)
from diffastro_bayes.physics import (
    attitude,
    ephemeris,
    instrument,
    orbit,
    relativity,
    scanning,
)
from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics.catalogue import (
    Catalogue,
    describe_window,
    in_window,
    synthetic_field,
)
from diffastro_bayes.physics.geometry import rotate, to_tangent
from diffastro_bayes.simulate import orbits as _orbits
from diffastro_bayes.simulate import targets as _targets

logger = logging.getLogger(__name__)
FOV_LABELS = ["preceding", "following"]
WFS_CCD = (8, 4)
"""(0-based AF column, 1-based CCD row) of the wave-front sensor that takes AF9's place in
row 4 (docs/physics.md: 62 AF CCDs = 9 x 7 - 1): with ``scan.n_columns = 9`` no star is
observed there."""
EFFECTS = ("aberration", "deflection", "proper_motion", "parallax", "calibration")


class Stars(NamedTuple):
    """Catalogue arrays [rad, rad/day]; positions at t = 0."""

    ra: jax.Array
    dec: jax.Array
    pmra: jax.Array
    pmdec: jax.Array
    parallax: jax.Array
    orbit: jax.Array | None = None  # (source, 7) photocentre orbits (physics.orbit.Elements order; a = 0: none)


class Geometry(NamedTuple):
    """Per-observation geometry known before the forward model runs."""

    source: jax.Array  # (obs,) star index
    fov: jax.Array  # (obs,) 0/1
    col: jax.Array  # (obs,) AF column, 0-based
    t_frame: jax.Array  # (obs,) frame epoch [day]
    eta_ref: jax.Array  # (obs,) nominal AL field angle of the column [rad]
    r_obs: jax.Array  # (obs, 3) Gaia BCRS position at t_frame [au]
    v_obs: jax.Array  # (obs, 3) Gaia velocity at t_frame [c]
    a_obs: jax.Array  # (obs, 3) Gaia acceleration [c/day]
    r_sun: jax.Array  # (obs, 3) Sun BCRS position [au]
    body_pos: jax.Array | None = None  # (obs, bodies, 3) deflecting bodies' BCRS positions at t_frame [au]
    body_vel: jax.Array | None = None  # (obs, bodies, 3) their velocities [au/d]


class Flags(NamedTuple):
    aberration: bool = True
    deflection: bool = True
    proper_motion: bool = True
    parallax: bool = False
    calibration: bool = True
    planets: tuple = ()  # deflecting bodies besides the Sun (keys of ephemeris.BODIES)


# --- physics chain -------------------------------------------------------------------


def star_direction(stars: Stars, idx, t_pos, r_obs, flags: Flags):
    """Coordinate direction (observer -> star) at position epoch ``t_pos`` [day]."""
    a, d = stars.ra[idx], stars.dec[idx]
    ca, sa, cd, sd = jnp.cos(a), jnp.sin(a), jnp.cos(d), jnp.sin(d)
    p = jnp.stack([cd * ca, cd * sa, sd], -1)
    if flags.proper_motion:
        e_a = jnp.stack([-sa, ca, jnp.zeros_like(a)], -1)
        e_d = jnp.stack([-sd * ca, -sd * sa, cd], -1)
        p = p + (stars.pmra[idx][..., None] * e_a + stars.pmdec[idx][..., None] * e_d) * t_pos[..., None]
    if flags.parallax:
        p = p - stars.parallax[idx][..., None] * r_obs
    if stars.orbit is not None:  # the photocentre's Keplerian orbit (targets.orbit; truth only)
        e_a = jnp.stack([-sa, ca, jnp.zeros_like(a)], -1)
        e_d = jnp.stack([-sd * ca, -sd * sa, cd], -1)
        d_ra, d_dec = orbit.offset(t_pos, orbit.Elements(*jnp.moveaxis(stars.orbit[idx], -1, 0)))
        p = p + d_ra[..., None] * e_a + d_dec[..., None] * e_d
    return p / jnp.linalg.norm(p, axis=-1, keepdims=True)


def proper_direction(stars, geo: Geometry, t, flags: Flags, t_pos=None):
    """Proper direction of each observation's star at time ``t`` [day]."""
    dt = t - geo.t_frame
    r = geo.r_obs + geo.v_obs * (C.C_AU_DAY * dt)[..., None]
    v = geo.v_obs + geo.a_obs * dt[..., None]
    sun_obs = r - geo.r_sun
    em = jnp.linalg.norm(sun_obs, axis=-1)
    e = sun_obs / em[..., None]
    p = star_direction(stars, geo.source, t if t_pos is None else t_pos, r, flags)
    if flags.planets:  # before the Sun, as ERFA recommends
        bodies = [ephemeris.BODIES[b] for b in flags.planets]
        pb = geo.body_pos + geo.body_vel * dt[..., None, None]
        p = relativity.body_deflection([b.bm for b in bodies], [b.dl for b in bodies], pb, geo.body_vel, r, p)
    if flags.deflection:
        p = relativity.sun_deflection(p, e, em)
    if flags.aberration:
        p = relativity.aberration(p, v, em)
    return p


def _cal_eval(cal, fov, row_i, col, mu, frame=None):
    """Calibration [rad] of CCD (fov, row index, col) at AC coordinate mu; ``cal`` with a
    leading frame axis (time-dependent truth): of the observation's ``frame``."""
    c = cal[frame, fov, row_i, col] if cal.ndim == 5 else cal[fov, row_i, col]
    return jnp.sum(c * instrument.legendre_star(mu), axis=-1)


def forward(stars: Stars, cal_al, cal_ac, geo: Geometry, law: tuple, rows: tuple, flags: Flags, n_iter: int = 4,
            att: attitude.AttitudeError | None = None, frame=None):
    """Noiseless measurements of every observation.

    Parameters
    ----------
    stars : Stars
        Catalogue arrays (source,) [rad, rad/day].
    cal_al, cal_ac : Float[Array, "fov ccd_row ccd_col degree"]
        True calibration coefficients [rad]; or (frame, fov, ...) per frame, with ``frame``
        (obs,) the observations' frames (a time-dependent calibration, :func:`draw_drift`).
    geo : Geometry
        Per-observation geometry (obs,).
    law : tuple
        ``(d0, omega, omega0, nu, xi, basic_angle)`` of the scan law.
    rows : tuple
        ``(first_row, n_rows)``: the 1-based CCD rows carrying calibration; a third entry
        ``True`` puts real row gaps into the AC pixel coordinate (``observations.row_gaps``).
    flags : Flags
        Effects switched on (static).
    att : AttitudeError or None
        Attitude errors (``rigid`` on obs); None: the nominal attitude.

    Returns
    -------
    dict of (obs,) arrays: ``eta``, ``zeta`` [rad] (what the analyst measures),
    ``t`` [day] crossing time, ``mu`` [pix], ``row`` (1-based CCD row),
    ``cal_eta``, ``cal_zeta`` [rad] (the calibration at the crossing).
    """
    d0, omega, omega0, nu, xi, gamma = law
    first_row, n_rows = rows[:2]
    gaps = len(rows) > 2 and rows[2]

    def measure(t):
        u = proper_direction(stars, geo, t, flags)
        A = attitude.perturb(scanning.attitude(t, d0, omega, omega0, nu, xi), att, t)
        eta, zeta = scanning.field_angles(u, A, geo.fov, gamma)
        row = jax.lax.stop_gradient(instrument.row_of_zeta(zeta))
        row_i = jnp.clip(row - first_row, 0, n_rows - 1)
        mu0 = instrument.mu_of_zeta(zeta, row, gaps)
        if flags.calibration:
            # zeta = zeta_nominal(mu) + C_AC(mu): one fixed-point step is exact to ~1e-9 pix
            mu = instrument.mu_of_zeta(zeta - _cal_eval(cal_ac, geo.fov, row_i, geo.col, mu0, frame), row, gaps)
            c_al = _cal_eval(cal_al, geo.fov, row_i, geo.col, mu, frame)
            c_ac = _cal_eval(cal_ac, geo.fov, row_i, geo.col, mu, frame)
        else:
            mu, c_al, c_ac = mu0, jnp.zeros_like(eta), jnp.zeros_like(eta)
        return eta, zeta, mu, row, c_al, c_ac

    t = geo.t_frame
    for _ in range(n_iter):
        eta, zeta, mu, row, c_al, c_ac = measure(t)
        t = t + (eta - geo.eta_ref - c_al) / omega
    eta, zeta, mu, row, c_al, c_ac = measure(t)
    t = t + (eta - geo.eta_ref - c_al) / omega
    return {
        "eta": geo.eta_ref + omega * (t - geo.t_frame),
        "zeta": zeta - c_ac,
        "t": t,
        "mu": mu,
        "row": row,
        "cal_eta": c_al,
        "cal_zeta": c_ac,
    }


forward_jit = jax.jit(forward, static_argnames=("law", "rows", "flags", "n_iter"))


@functools.partial(jax.jit, static_argnames=("law", "flags"))
def snapshot(stars, geo, t, law, flags, t_pos=None, att=None):
    """True field angles (eta, zeta) of each observation's star at fixed time ``t``."""
    d0, omega, omega0, nu, xi, gamma = law
    u = proper_direction(stars, geo, t, flags, t_pos)
    A = attitude.perturb(scanning.attitude(t, d0, omega, omega0, nu, xi), att, t)
    return scanning.field_angles(u, A, geo.fov, gamma)


# --- scenario assembly ---------------------------------------------------------------


def effect_names(flags: Flags, att) -> tuple:
    """The effects of ``truth/effects`` measured by switching them off: the four of every
    file, then ``planets`` and ``attitude`` where the card has them."""
    return ("aberration", "deflection", "proper_motion", "parallax") + ("planets",) * bool(flags.planets) \
        + ("attitude",) * (att is not None)


@functools.partial(jax.jit, static_argnames=("law", "flags"))
def _effects(stars, geo, t_obs, law, flags, att=None):
    """Size of each physical effect on (eta, zeta) at fixed crossing times: (n_effects, 2,
    obs) in the order of :func:`effect_names`."""
    full = jnp.stack(snapshot(stars, geo, t_obs, law, flags, att=att))
    eff = []
    for name in effect_names(flags, att):
        if name == "attitude":
            eff.append(full - jnp.stack(snapshot(stars, geo, t_obs, law, flags)))
        elif getattr(flags, name):
            off = () if name == "planets" else False
            eff.append(full - jnp.stack(snapshot(stars, geo, t_obs, law, flags._replace(**{name: off}), att=att)))
        else:
            eff.append(jnp.zeros_like(full))
    if stars.orbit is not None:  # last: the photocentre orbits of the targets
        eff.append(full - jnp.stack(snapshot(stars._replace(orbit=None), geo, t_obs, law, flags, att=att)))
    return jnp.stack(eff)


@functools.partial(jax.jit, static_argnames=("law", "flags", "eta_ref0"))
def parallax_factors(stars, geo0, law, flags, eta_ref0, att0=None):
    """d(eta0, zeta0)/d(parallax) (2, obs): the derivative of the star's gnomonic coordinates
    in the reference frame (frame 0's epoch, attitude and velocity, ``geo0``) when Gaia sits
    at ``geo0.r_obs``, its barycentric position at each observation's epoch.  These are the
    coordinates the plate model's stars live in (``plate/equations.py``; the truth's ``eta0``,
    ``pm_eta``): the parallax displacement in them turns with the EPSL's field rotation
    (~1 deg/day), while in each frame's own field angles it stays nearly fixed."""
    t0 = jnp.zeros_like(geo0.t_frame) + geo0.t_frame

    def snap(p):
        e, z = snapshot(stars._replace(parallax=p), geo0, t0, law, flags._replace(parallax=True), t_pos=t0, att=att0)
        return jnp.stack(to_tangent(e, z, eta_ref0))

    return jax.jvp(snap, (jnp.zeros_like(stars.ra),), (jnp.ones_like(stars.ra),))[1]


def flags_from_card(card) -> Flags:
    e = card["effects"]
    return Flags(e["aberration"], e["deflection"], e["proper_motion"], e["parallax"], e["calibration"],
                 tuple(e["planet_bodies"]) if e["planets"] else ())


def field_window(law: scanning.ScanLaw, zeta_ref: float):
    """Centre (ra, dec) [rad] and AL position angle of the star-field window."""
    A = np.asarray(law.attitude(0.0))
    f = 1.0 - 2.0 * law.first_fov
    phi = f * 0.5 * law.basic_angle + float(instrument.column_eta(0, law.column_pitch))
    e_al = A @ np.array([-np.sin(phi), np.cos(phi), 0.0])
    e_ac = A @ np.array([0.0, 0.0, 1.0])
    u = np.cos(zeta_ref) * scanning.NEP_ICRS + np.sin(zeta_ref) * e_ac
    ra, dec = np.arctan2(u[1], u[0]) % (2 * np.pi), np.arcsin(u[2])
    north = np.array([-np.sin(dec) * np.cos(ra), -np.sin(dec) * np.sin(ra), np.cos(dec)])
    east = np.array([-np.sin(ra), np.cos(ra), 0.0])
    pa = np.arctan2(e_al @ east, e_al @ north)
    return ra, dec, pa


def zeta_reference(card) -> float:
    """Nominal AC field angle of the centre of the calibrated CCD rows [rad]."""
    rows = card["instrument"]["ccd_rows"]
    return float(0.5 * (instrument.row_zeta(rows[0]) + instrument.row_zeta(rows[-1])))


def card_window(card, law: scanning.ScanLaw | None = None) -> dict:
    """The card's star-field window as :func:`physics.catalogue.in_window` takes it:
    ``center_ra``, ``center_dec``, ``position_angle``, ``width_al``, ``width_ac`` [rad]
    (``physics.catalogue.describe_window(**card_window(card))`` says it in degrees)."""
    law = scanning.build_scan(card) if law is None else law
    ra, dec, pa = field_window(law, zeta_reference(card))
    sc = card["scenario"]
    return {"center_ra": ra, "center_dec": dec, "position_angle": pa,
            "width_al": sc["window_al_deg"] * C.DEG2RAD, "width_ac": sc["window_ac_deg"] * C.DEG2RAD}


def make_catalogue(card, law, rng, *, catalogue=None, gmag=None, dropped: dict | None = None,
                   ref_epochs: dict | None = None) -> Catalogue:
    """The star field: ``catalogue`` (a path, astropy Table, SkyCoord with ``gmag`` or
    :class:`Catalogue`; README "Bring your own catalogue"), else the card's
    ``scenario.catalogue``, propagated to the scan start and cut to the window and the
    magnitude range; else the synthetic field.  ``dropped`` (a dict) receives the number
    of catalogue stars dropped per reason, ``ref_epochs`` (a dict) the catalogue's epoch
    of each star's position (source_id -> Julian year, TCB) where it gave one."""
    sc = card["scenario"]
    win = card_window(card, law)
    if catalogue is not None or sc["catalogue"]:
        cat, info = read_catalogue(sc["catalogue"] if catalogue is None else catalogue, epoch_jd=law.start_jd,
                                   ref_epoch=sc["catalogue_ref_epoch"] or None, gmag=gmag)
        drops = {} if dropped is None else dropped
        drops.update(info["dropped"])
        if ref_epochs is not None:
            ref_epochs.update(info.get("ref_epoch", {}))
        inside = in_window(cat, **win)
        if not np.all(inside):
            if not sc["crop_to_window"]:
                bad = cat.source_id[~inside]
                raise SimulationError(
                    f"{len(bad)} of {len(cat)} catalogue stars lie outside the field window (first: source_id "
                    f"{bad[0]}), a {describe_window(**win)}; set scenario.crop_to_window = true to drop them"
                )
            drops["outside the field window"] = int(np.count_nonzero(~inside))
            cat = cat.select(inside)
        in_mag = (cat.gmag >= sc["gmag_min"]) & (cat.gmag < sc["gmag_max"])
        if not np.all(in_mag):
            drops[f"outside {sc['gmag_min']:g} <= G < {sc['gmag_max']:g}"] = int(np.count_nonzero(~in_mag))
        cat = cat.select(in_mag)
    else:
        cat = synthetic_field(rng, **win, gmag_min=sc["gmag_min"], gmag_max=sc["gmag_max"], n_g13=sc["n_g13"],
                              pm_median_masyr=sc["pm_median_masyr"], pm_sigma_ln=sc["pm_sigma_ln"],
                              pm_max_masyr=sc["pm_max_masyr"], parallax=card["effects"]["parallax"])
    if len(cat) == 0:
        raise SimulationError(
            f"the field window holds no stars with {sc['gmag_min']} <= G < {sc['gmag_max']}"
        )
    return cat


def draw_calibration(card, rng):
    """True calibration coefficients (fov, ccd_row, ccd_col, degree) [rad] for AL and AC."""
    n_rows, n_cols = len(card["instrument"]["ccd_rows"]), card["scan"]["n_columns"]
    sig = np.asarray(card["truth"]["calibration_sigma_mas"]) * C.MAS2RAD
    shape = (2, n_rows, n_cols, 3)
    if not card["effects"]["calibration"]:
        return np.zeros(shape), np.zeros(shape)
    return rng.normal(size=shape) * sig, rng.normal(size=shape) * sig


def draw_sm_calibration(card, rng):
    """The Sky Mapper CCDs' own true AC calibration (strip = fov (SM1 preceding, SM2
    following), ccd_row, degree) [rad], drawn ``N(0, sigma_r^2)`` per Legendre degree
    (``truth.sm_calibration_sigma_mas``) from its own stream ``rng``; None where that
    sigma is zero (the default: an SM CCD then shares its row's AF1 calibration) or the
    calibration effect is off."""
    sig = np.asarray(card["truth"]["sm_calibration_sigma_mas"], float) * C.MAS2RAD
    if not card["effects"]["calibration"] or not np.any(sig):
        return None
    return rng.normal(size=(2, len(card["instrument"]["ccd_rows"]), 3)) * sig


def drift_on(card) -> bool:
    """Whether the card's truth has a time-dependent calibration."""
    tr = card["truth"]
    return card["effects"]["calibration"] and (any(tr["calibration_drift_mas_per_day"]) or (
        tr["calibration_jump_rate_per_day"] > 0 and any(tr["calibration_jump_sigma_mas"])))


def draw_drift(card, rng, frame_t, shape=None):
    """Time-dependent change of the true calibration at each frame epoch, (frame, *shape)
    for AL and AC [rad] (zero at frame 0), and the jump epochs [day].

    Statistics (docs/physics.md sec. 2b): every coefficient of degree ``r`` drifts linearly,
    at a rate drawn ``N(0, drift_r^2)`` [mas/day] (``truth.calibration_drift_mas_per_day``);
    jumps happen at the events of a Poisson process of rate ``truth.calibration_jump_rate_per_day``
    over ``(t_0, t_last]`` (uniform epochs), and at each every coefficient of degree ``r``
    steps by ``N(0, jump_r^2)`` (``truth.calibration_jump_sigma_mas``; e.g. a refocus or a
    decontamination changes the whole focal plane at once).  So at ``t`` the change has
    mean 0 and variance ``drift_r^2 (t - t_0)^2 + jump_r^2 N(t)``."""
    tr = card["truth"]
    if shape is None:
        shape = (2, len(card["instrument"]["ccd_rows"]), card["scan"]["n_columns"], 3)
    t = np.asarray(frame_t, float) - float(frame_t[0])
    drift = np.asarray(tr["calibration_drift_mas_per_day"], float) * C.MAS2RAD
    jump = np.asarray(tr["calibration_jump_sigma_mas"], float) * C.MAS2RAD
    out, epochs = [], np.sort(rng.uniform(0.0, t[-1], rng.poisson(tr["calibration_jump_rate_per_day"] * t[-1])))
    for _ in range(2):  # AL, AC
        rate = rng.normal(size=shape) * drift
        steps = rng.normal(size=(len(epochs), *shape)) * jump
        n_before = np.searchsorted(epochs, t, side="left")  # jumps at epochs < t
        cum = np.concatenate([np.zeros((1, *shape)), np.cumsum(steps, axis=0)])[n_before]
        out.append(t.reshape(-1, *[1] * len(shape)) * rate + cum)
    return out[0], out[1], epochs


def frame_geometry(law, source, frame, state, bodies=None) -> Geometry:
    """Per-observation geometry; ``bodies``: (position, velocity) of the deflecting bodies
    per frame (frame, bodies, 3) [au, au/d] (``ephemeris.body_states``), or None."""
    pb, vb = (None, None) if bodies is None else (jnp.asarray(bodies[0][frame]), jnp.asarray(bodies[1][frame]))
    return Geometry(
        source=jnp.asarray(source), fov=jnp.asarray(law.frame_fov[frame]), col=jnp.asarray(law.frame_col[frame]),
        t_frame=jnp.asarray(law.frame_t[frame]), eta_ref=jnp.asarray(law.frame_eta_ref[frame]),
        r_obs=jnp.asarray(state.position[frame]), v_obs=jnp.asarray(state.velocity[frame]),
        a_obs=jnp.asarray(state.acceleration[frame]), r_sun=jnp.asarray(state.sun_position[frame]),
        body_pos=pb, body_vel=vb,
    )


def draw_attitude(card, law, rng):
    """The card's attitude errors (``physics/attitude.py``), drawn from the attitude stream
    ``rng``: (rigid rotation per frame (frame, 3) [rad], features), or None when the card
    has none (``truth.attitude_frame_sigma_mas`` and ``truth.attitude_drift_mas`` zero)."""
    tr = card["truth"]
    if not any(tr["attitude_frame_sigma_mas"]) and not any(tr["attitude_drift_mas"]):
        return None
    return attitude.draw(rng, law.frame_fov, law.basic_angle, tr["attitude_frame_sigma_mas"],
                         tr["attitude_drift_mas"], tr["attitude_drift_time_s"])


def attitude_on(att, frame):
    """The AttitudeError of observations in frames ``frame`` (None stays None)."""
    if att is None:
        return None
    rigid, freq, phase, amp = att
    return attitude.AttitudeError(jnp.asarray(rigid[frame]), jnp.asarray(freq), jnp.asarray(phase), jnp.asarray(amp))


def field_rotation_rate(law: scanning.ScanLaw) -> float:
    """Nominal EPSL field rotation rate about the ecliptic pole [rad/day]: the nominal
    Sun's longitude rate at the middle of the scenario (a scanning-law constant)."""
    t_mid = 0.5 * (law.frame_t[0] + law.frame_t[-1])
    return float(jax.grad(scanning.nominal_sun_longitude)(law.d0 + t_mid))


def law_tuple(law: scanning.ScanLaw) -> tuple:
    return (law.d0, law.omega, law.omega0, law.nu, law.xi, law.basic_angle)


def _affine_fit(x, y, tx, ty, wx, wy, quadratic=False):
    """Weighted LSQ of targets (tx, ty) on [x, y, 1] (+ x^2, xy, y^2): coefficients, residuals."""
    cols = [x, y, np.ones_like(x)] + ([x * x, x * y, y * y] if quadratic else [])
    M = np.stack(cols, -1)
    out, res = [], []
    for tgt, w in ((tx, wx), (ty, wy)):
        sw = np.sqrt(w)
        coef, *_ = np.linalg.lstsq(M * sw[:, None], tgt * sw, rcond=None)
        out.append(coef)
        res.append(tgt - M @ coef)
    return out, res


def draw_noise(rng: np.random.Generator, sig_al, sig_ac, card: dict):
    """The observation noise [rad] and outlier flags, as the simulator draws them from its
    noise stream ``rng``: Gaussian with sigmas ``sig_al``, ``sig_ac`` (zero with
    ``effects.noise = false``), then a ``truth.outlier_fraction`` of the observations
    replaced by +-``truth.outlier_sigma`` sigma.  Returns (noise_eta, noise_zeta, outlier)."""
    n_obs = len(sig_al)
    if card["effects"]["noise"]:
        n_eta, n_zeta = rng.normal(size=n_obs) * sig_al, rng.normal(size=n_obs) * sig_ac
    else:
        n_eta, n_zeta = np.zeros(n_obs), np.zeros(n_obs)
    frac = card["truth"]["outlier_fraction"]
    outlier = np.zeros(n_obs, bool)
    if frac > 0:
        outlier[rng.choice(n_obs, size=int(round(frac * n_obs)), replace=False)] = True
        k = card["truth"]["outlier_sigma"]
        n_eta = np.where(outlier, k * sig_al * rng.choice([-1.0, 1.0], n_obs), n_eta)
        n_zeta = np.where(outlier, k * sig_ac * rng.choice([-1.0, 1.0], n_obs), n_zeta)
    return n_eta, n_zeta, outlier


def simulate(card: dict | None = None, seed: int = 0, *, catalogue=None, gmag=None,
             progress: bool = False) -> xr.DataTree:
    """Simulate the observations of a card (``None``: the default card, ``default.toml``);
    returns the simulation DataTree.  ``catalogue`` (an astropy Table, a SkyCoord with
    the G magnitudes as ``gmag``, a path or a :class:`Catalogue`) replaces the card's
    ``scenario.catalogue`` (README "Bring your own catalogue").

    Groups: ``observed_data`` (eta, zeta on obs), ``constant_data`` (labels, times,
    mu, sigmas on obs; catalogue on source; frame layout on frame), ``truth`` (every
    latent of the plate model, in the model's coordinates) and ``truth/effects``
    (size of each effect per observation).  Root attributes record the card (TOML),
    the seed and the package version.
    """
    card = cards.default_card() if card is None else card
    ss = np.random.SeedSequence(int(seed))
    # streams: catalogue, calibration, noise, attitude, targets, calibration drift, Sky Mapper
    # calibration (spawn keys 0..6: adding a stream leaves the earlier ones, hence every file
    # without attitude errors, targets, drift or SM calibration, unchanged)
    rng_cat, rng_cal, rng_noise, rng_att, rng_tgt, rng_drift, rng_sm = (np.random.default_rng(s) for s in ss.spawn(7))
    law = scanning.build_scan(card)
    if catalogue is None and not card["scenario"]["catalogue"]:  # refuse a field too big for this machine first
        memory.check(memory.estimate_simulation(memory.expected_stars(card["scenario"]), law.n_frames))
    flags = flags_from_card(card)
    rows = (card["instrument"]["ccd_rows"][0], len(card["instrument"]["ccd_rows"]))
    if card["observations"]["row_gaps"]:
        rows = (*rows, True)
    zeta_ref = zeta_reference(card)

    dropped: dict = {}
    ref_epochs: dict = {}
    cat = make_catalogue(card, law, rng_cat, catalogue=catalogue, gmag=gmag, dropped=dropped, ref_epochs=ref_epochs)
    n_given = len(cat) + sum(dropped.values())
    ra_w, dec_w, pa_w = field_window(law, zeta_ref)
    cat, is_target = _targets.add_targets(card, cat, {"center_ra": ra_w, "center_dec": dec_w, "position_angle": pa_w},
                                          rng_tgt)
    memory.check(memory.estimate_simulation(len(cat), law.n_frames))
    cal_al, cal_ac = draw_calibration(card, rng_cal)
    cal_frame = None
    if drift_on(card):  # per-frame truth: the constant draw plus drift and jumps
        d_al, d_ac, epochs = draw_drift(card, rng_drift, law.frame_t)
        cal_frame = (cal_al[None] + d_al, cal_ac[None] + d_ac, epochs)
    state = ephemeris.gaia_state(law.jd(law.frame_t))
    bodies = ephemeris.body_states(law.jd(law.frame_t), flags.planets) if flags.planets else None
    att_frames = draw_attitude(card, law, rng_att)
    stars = Stars(*(jnp.asarray(getattr(cat, k), dtype=jnp.float64) for k in ("ra", "dec", "pmra", "pmdec", "parallax")),
                  orbit=_orbits.element_array(card, is_target))

    n_src, n_frame = len(cat), law.n_frames
    frame, source = (a.ravel() for a in np.meshgrid(np.arange(n_frame), np.arange(n_src), indexing="ij"))
    geo = frame_geometry(law, source, frame, state, bodies)
    c_in = (cal_al, cal_ac) if cal_frame is None else cal_frame[:2]
    out = {k: np.asarray(v) for k, v in forward_jit(stars, jnp.asarray(c_in[0]), jnp.asarray(c_in[1]), geo,
                                                       law_tuple(law), rows, flags,
                                                       att=attitude_on(att_frames, frame),
                                                       frame=None if cal_frame is None else jnp.asarray(frame)).items()}

    ok = (np.abs(out["t"] - law.frame_t[frame]) <= law.window) & (out["row"] >= rows[0]) & (out["row"] < rows[0] + rows[1])
    ok &= ~((law.frame_col[frame] == WFS_CCD[0]) & (out["row"] == WFS_CCD[1]))  # AF9 row 4: the WFS
    gaps = card["observations"]["row_gaps"]
    if gaps:  # an image in a row gap is not observed in that frame
        ok &= np.asarray(instrument.in_ccd(out["mu"]))
    if not np.any(ok):
        raise SimulationError("no star falls on the calibrated CCD rows within the time window")
    sel = np.flatnonzero(ok)
    out = {k: v[sel] for k, v in out.items()}
    frame, source = frame[sel], source[sel]
    _targets.check_observed(is_target, source, cat.source_id)  # before unseen stars are dropped
    seen = np.bincount(source, minlength=n_src) > 0  # stars the window holds but no CCD sees: dropped here
    if not seen.all():
        dropped["with no observation (off the calibrated CCD rows, in row gaps, or outside the time window)"] = int(np.count_nonzero(~seen))
        cat, stars, is_target = cat.select(seen), Stars(*(None if a is None else a[seen] for a in stars)), is_target[seen]
        source = (np.cumsum(seen) - 1)[source]
        n_src = len(cat)
    if catalogue is not None or card["scenario"]["catalogue"] or dropped:
        why = "; ".join(f"{n} {reason}" for reason, n in dropped.items() if n)
        logger.info("catalogue: %d of %d stars simulated%s", n_src, n_given, f", dropped {why}" if why else "")
    # noise (Table 1) and optional outliers of the AF observations
    sig_al, sig_ac = instrument.noise_sigma(cat.gmag, allow_extrapolation=card["scenario"]["allow_extrapolation"])
    sig_al, sig_ac = sig_al * card["truth"]["noise_scale"], sig_ac * card["truth"]["noise_scale"]
    n_eta, n_zeta, outlier = draw_noise(rng_noise, sig_al[source], sig_ac[source], card)
    strip = law.frame_col[frame] + 2  # index into instrument.STRIPS (AF1 = 2)
    ac_observed = ac_measured(card, cat.gmag[source])
    n_af = len(frame)
    cal_sm = None  # the SM CCDs' own AC calibration (truth.sm_calibration_sigma_mas), if any
    if card["observations"]["model"] == "gaia":  # one SM observation per star and transit, appended
        cal_sm = draw_sm_calibration(card, rng_sm)
        cal_ac_sm = cal_ac if cal_sm is None else np.concatenate([cal_sm[:, :, None], cal_ac[:, :, 1:]], axis=2)
        sm = sky_mapper(law, stars, cal_al, cal_ac_sm, frame, source, state, bodies, rows, flags, att_frames)
        n_sm = len(sm["frame"])
        out = {k: np.concatenate([v, sm[k]]) for k, v in out.items()}  # (sm["drift"] below)
        frame, source = np.concatenate([frame, sm["frame"]]), np.concatenate([source, sm["source"]])
        strip = np.concatenate([strip, np.asarray(instrument.SM_STRIP_OF_FOV)[law.frame_fov[sm["frame"]]]])
        ac_observed = np.concatenate([ac_observed, np.ones(n_sm, bool)])
        # SM noise after the AF noise (the AF draws are those of "all_2d"); SM AL is not measured
        n_eta = np.concatenate([n_eta, np.full(n_sm, np.nan)])
        n_zeta = np.concatenate([n_zeta, rng_noise.normal(size=n_sm) * sig_ac[sm["source"]]
                                 * card["effects"]["noise"]])
        outlier = np.concatenate([outlier, np.zeros(n_sm, bool)])
        drift = np.concatenate([np.zeros(n_af), sm["drift"]])
    else:
        drift = np.zeros(n_af)
    al_observed = np.arange(len(frame)) < n_af
    sig_al = np.where(al_observed, sig_al[source], np.nan)
    sig_ac = sig_ac[source]
    geo = frame_geometry(law, source, frame, state, bodies)
    eta_obs, zeta_obs = out["eta"] + n_eta, out["zeta"] + n_zeta
    row_i = out["row"] - rows[0]
    mu_obs = np.asarray(instrument.mu_of_zeta(zeta_obs, out["row"], gaps))
    if not ac_observed.all():  # 1-D windows: no AC measurement (NaN), AC position = the window's pixel
        zeta_obs = np.where(ac_observed, zeta_obs, np.nan)
        mu_obs = np.where(ac_observed, mu_obs, np.round(out["mu"]))
        n_zeta = np.where(ac_observed, n_zeta, np.nan)

    # effects: each switched off in turn at the crossing time (true field angles), in one compiled function
    att = attitude_on(att_frames, frame)
    effects = np.asarray(_effects(stars, geo, jnp.asarray(out["t"]), law_tuple(law), flags, att))
    effects = dict(zip(effect_names(flags, att) + ("orbit",) * (stars.orbit is not None), effects))
    effects["calibration"] = -np.stack([out["cal_eta"], out["cal_zeta"]])
    effects["noise"] = np.stack([n_eta, n_zeta])

    # the true plate is the weighted LSQ over the measurements that exist (a 1-D window has AC weight 0)
    truth = _truth(card, law, cat, stars, out, frame, source, np.where(al_observed, sig_al, np.inf),
                   np.where(ac_observed, sig_ac, np.inf),
                   cal_al, cal_ac, zeta_ref, state, flags, bodies, att_frames,
                   ref=~is_target[source], orbit_shift=effects.get("orbit"), drift=drift)
    plx_factor = truth.pop("plx_factor")
    if cal_sm is not None:
        truth["cal_sm"] = cal_sm
    if cal_frame is not None:  # the per-frame truth; cal_al / cal_ac: its mean over the frames
        truth.update(cal_al_frame=cal_frame[0], cal_ac_frame=cal_frame[1], cal_al=cal_frame[0].mean(axis=0),
                     cal_ac=cal_frame[1].mean(axis=0), calibration_jump_t=cal_frame[2])

    tree = _build_tree(card, seed, law, cat, out, frame, source, row_i, eta_obs, zeta_obs, mu_obs,
                       sig_al, np.where(ac_observed, sig_ac, np.nan), effects, plx_factor, truth, outlier, zeta_ref,
                       ac_observed, al_observed, strip, drift)
    if catalogue is not None:  # the card's scenario.catalogue does not say where the stars came from
        tree.attrs["catalogue"] = str(catalogue) if isinstance(catalogue, (str, bytes)) or hasattr(catalogue, "__fspath__") \
            else f"in-memory {type(catalogue).__name__} ({n_given} rows)"
    tree["constant_data"]["is_target"] = _var("source", is_target, "1",
                                              long_name="target star (not a reference star unless targets.mode = joint)")
    if stars.orbit is not None:
        for name, var in _orbits.truth_variables(np.asarray(stars.orbit)).items():
            tree["truth"][name] = var
    start = 2000.0 + (law.start_jd - scanning.J2000_JD) / 365.25  # ra, dec above: propagated to the scan start
    tree["constant_data"]["ref_epoch"] = _var(
        "source", np.array([ref_epochs.get(int(s), start) for s in cat.source_id]), "yr",
        long_name="Julian year (TCB) of the input catalogue's position; ra, dec are at the scan start",
        comment=f"scan start J{start:.6f}: stars without a catalogue epoch (synthetic field, targets) have it")
    return tree


def ac_measured(card, gmag) -> np.ndarray:
    """Which AF observations of stars of magnitude ``gmag`` measure AC (2-D windows): all
    with ``observations.model = "all_2d"``, else those with G < ``observations.af_2d_gmag_max``."""
    ob = card["observations"]
    gmag = np.asarray(gmag)
    return np.ones(gmag.shape, bool) if ob["model"] == "all_2d" else gmag < ob["af_2d_gmag_max"]


def sky_mapper(law, stars, cal_al, cal_ac, frame, source, state, bodies, rows, flags, att_frames) -> dict:
    """The Sky Mapper observations (``observations.model = "gaia"``): one per star and transit
    in which the star has AF observations (the SM detection assigns the AF windows), SM1 in
    the preceding FoV, SM2 in the following, at the SM strip's nominal AL angle
    (:func:`physics.instrument.sm_eta`, UNVERIFIED).  Each belongs to its transit's AF1 frame
    (``frame``), so that ``eta`` = SM line + omega (t - AF1 frame epoch) is the star's AL angle
    at that frame's epoch, as for AF1.  The calibration applied is that of the row's AF1 CCD
    (``col`` 0) in ``cal_al``, ``cal_ac`` (the constant draw, also when the AF truth drifts
    in time): by default the SM CCD shares it; with ``truth.sm_calibration_sigma_mas`` the
    caller passes ``cal_ac`` with column 0 replaced by the SM CCDs' own AC calibration
    (:func:`draw_sm_calibration`; SM AL, not measured, keeps AF1's: it only moves the crossing
    time, by ~1e-5 s) (docs/physics.md sec. 1).  An SM crossing off the calibrated rows (or in a
    row gap) is dropped.  Returns the :func:`forward` dict plus ``frame`` and ``source``."""
    af1 = np.full(int(law.frame_transit.max()) + 1, -1)
    af1[law.frame_transit[law.frame_col == 0]] = np.flatnonzero(law.frame_col == 0)
    pairs = np.unique(np.stack([law.frame_transit[frame], source], 1), axis=0)
    fr, src = af1[pairs[:, 0]], pairs[:, 1]
    geo = frame_geometry(law, src, fr, state, bodies)
    geo = geo._replace(eta_ref=instrument.sm_eta(geo.fov, law.column_pitch))
    out = {k: np.asarray(v) for k, v in forward_jit(stars, jnp.asarray(cal_al), jnp.asarray(cal_ac), geo,
                                                       law_tuple(law), rows, flags,
                                                       att=attitude_on(att_frames, fr)).items()}
    ok = (out["row"] >= rows[0]) & (out["row"] < rows[0] + rows[1])
    if len(rows) > 2 and rows[2]:
        ok &= np.asarray(instrument.in_ccd(out["mu"]))
    # the nominal AC aberration drift from the AF1 epoch back to the SM epoch (Gaia's
    # acceleration, from the orbit: analyst's knowledge, like field_rotation_rate)
    z_axis = np.asarray(jax.vmap(lambda t: scanning.attitude(t, *law_tuple(law)[:5])[:, 2])(jnp.asarray(law.frame_t)))
    rate = np.einsum("fi,fi->f", state.acceleration, z_axis)  # d zeta / dt [rad/d] (first order in v)
    drift = flags.aberration * rate[fr] * (instrument.column_eta(0, law.column_pitch) - np.asarray(geo.eta_ref)) / law.omega
    return {**{k: v[ok] for k, v in out.items()}, "frame": fr[ok], "source": src[ok], "drift": drift[ok]}


def _truth(card, law, cat, stars, out, frame, source, sig_al, sig_ac, cal_al, cal_ac, zeta_ref, state, flags,
           bodies=None, att_frames=None, ref=None, orbit_shift=None, drift=None):
    """Every latent of the analyst's plate model, in the model's coordinates.

    ``eta0, zeta0``: the noiseless, calibrated gnomonic coordinates (``plate.to_tangent``)
    of each star in the reference frame (frame 0; plate = identity).  ``pm_eta,
    pm_zeta``: their time derivative for the star's true motion in the reference frame's
    attitude, by forward-mode differentiation of the physics chain.  ``plate``: per frame, the weighted LSQ
    affine map from the frame's noiseless calibrated coordinates onto
    ``(eta0 + pm_eta dt, zeta0 + pm_zeta dt)`` (the best linear plate); its residual is
    the model misfit the linear plate model cannot absorb (``effects/model_misfit``).
    The plates are fitted to the reference stars' observations only (``ref``, on obs:
    targets excluded), the misfit is evaluated on every observation.  ``sig_al`` is
    infinite for Sky Mapper rows (no AL): they take no part in ``eta0, zeta0``; ``drift``
    (obs,) is their known AC aberration drift (``constant_data/zeta_drift``), removed as the
    plate model removes it.
    """
    n_src, n_frame = len(cat), law.n_frames
    drift = 0.0 if drift is None else drift  # known AC aberration drift of SM rows, removed as the model does

    def tangent(eta, zeta):
        x, y = to_tangent(eta + out["cal_eta"], zeta + out["cal_zeta"] - drift, law.frame_eta_ref[frame])
        return (np.asarray(a) for a in rotate(x, y, field_rotation_rate(law) * (out["t"] - law.frame_t[frame])))

    x, y = tangent(out["eta"], out["zeta"])
    # reference-frame geometry for every star (frame 0 epoch and attitude)
    src = np.arange(n_src)
    geo0 = frame_geometry(law, src, np.zeros(n_src, int), state, bodies)
    att0 = attitude_on(att_frames, np.zeros(n_src, int))  # the reference frame's attitude at its epoch
    t0 = jnp.zeros(n_src)
    lt = law_tuple(law)

    orbit_free = stars._replace(orbit=None)  # eta0, pm: the barycentre's (the orbit is in truth/orbit_*)

    def snap(tp):
        e, z = snapshot(orbit_free, geo0, t0, lt, flags._replace(proper_motion=True), t_pos=tp, att=att0)
        return jnp.stack(to_tangent(e, z, law.frame_eta_ref[0]))

    (eta0, zeta0), (pm_eta, pm_zeta) = (np.array(a) for a in jax.jvp(snap, (t0,), (jnp.ones(n_src),)))
    if not flags.proper_motion:
        pm_eta, pm_zeta = np.zeros(n_src), np.zeros(n_src)
    in0 = (frame == 0) & np.isfinite(sig_al)  # the AF rows of frame 0 (not its Sky Mapper rows)
    x0, y0 = (x, y) if orbit_shift is None else tangent(out["eta"] - orbit_shift[0], out["zeta"] - orbit_shift[1])
    eta0[source[in0]] = x0[in0]  # with an orbit (targets.orbit): the barycentre's (its displacement taken off)
    zeta0[source[in0]] = y0[in0]

    # the analyst's parallax factors (reference-frame coordinates, Gaia at each observation's
    # epoch: the frame's position moved on by its velocity, as in proper_direction)
    g0 = frame_geometry(law, source, np.zeros(len(source), int), state, bodies)
    r_t = state.position[frame] + state.velocity[frame] * (C.C_AU_DAY * (out["t"] - law.frame_t[frame]))[:, None]
    plxf = np.asarray(parallax_factors(orbit_free, g0._replace(r_obs=jnp.asarray(r_t)), lt, flags, float(law.frame_eta_ref[0]),
                                       attitude_on(att_frames, np.zeros(len(source), int))))
    dt = out["t"] - law.frame_t[0]
    tx = eta0[source] + pm_eta[source] * dt
    ty = zeta0[source] + pm_zeta[source] * dt
    if flags.parallax:  # the true star positions the plates map onto include the parallax (relative to frame 0)
        ref_f = np.zeros((2, n_src))
        ref_f[:, source[in0]] = plxf[:, in0]
        tx = tx + np.asarray(cat.parallax)[source] * (plxf[0] - ref_f[0, source])
        ty = ty + np.asarray(cat.parallax)[source] * (plxf[1] - ref_f[1, source])
    w_al, w_ac = 1.0 / sig_al**2, 1.0 / sig_ac**2
    plate = np.zeros((n_frame, 6))
    quad = np.zeros((n_frame, 12))
    mis = np.zeros((2, len(x)))
    ref = np.ones(len(x), bool) if ref is None else ref
    for k in range(n_frame):
        m, mf = (frame == k) & ref, frame == k
        if m.sum() < 6:
            continue
        (ca, cz), _ = _affine_fit(x[m], y[m], tx[m], ty[m], w_al[m], w_ac[m])
        plate[k] = np.concatenate([ca, cz])
        M = np.stack([x[mf], y[mf], np.ones(mf.sum())], -1)
        mis[0, mf], mis[1, mf] = tx[mf] - M @ ca, ty[mf] - M @ cz
        if m.sum() >= 12:
            (qa, qz), _ = _affine_fit(x[m], y[m], tx[m], ty[m], w_al[m], w_ac[m], quadratic=True)
            quad[k] = np.concatenate([qa, qz])
    plate[0] = [1, 0, 0, 0, 1, 0]
    quad[0] = [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0]
    extra = {} if att_frames is None else {"attitude_frame": att_frames[0]}
    return dict(**extra, plx_factor=plxf, eta0=eta0, zeta0=zeta0, pm_eta=pm_eta, pm_zeta=pm_zeta, plate=plate,
                plate_quadfit_linear=quad[:, [0, 1, 2, 6, 7, 8]], plate_quad=quad[:, [3, 4, 5, 9, 10, 11]],
                parallax=np.asarray(cat.parallax), cal_al=cal_al, cal_ac=cal_ac, model_misfit=mis)


def _var(dims, data, units, **attrs):
    return xr.Variable(dims, np.asarray(data), attrs={"units": units, **attrs})


def _build_tree(card, seed, law, cat, out, frame, source, row_i, eta_obs, zeta_obs, mu_obs,
                sig_al, sig_ac, effects, plx_factor, truth, outlier, zeta_ref, ac_observed, al_observed, strip, drift):
    n_cols = card["scan"]["n_columns"]
    cal_coords = {"fov": FOV_LABELS, "ccd_row": np.asarray(card["instrument"]["ccd_rows"]),
                  "ccd_col": np.arange(1, n_cols + 1), "degree": np.arange(3)}
    obs_coord = {"obs": np.arange(len(frame))}
    source_coord = xr.Variable("source", cat.source_id.astype(np.int64), SOURCE_COORD_ATTRS)  # .sel(source=<id>)
    observed = xr.Dataset(
        {"eta": _var("obs", eta_obs, "rad", long_name="AL field angle at the frame epoch (uncalibrated)",
                     comment="NaN where constant_data/al_observed is false (Sky Mapper: no AL measurement)"),
         "zeta": _var("obs", zeta_obs, "rad", long_name="AC field angle (uncalibrated)",
                      comment="NaN where constant_data/ac_observed is false (1-D window: no AC measurement)")},
        coords=obs_coord,
    )
    const = xr.Dataset(
        {
            "source_idx": _var("obs", source.astype(np.int64), "1"),
            "frame_idx": _var("obs", frame.astype(np.int64), "1"),
            "transit_idx": _var("obs", law.frame_transit[frame].astype(np.int64), "1"),
            "fov_idx": _var("obs", law.frame_fov[frame].astype(np.int64), "1"),
            "ccd_row_idx": _var("obs", row_i.astype(np.int64), "1", long_name="index on ccd_row"),
            "ccd_col_idx": _var("obs", law.frame_col[frame].astype(np.int64), "1", long_name="index on ccd_col"),
            "t": _var("obs", out["t"], "d", long_name="crossing time since scan start (TCB)"),
            "mu": _var("obs", mu_obs, "pix", long_name="AC pixel coordinate (1-D windows: the window's pixel)"),
            "sigma_eta": _var("obs", sig_al, "rad", comment="NaN where al_observed is false"),
            "sigma_zeta": _var("obs", sig_ac, "rad", comment="NaN where ac_observed is false"),
            "al_observed": _var("obs", al_observed, "1",
                                long_name="eta (AL) was measured; false: a Sky Mapper observation (AC only)"),
            "zeta_drift": _var("obs", drift, "rad",
                               long_name="nominal AC aberration drift (Gaia's acceleration) from the AF1 epoch to "
                                         "a Sky Mapper observation; 0 for AF rows; the plate model subtracts it"),
            "strip": _var("obs", np.asarray(instrument.STRIPS)[strip], "1",
                          long_name="CCD strip of the observation: AF1..AF9, or SM1/SM2 (Sky Mapper, AC only; "
                                    "in its transit's AF1 frame)"),
            "ac_observed": _var("obs", ac_observed, "1",
                                long_name="zeta (AC) was measured (2-D window); false: 1-D window, zeta is NaN"),
            "plx_factor_eta": _var("obs", plx_factor[0], "rad/rad", long_name="d eta0 / d parallax (reference frame)"),
            "plx_factor_zeta": _var("obs", plx_factor[1], "rad/rad", long_name="d zeta0 / d parallax (reference frame)"),
            "source_id": _var("source", cat.source_id.astype(np.int64), "1"),
            "gmag": _var("source", cat.gmag, "mag"),
            "ra": _var("source", cat.ra, "rad"),
            "dec": _var("source", cat.dec, "rad"),
            "frame_t": _var("frame", law.frame_t, "d", long_name="frame epoch: NEP crossing of the column"),
            "frame_transit": _var("frame", law.frame_transit.astype(np.int64), "1"),
            "frame_col": _var("frame", law.frame_col.astype(np.int64), "1"),
            "frame_fov": _var("frame", law.frame_fov.astype(np.int64), "1"),
            "frame_eta_ref": _var("frame", law.frame_eta_ref, "rad", long_name="nominal AL angle of the column"),
            "zeta_ref": _var((), zeta_ref, "rad", long_name="nominal AC centre of the calibrated rows"),
            "field_rotation_rate": _var((), field_rotation_rate(law), "rad/d",
                                        long_name="nominal EPSL rotation rate about the ecliptic pole"),
        },
        coords={**obs_coord, "source": source_coord, "frame": np.arange(law.n_frames), **cal_coords},
    )
    cal_dims = ("fov", "ccd_row", "ccd_col", "degree")
    tr = xr.Dataset(
        {
            "eta0": _var("source", truth["eta0"], "rad"),
            "zeta0": _var("source", truth["zeta0"], "rad"),
            "pm_eta": _var("source", truth["pm_eta"], "rad/d"),
            "pm_zeta": _var("source", truth["pm_zeta"], "rad/d"),
            "parallax": _var("source", truth["parallax"], "rad"),
            "plate": xr.Variable(("frame", "plate_coeff"), np.asarray(truth["plate"]), dict(PLATE_ATTRS)),
            "plate_quadfit_linear": xr.Variable(("frame", "plate_coeff"), np.asarray(truth["plate_quadfit_linear"]),
                                                dict(PLATE_ATTRS)),
            "plate_quad": _var(("frame", "quad_coeff"), truth["plate_quad"], "1/rad"),
            "cal_al": _var(cal_dims, truth["cal_al"], "rad"),
            "cal_ac": _var(cal_dims, truth["cal_ac"], "rad"),
            **({k: _var(("frame", *cal_dims), truth[k], "rad", long_name="true calibration at the frame epoch "
                        "(time-dependent: truth.calibration_drift_mas_per_day, _jump_*); cal_al, cal_ac are its mean")
                for k in ("cal_al_frame", "cal_ac_frame") if k in truth}),
            **({"cal_sm": _var(("fov", "ccd_row", "degree"), truth["cal_sm"], "rad",
                               long_name="true Sky Mapper AC calibration (fov: SM1 preceding, SM2 following)")}
               if "cal_sm" in truth else {}),
            **({"calibration_jump_t": _var("calibration_jump", truth["calibration_jump_t"], "d",
                                           long_name="epochs of the calibration jumps")}
               if "calibration_jump_t" in truth else {}),
            **({"attitude_frame": _var(("frame", "srs_axis"), truth["attitude_frame"], "rad",
                                       long_name="per-frame rigid attitude error: rotation vector in SRS axes")}
               if "attitude_frame" in truth else {}),
        },
        coords={"source": source_coord, "frame": np.arange(law.n_frames), "plate_coeff": PLATE_COEFFS,
                "quad_coeff": QUAD_COEFFS, **cal_coords,
                **({"srs_axis": ["x", "y", "z"]} if "attitude_frame" in truth else {})},
    )
    eff = xr.Dataset(
        {
            **{f"{k}_{ax}": _var("obs", v[i], "rad") for k, v in effects.items() for i, ax in enumerate(("eta", "zeta"))},
            "model_misfit_eta": _var("obs", truth["model_misfit"][0], "rad", long_name="linear plate model misfit"),
            "model_misfit_zeta": _var("obs", truth["model_misfit"][1], "rad", long_name="linear plate model misfit"),
            "outlier": _var("obs", outlier.astype(np.int8), "1"),
        },
        coords=obs_coord,
    )
    root = xr.Dataset(attrs={
        "title": "diffastro_bayes simulation",
        KIND_ATTR: "simulation",
        "card": cards.dumps(card),
        "card_name": card["name"],
        "seed": int(seed),
        "package_version": __version__,
        "start_jd_tcb": law.start_jd,
    })
    return xr.DataTree.from_dict({
        "/": root, "observed_data": observed, "constant_data": const, "truth": tr, "truth/effects": eff,
    })
