"""The analyst's overlapping-frame plate model (Abbas et al. 2017, Eq. 6).

For observation ``o`` of star ``j`` in frame ``i`` (field of view ``f``, CCD row and
column ``n``) with AC pixel coordinate ``mu``::

    eta' = eta_o + sum_r cal_al[f, row, n, r] L*_r(mu)                (calibrated)
    zeta' = zeta_o + sum_r cal_ac[f, row, n, r] L*_r(mu)
    (x, y) = gnomonic projection of (eta', zeta') about (eta_ref[i], 0)
    eta0_j + pm_eta_j dt_o (+ plx_j dP_eta)  = a_i x + b_i y + c_i  (+ quadratic terms)
    zeta0_j + pm_zeta_j dt_o (+ plx_j dP_zeta) = d_i x + e_i y + f_i (+ quadratic terms)

``eta_ref`` is the nominal AL angle of the frame's CCD column (an instrument constant
recorded in ``constant_data``), where the field centre crosses at the frame epoch, so
that ``c, f`` are small offsets and ``a, e ~ 1``.  The paper fits Eq. 6 in field
angles; we fit it in the gnomonic coordinates of each frame (``to_tangent``), where
the field rotation between frames is exactly linear.  Observations of one frame are
not simultaneous (+-12 s around the frame epoch): besides the spin, which the transit
time absorbs, the EPSL attitude turns about the ecliptic pole (= the field centre) at
the Sun's mean motion.  That nominal rotation, ``field_rotation_rate * (t - t_frame)``
(a scanning-law constant in ``constant_data``), is applied about the tangent point;
without it a linear plate model leaves an ~8 uas rms (33 uas max) misfit over 24 h.  Frame 0 (the
reference frame) has the identity plate.  Every measured quantity has an error
(errors in variables, as in GaussFit): the model predicts the *observed* field angles
by inverting the plate, so the reference frame's own observations constrain
``eta0, zeta0`` with their noise.

``model.plate_coordinates = "field_angles"`` selects the paper's literal Eq. 6 instead
(:func:`predict_local_field_angles`): the plate acts on the calibrated field angles
themselves, ``(x, y) = (eta' - eta_ref, zeta')`` (the ``eta_ref`` shift only
reparametrises ``c``), with no gnomonic projection and no intra-frame rotation; the
linear plate then cannot follow the field rotation between frames exactly (a misfit floor
of several uas, ``docs/physics.md`` sec. 8).

This module only reads ``observed_data`` and ``constant_data``; it never sees the
simulator's truth.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from diffastro_bayes.io.trees import observed_mask, sky_mapper_mask
from diffastro_bayes.physics import instrument
from diffastro_bayes.physics.geometry import from_tangent, rotate

PLATE_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
PLATE_COORDINATES = ("gnomonic", "field_angles")
"""``model.plate_coordinates``: today's default (gnomonic coordinates with the nominal
intra-frame rotation) or the paper's literal Eq. 6 in field angles."""


class Layout(NamedTuple):
    """Static sizes and switches of a plate model (hashable, for jit)."""

    n_src: int
    n_frame: int
    n_rows: int
    n_cols: int
    pm: bool = True
    parallax: bool = False
    calibration: bool = True
    quadratic: bool = False
    plate_coordinates: str = "gnomonic"  # one of PLATE_COORDINATES
    n_seg: int = 1  # calibration time segments (model.calibration_segment_days; 1 = today's model)
    sm_calibration: bool = False  # Sky Mapper AC calibration unknowns cal_sm (model.sm_calibration)

    @property
    def ns(self) -> int:
        """Parameters per star: eta0, zeta0 (, pm_eta, pm_zeta) (, parallax)."""
        return 2 + 2 * self.pm + self.parallax

    @property
    def n_plate_coef(self) -> int:
        return 12 if self.quadratic else 6

    @property
    def n_plate(self) -> int:
        return (self.n_frame - 1) * self.n_plate_coef

    @property
    def n_ccd(self) -> int:
        """Calibrated CCDs: fov x row x col."""
        return 2 * self.n_rows * self.n_cols

    @property
    def n_cal_cells(self) -> int:
        """Calibration cells (segment, CCD): the solver sums the normal equations over them."""
        return self.n_seg * self.n_ccd

    @property
    def n_cal_one(self) -> int:
        """Coefficients of one direction (AL or AC): segment x fov x row x col x degree."""
        return self.n_cal_cells * 3

    @property
    def n_sm_cells(self) -> int:
        """Sky Mapper calibration cells (SM1 preceding, SM2 following) x row, AC only
        (``model.sm_calibration``; 0 without)."""
        return 2 * self.n_rows if self.sm_calibration and self.calibration else 0

    @property
    def n_cal(self) -> int:
        """Calibration coefficients: AL and AC of the AF CCDs, then the SM AC ones (``cal_sm``)."""
        return 2 * self.n_cal_one + 3 * self.n_sm_cells if self.calibration else 0

    def sm_index(self, fov, row, degree=0):
        """Index in ``theta_g`` of SM AC calibration coefficient ``degree`` of (strip = ``fov``, row)."""
        return self.n_plate + 2 * self.n_cal_one + 3 * (np.asarray(fov) * self.n_rows + np.asarray(row)) + degree

    def cal_cells_gidx(self) -> np.ndarray:
        """(n_cal_cells + n_sm_cells, 2, 3): index in ``theta_g`` of (cell, direction, degree),
        the AF cells (segment, CCD) first, then the SM cells (strip, row), whose AL entries are
        ``n_global`` (no parameter: SM measures AC only)."""
        M = self.n_cal_cells
        cell = np.arange(M)[:, None, None]
        af = self.n_plate + np.arange(2)[None, :, None] * self.n_cal_one + 3 * cell + np.arange(3)[None, None, :]
        k = np.arange(self.n_sm_cells)
        sm = np.stack([np.full((len(k), 3), self.n_global),
                       self.n_plate + 2 * self.n_cal_one + 3 * k[:, None] + np.arange(3)[None]], 1)
        return np.concatenate([af, sm.reshape(-1, 2, 3)]).astype(np.int64)

    def cal_keep(self):
        """With SM cells: which entries of the cells' (direction, cell, degree) order are
        parameters, in ``theta_g``'s calibration order (AF AL, AF AC, SM AC); None without."""
        if not self.n_sm_cells:
            return None
        M, Ms = self.n_cal_cells, self.n_sm_cells
        ext = np.arange(2 * 3 * (M + Ms)).reshape(2, M + Ms, 3)
        return np.concatenate([ext[0, :M].ravel(), ext[1].ravel()])

    @property
    def n_global(self) -> int:
        return self.n_plate + self.n_cal

    @property
    def n_params(self) -> int:
        return self.n_src * self.ns + self.n_global

    def ccd_index(self, fov, row, col):
        """Flat CCD index ``(fov * n_rows + row) * n_cols + col`` (0-based row and column;
        scalars or integer arrays), the order of the calibration cells."""
        return (np.asarray(fov) * self.n_rows + np.asarray(row)) * self.n_cols + np.asarray(col)

    def cal_index(self, direction: int, fov, row, col, degree=0, segment=0):
        """Index in ``theta_g`` of calibration coefficient ``degree`` of a CCD in time
        ``segment``, ``direction`` 0 (AL) or 1 (AC).  Order: direction, segment, CCD, degree."""
        cell = np.asarray(segment) * self.n_ccd + self.ccd_index(fov, row, col)
        return self.n_plate + direction * self.n_cal_one + 3 * cell + degree

    @property
    def cal_shape(self) -> tuple:
        """Shape of ``cal_al`` / ``cal_ac``: (fov, row, col, degree), with a leading
        ``segment`` axis when there is more than one segment."""
        return ((self.n_seg,) if self.n_seg > 1 else ()) + (2, self.n_rows, self.n_cols, 3)

    def star_names(self) -> list[str]:
        return ["eta0", "zeta0"] + (["pm_eta", "pm_zeta"] if self.pm else []) + (["parallax"] if self.parallax else [])


class PlateData(NamedTuple):
    """Observation arrays the plate model needs (all float64 / int64, on ``obs``)."""

    eta: jax.Array
    zeta: jax.Array
    sigma_eta: jax.Array
    sigma_zeta: jax.Array
    source: jax.Array
    frame: jax.Array
    fov: jax.Array
    row: jax.Array
    col: jax.Array
    leg: jax.Array  # (obs, 3) L*_r(mu)
    dt: jax.Array  # t - t(reference frame) [day]
    dplx_eta: jax.Array  # parallax factor relative to the reference frame
    dplx_zeta: jax.Array
    eta_ref: jax.Array  # (obs,) nominal column AL angle
    spin: jax.Array  # (obs,) nominal field rotation since the frame epoch [rad]
    observed: jax.Array  # (obs, 2) bool: AL, AC measured (io.observed_mask); where false, the
    #   angle is 0 and its sigma 1 here (finite stand-ins the likelihood never uses)
    segment: jax.Array | None = None  # (obs,) calibration time segment of the frame (None: all 0)
    sm: jax.Array | None = None  # (obs,) bool: a Sky Mapper row, with model.sm_calibration (None: without)


def frame_segments(frame_t, days: float) -> np.ndarray:
    """Calibration segment of each frame (frame,): frames whose epochs lie within ``days``
    of each other from frame 0 on share one (``floor((t - t_0) / days)``); ``days = 0``:
    one segment.  Segments are numbered 0.. without gaps (an empty span is skipped)."""
    t = np.asarray(frame_t, float)
    if not days:
        return np.zeros(t.shape, np.int64)
    raw = np.floor((t - t[0]) / days + 1e-9).astype(np.int64)
    return np.unique(raw, return_inverse=True)[1].reshape(t.shape).astype(np.int64)


def segment_bounds(frame_t, days: float):
    """(start, end) [day] of each segment: its first and last frame epoch."""
    seg = frame_segments(frame_t, days)
    t = np.asarray(frame_t, float)
    return (np.array([t[seg == s].min() for s in range(seg.max() + 1)]),
            np.array([t[seg == s].max() for s in range(seg.max() + 1)]))


def layout_from(tree: xr.DataTree, card: dict) -> Layout:
    cd = tree["constant_data"]
    m = card["model"]
    n_seg = int(frame_segments(cd["frame_t"].values, m["calibration_segment_days"]).max()) + 1 \
        if m["calibration"] else 1
    return Layout(
        n_src=cd.sizes["source"], n_frame=cd.sizes["frame"], n_rows=cd.sizes["ccd_row"], n_cols=cd.sizes["ccd_col"],
        pm=m["proper_motion"], parallax=m["parallax"], calibration=m["calibration"], quadratic=m["quadratic"],
        plate_coordinates=m["plate_coordinates"], n_seg=n_seg, sm_calibration=m["sm_calibration"],
    )


def with_angles(data: PlateData, eta, zeta) -> PlateData:
    """``data`` with other observed angles ``eta, zeta`` (obs,) [rad]; entries that
    ``data.observed`` marks as not measured (NaN in files) become the finite stand-in 0."""
    return data._replace(eta=jnp.where(data.observed[..., 0], eta, 0.0),
                         zeta=jnp.where(data.observed[..., 1], zeta, 0.0))


def data_from(tree: xr.DataTree, card: dict | None = None) -> PlateData:
    """Plate-model inputs from an observation DataTree (observed_data + constant_data);
    ``card``: for the frames' calibration segments (``model.calibration_segment_days``;
    without a card, one segment).

    Measurements the file's masks (:func:`io.observed_mask`) mark as absent (NaN) enter
    ``PlateData`` as angle 0 and sigma 1, with ``observed`` false: the likelihood, the
    normal equations and the residuals skip them.  A Sky Mapper observation
    (:func:`io.sky_mapper_mask`) is predicted with its transit's AF1 plate at its own epoch
    (the nominal intra-frame rotation ``spin`` covers the ~9 s to the AF1 epoch, and the
    file's ``zeta_drift``, the nominal AC aberration drift over that interval from Gaia's
    orbit, is subtracted from its ``zeta``), with the AC calibration of its row's AF1 CCD
    (``ccd_col_idx`` 0), which the SM CCD shares (docs/physics.md sec. 1)."""
    od, cd = tree["observed_data"], tree["constant_data"]
    mask = observed_mask(cd)
    g = lambda name: np.asarray(cd[name].values)  # noqa: E731
    frame, source = g("frame_idx"), g("source_idx")
    dt = g("t") - g("frame_t")[0]
    pe, pz = g("plx_factor_eta"), g("plx_factor_zeta")
    ref_e, ref_z = np.zeros(cd.sizes["source"]), np.zeros(cd.sizes["source"])
    in0 = frame == 0
    ref_e[source[in0]], ref_z[source[in0]] = pe[in0], pz[in0]
    def angle(v, j, fill):
        return jnp.asarray(np.where(mask[:, j], np.asarray(v, dtype=float), fill))

    zeta = np.asarray(od["zeta"].values, dtype=float)
    if "zeta_drift" in cd.data_vars:  # the known AC aberration drift of Sky Mapper rows (io.trees)
        zeta = zeta - g("zeta_drift")
    return PlateData(
        eta=angle(od["eta"].values, 0, 0.0), zeta=angle(zeta, 1, 0.0),
        sigma_eta=angle(g("sigma_eta"), 0, 1.0), sigma_zeta=angle(g("sigma_zeta"), 1, 1.0),
        source=jnp.asarray(source), frame=jnp.asarray(frame), fov=jnp.asarray(g("fov_idx")),
        row=jnp.asarray(g("ccd_row_idx")), col=jnp.asarray(g("ccd_col_idx")),
        leg=instrument.legendre_star(jnp.asarray(g("mu"))), dt=jnp.asarray(dt),
        dplx_eta=jnp.asarray(pe - ref_e[source]), dplx_zeta=jnp.asarray(pz - ref_z[source]),
        eta_ref=jnp.asarray(g("frame_eta_ref")[frame]),
        spin=jnp.asarray(float(g("field_rotation_rate")) * (g("t") - g("frame_t")[frame])),
        observed=jnp.asarray(mask),
        segment=jnp.asarray(frame_segments(g("frame_t"), card["model"]["calibration_segment_days"]
                                           if card is not None and card["model"]["calibration"] else 0.0)[frame]),
        sm=jnp.asarray(sky_mapper_mask(cd)) if card is not None and card["model"]["sm_calibration"] else None,
    )


# --- parameters <-> vectors -----------------------------------------------------------


def split_global(lay: Layout, theta_g) -> dict:
    """Global vector (G,) -> ``plate`` (frame - 1, 6) of the free frames (1..), ``plate_quad``,
    ``cal_al``, ``cal_ac`` (2, row, col, 3), as the layout has them."""
    nc = lay.n_plate_coef
    plates = theta_g[: lay.n_plate].reshape(lay.n_frame - 1, nc)
    p = {"plate": plates[:, :6]}
    if lay.quadratic:
        p["plate_quad"] = plates[:, 6:]
    if lay.calibration:
        shape = lay.cal_shape
        p["cal_al"] = theta_g[lay.n_plate : lay.n_plate + lay.n_cal_one].reshape(shape)
        p["cal_ac"] = theta_g[lay.n_plate + lay.n_cal_one : lay.n_plate + 2 * lay.n_cal_one].reshape(shape)
        if lay.n_sm_cells:
            p["cal_sm"] = theta_g[lay.n_plate + 2 * lay.n_cal_one :].reshape(2, lay.n_rows, 3)
    return p


def join_global(lay: Layout, parts: dict):
    """Inverse of :func:`split_global` (plates of the free frames only)."""
    plates = jnp.asarray(parts["plate"])
    if lay.quadratic:
        plates = jnp.concatenate([plates, jnp.asarray(parts["plate_quad"])], axis=1)
    g = [plates.reshape(-1)]
    if lay.calibration:
        g += [jnp.asarray(parts["cal_al"]).reshape(-1), jnp.asarray(parts["cal_ac"]).reshape(-1)]
        if lay.n_sm_cells:
            g.append(jnp.asarray(parts["cal_sm"]).reshape(-1))
    return jnp.concatenate(g)


def unpack(lay: Layout, theta_s, theta_g) -> dict:
    """Star block (src, ns) and global vector (G,) -> named parameter arrays (``plate``
    and ``plate_quad`` over all frames, frame 0 the fixed identity)."""
    p = {"eta0": theta_s[:, 0], "zeta0": theta_s[:, 1]}
    k = 2
    if lay.pm:
        p["pm_eta"], p["pm_zeta"] = theta_s[:, 2], theta_s[:, 3]
        k = 4
    if lay.parallax:
        p["parallax"] = theta_s[:, k]
    g = split_global(lay, theta_g)
    p["plate"] = jnp.concatenate([jnp.asarray(PLATE_IDENTITY)[None], g.pop("plate")], axis=0)
    if lay.quadratic:
        p["plate_quad"] = jnp.concatenate([jnp.zeros((1, 6)), g.pop("plate_quad")], axis=0)
    p.update(g)
    return p


def pack(lay: Layout, p: dict):
    """Inverse of :func:`unpack` (frame 0's plate is dropped: it is fixed)."""
    cols = [p["eta0"], p["zeta0"]]
    if lay.pm:
        cols += [p["pm_eta"], p["pm_zeta"]]
    if lay.parallax:
        cols += [p["parallax"]]
    theta_s = jnp.stack([jnp.asarray(c) for c in cols], axis=1)
    free = {k: jnp.asarray(v)[1:] if k in ("plate", "plate_quad") else v
            for k, v in p.items() if k in ("plate", "plate_quad", "cal_al", "cal_ac", "cal_sm")}
    return theta_s, join_global(lay, free)


# --- the model ------------------------------------------------------------------------


def _invert_plate(plate, quad, X, Y, n_newton=2):
    """Solve X = a x + b y + c (+ q), Y = d x + e y + f (+ q) for (x, y)."""
    a, b, c, d, e, f = (plate[..., i] for i in range(6))
    det = a * e - b * d
    u, v = X - c, Y - f
    x = (e * u - b * v) / det
    y = (a * v - d * u) / det
    if quad is None:
        return x, y
    for _ in range(n_newton):
        qx = quad[..., 0] * x * x + quad[..., 1] * x * y + quad[..., 2] * y * y
        qy = quad[..., 3] * x * x + quad[..., 4] * x * y + quad[..., 5] * y * y
        # residual of the full equations and the Jacobian of the quadratic map
        rx = a * x + b * y + c + qx - X
        ry = d * x + e * y + f + qy - Y
        j11 = a + 2 * quad[..., 0] * x + quad[..., 1] * y
        j12 = b + quad[..., 1] * x + 2 * quad[..., 2] * y
        j21 = d + 2 * quad[..., 3] * x + quad[..., 4] * y
        j22 = e + quad[..., 4] * x + 2 * quad[..., 5] * y
        dd = j11 * j22 - j12 * j21
        x = x - (j22 * rx - j12 * ry) / dd
        y = y - (j11 * ry - j21 * rx) / dd
    return x, y


def predict_local(X, Y, plate, quad, cal_al, cal_ac, leg, eta_ref, spin, coords: str = "gnomonic"):
    """Elementwise plate model: reference-frame position (X, Y) at the observation epoch
    -> predicted observed (eta, zeta).  ``plate`` (..., 6), ``quad`` (..., 6) or None,
    ``cal_al``, ``cal_ac``, ``leg`` (..., 3) (zeros when calibration is off); ``spin``
    the nominal field rotation since the frame epoch, ``field_rotation_rate * tau`` [rad].
    ``coords`` (static): ``"field_angles"`` hands over to :func:`predict_local_field_angles`."""
    if coords == "field_angles":
        return predict_local_field_angles(X, Y, plate, quad, cal_al, cal_ac, leg, eta_ref)
    x, y = rotate(*_invert_plate(plate, quad, X, Y), -spin)
    eta, zeta = from_tangent(x, y, eta_ref)
    eta = eta - jnp.sum(cal_al * leg, axis=-1)
    zeta = zeta - jnp.sum(cal_ac * leg, axis=-1)
    return eta, zeta


def predict_local_field_angles(X, Y, plate, quad, cal_al, cal_ac, leg, eta_ref):
    """The paper's literal Eq. 6: the plate maps calibrated field angles
    ``(eta' - eta_ref, zeta')`` linearly onto the reference frame (no projection, no
    intra-frame rotation).  Arguments as :func:`predict_local`."""
    x, y = _invert_plate(plate, quad, X, Y)
    eta = x + eta_ref - jnp.sum(cal_al * leg, axis=-1)
    zeta = y - jnp.sum(cal_ac * leg, axis=-1)
    return eta, zeta


def star_position(star, dt, dplx_eta, dplx_zeta, lay: Layout):
    """Reference-frame position (X, Y) of a star vector (..., ns) at ``dt`` [day]."""
    X, Y = star[..., 0], star[..., 1]
    if lay.pm:
        X = X + star[..., 2] * dt
        Y = Y + star[..., 3] * dt
    if lay.parallax:
        X = X + star[..., -1] * dplx_eta
        Y = Y + star[..., -1] * dplx_zeta
    return X, Y


def predict(p: dict, data: PlateData, coords: str = "gnomonic"):
    """Predicted observed field angles (eta, zeta) [rad] on ``obs``.

    ``p`` holds named parameters as from :func:`unpack` (``plate`` includes frame 0);
    ``coords`` the layout's ``plate_coordinates``.
    """
    s = data.source
    X = p["eta0"][s]
    Y = p["zeta0"][s]
    if "pm_eta" in p:
        X = X + p["pm_eta"][s] * data.dt
        Y = Y + p["pm_zeta"][s] * data.dt
    if "parallax" in p:
        X = X + p["parallax"][s] * data.dplx_eta
        Y = Y + p["parallax"][s] * data.dplx_zeta
    quad = p["plate_quad"][data.frame] if "plate_quad" in p else None
    if "cal_al" in p and p["cal_al"].ndim == 5:  # per time segment
        seg = data.segment if data.segment is not None else jnp.zeros_like(data.fov)
        ca = p["cal_al"][seg, data.fov, data.row, data.col]
        cc = p["cal_ac"][seg, data.fov, data.row, data.col]
    elif "cal_al" in p:
        ca = p["cal_al"][data.fov, data.row, data.col]
        cc = p["cal_ac"][data.fov, data.row, data.col]
    else:
        ca = cc = jnp.zeros_like(data.leg)
    if "cal_sm" in p:  # Sky Mapper rows: their strip's own AC calibration (model.sm_calibration)
        cc = jnp.where(data.sm[:, None], p["cal_sm"][data.fov, data.row], cc)
    return predict_local(X, Y, p["plate"][data.frame], quad, ca, cc, data.leg, data.eta_ref, data.spin, coords)


def residuals(p: dict, data: PlateData, coords: str = "gnomonic"):
    """Observed minus predicted (eta, zeta) [rad]; NaN where the direction was not measured."""
    pe, pz = predict(p, data, coords)
    return (jnp.where(data.observed[:, 0], data.eta - pe, jnp.nan),
            jnp.where(data.observed[:, 1], data.zeta - pz, jnp.nan))
