"""Fit results in the units astronomers read: a per-block summary and a catalogue export.

Fit files store internal units (absolute field angles in rad, rad/d) for the samplers;
a position of -0.00105516 rad with an sd of 1.16e-10 rad tells a reader nothing.  Here:

* :func:`summary` -- per parameter block, the posterior means and sds in µas, mas/yr,
  mas (plate scale and rotation terms in ppm): star positions as offsets from their
  **reference positions**, each star's tangent-plane coordinates observed in the
  reference frame (frame 0; the data-only start of the MAP, ``fit.initial_guess``), so
  the numbers are the fit's corrections, not the absolute field angle;
  :func:`source_summary` gives the same per star (by ``source_id``).
* :func:`export_table` -- an astropy Table of RA, Dec, pmra, pmdec (and parallax) with
  their uncertainties at the catalogue epoch, transformed with astropy coordinates;
  :func:`write_table` writes it as ECSV or FITS through :mod:`diffastro_bayes.io.atomic`.

The plate model is differential: its positions are defined only up to an affine map of
the reference frame (the gauge; docs/gauge.md), so the export *registers* the fitted
positions to the catalogue positions of ``constant_data`` (``ra``, ``dec``) by a
weighted least-squares projective map of the tangent plane (8 parameters: the frame's
rotation on the sky and an affine plate, :func:`fit_homography`) and reports each star's position as
the catalogue's plus its own fitted offset.  Proper motions are relative ones: the
gauge fixes their mean and linear field over the window to zero.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import xarray as xr

from diffastro_bayes.errors import FileFormatError
from diffastro_bayes.physics import constants as C

MASYR = C.MASYR2RADDAY
"""rad/d per mas/yr."""

BLOCKS = {
    # block: (variable, unit shown, factor from internal units, subtract the reference position)
    "eta0": ("eta0", "µas", C.RAD2UAS, True),
    "zeta0": ("zeta0", "µas", C.RAD2UAS, True),
    "pm_eta": ("pm_eta", "mas/yr", 1.0 / MASYR, False),
    "pm_zeta": ("pm_zeta", "mas/yr", 1.0 / MASYR, False),
    "parallax": ("parallax", "mas", 1.0 / C.MAS2RAD, False),
    "plate a, e - 1 (scale)": ("plate", "ppm", 1e6, False),
    "plate b, d (rotation, shear)": ("plate", "ppm", 1e6, False),
    "plate c, f (offset)": ("plate", "µas", C.RAD2UAS, False),
    "plate_quad": ("plate_quad", "1/rad", 1.0, False),
    "cal_al": ("cal_al", "µas", C.RAD2UAS, False),
    "cal_ac": ("cal_ac", "µas", C.RAD2UAS, False),
    "cal_sm": ("cal_sm", "µas", C.RAD2UAS, False),
}
"""Summary blocks: variable, display unit, factor from the file's units, and whether the
star's reference position is subtracted first."""
_PLATE_SEL = {"plate a, e - 1 (scale)": ["a", "e"], "plate b, d (rotation, shear)": ["b", "d"],
              "plate c, f (offset)": ["c", "f"]}


def human(v: float, digits: int = 4) -> str:
    """A number as people write it: ``digits`` significant digits, no binary noise
    (``0.010000000000000002`` -> ``0.01``), an exponent only outside 1e-3..1e6."""
    if v is None or not np.isfinite(v):
        return "nan" if v is None or np.isnan(v) else ("inf" if v > 0 else "-inf")
    if v == 0:
        return "0"
    a = abs(v)
    if 1e-3 <= a < 1e6:
        decimals = max(0, digits - 1 - math.floor(math.log10(a)))
        text = f"{v:.{decimals}f}"
        return text.rstrip("0").rstrip(".") if "." in text else text
    return f"{v:.{digits - 1}e}".replace("e-0", "e-").replace("e+0", "e+")


def _posterior(tree: xr.DataTree) -> xr.Dataset:
    for group in ("posterior", "point_estimate"):
        if group in tree.children:
            return tree[group].to_dataset()
    raise FileFormatError("the file has no posterior group (is it a fit file from 'diffastro solve'?)")


def reference_positions(tree: xr.DataTree) -> tuple[np.ndarray, np.ndarray]:
    """Each star's reference position [rad], as ``fit.initial_guess`` starts the MAP
    (:func:`diffastro_bayes.infer.fit.reference_positions`): its measured position in frame
    0, or the mean of its measured observations where it has none there, per direction (a
    1-D window has no AC and a Sky Mapper row no AL), in the fit's plate coordinates."""
    from diffastro_bayes.infer import fit
    from diffastro_bayes.plate import data_from

    d = data_from(tree)  # the model's view of the file: masks, the SM rows' known AC drift removed
    coords = fit.recorded_card(tree)["model"]["plate_coordinates"] if tree.attrs.get("card") else "gnomonic"
    _, _, X, Y = fit.reference_positions(d.source, d.frame, d.eta, d.zeta, d.eta_ref, d.observed,
                                         tree["constant_data"].sizes["source"], coords)
    return X, Y


def _block_values(post: xr.Dataset, block: str, ref) -> xr.DataArray | None:
    var, _, factor, relative = BLOCKS[block]
    if var not in post:
        return None
    da = post[var]
    if block in _PLATE_SEL:
        da = da.sel(plate_coeff=_PLATE_SEL[block])
        if block.startswith("plate a, e"):
            da = da - 1.0
        if "frame" in da.dims:
            da = da.isel(frame=slice(1, None))  # frame 0 is the reference (identity), not a parameter
    elif var in ("plate_quad",) and "frame" in da.dims:
        da = da.isel(frame=slice(1, None))
    if relative:
        da = da - xr.DataArray(ref[0 if var == "eta0" else 1], dims="source", coords={"source": da["source"]})
    return da * factor


def _mean_sd(da: xr.DataArray) -> tuple[np.ndarray, np.ndarray]:
    if "chain" in da.dims and "draw" in da.dims:
        s = da.stack(sample=("chain", "draw"))
        return np.asarray(s.mean("sample").values).ravel(), np.asarray(s.std("sample", ddof=1).values).ravel()
    return np.asarray(da.values).ravel(), np.full(da.size, np.nan)


def summary(tree: xr.DataTree) -> pd.DataFrame:
    """Per parameter block of a fit: ``n`` parameters, the mean and rms of their posterior
    means, and the median / min / max of their posterior sds, in the block's display
    unit (``unit``; see :data:`BLOCKS`).  Star positions are offsets from their reference
    positions (:func:`reference_positions`)."""
    post = _posterior(tree)
    ref = reference_positions(tree)
    rows = []
    for block, (_, unit, _, _) in BLOCKS.items():
        da = _block_values(post, block, ref)
        if da is None or da.size == 0:
            continue
        mean, sd = _mean_sd(da)
        rows.append({"block": block, "unit": unit, "n": mean.size, "mean": float(np.mean(mean)),
                     "rms": float(np.sqrt(np.mean(mean**2))), "sd_median": float(np.median(sd)),
                     "sd_min": float(np.min(sd)), "sd_max": float(np.max(sd))})
    return pd.DataFrame(rows)


def source_summary(tree: xr.DataTree) -> pd.DataFrame:
    """Per star (``source_id``, G): posterior mean and sd of each star block, positions as
    offsets from the reference position [µas], proper motions [mas/yr], parallax [mas]."""
    post = _posterior(tree)
    cd = tree["constant_data"]
    ref = reference_positions(tree)
    out = {"source_id": np.asarray(cd["source_id"].values), "gmag": np.asarray(cd["gmag"].values)}
    for block in ("eta0", "zeta0", "pm_eta", "pm_zeta", "parallax"):
        da = _block_values(post, block, ref)
        if da is None:
            continue
        unit = BLOCKS[block][1].replace("/", "_per_").replace("µ", "u")
        mean, sd = _mean_sd(da)
        out[f"{block}_{unit}"], out[f"{block}_sd_{unit}"] = mean, sd
    return pd.DataFrame(out)


def format_summary(df: pd.DataFrame) -> str:
    """A summary table as aligned text, numbers by :func:`human`."""
    return df.to_string(index=False, formatters={c: human for c in df.columns if df[c].dtype.kind == "f"})


# --- export to an astropy table ----------------------------------------------------------------


def fit_homography(xi, eta, x, y, wx, wy) -> np.ndarray:
    """The plane projective map (3 x 3, ``H[2, 2] = 1``) taking (xi, eta) to (x, y), by
    weighted linear least squares (the direct linear transform, in coordinates scaled to
    ~1).  A gnomonic projection about one tangent point maps onto one about another by a
    homography (a rotation of the sphere), and an affine plate composes with it: the
    exact form of a change of reference frame, where an affine map alone leaves a
    quadratic misfit of ~ (tangent-point shift) x (field)^2 (mas for 1e-3 rad)."""
    s = float(np.sqrt(np.mean(xi**2 + eta**2))) or 1.0
    a, b, X, Y = xi / s, eta / s, x / s, y / s
    one, zero = np.ones_like(a), np.zeros_like(a)
    rows_x = np.stack([a, b, one, zero, zero, zero, -a * X, -b * X], 1) * np.sqrt(wx)[:, None]
    rows_y = np.stack([zero, zero, zero, a, b, one, -a * Y, -b * Y], 1) * np.sqrt(wy)[:, None]
    h = np.linalg.lstsq(np.concatenate([rows_x, rows_y]), np.concatenate([X * np.sqrt(wx), Y * np.sqrt(wy)]),
                        rcond=None)[0]
    Hn = np.append(h, 1.0).reshape(3, 3)
    S = np.diag([s, s, 1.0])
    return S @ Hn @ np.linalg.inv(S)


def apply_homography(H, x, y):
    """(x, y) -> H (x, y, 1), normalised."""
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    return (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w, (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w


def homography_jacobian(H, x, y):
    """d(out)/d(x, y) of :func:`apply_homography` at (x, y): four arrays (dxdx, dxdy, dydx, dydy)."""
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    u_ = (H[0, 0] * x + H[0, 1] * y + H[0, 2])
    v_ = (H[1, 0] * x + H[1, 1] * y + H[1, 2])
    return ((H[0, 0] * w - u_ * H[2, 0]) / w**2, (H[0, 1] * w - u_ * H[2, 1]) / w**2,
            (H[1, 0] * w - v_ * H[2, 0]) / w**2, (H[1, 1] * w - v_ * H[2, 1]) / w**2)


def catalogue_epoch(tree: xr.DataTree) -> float:
    """Epoch of the catalogue positions ``constant_data/ra, dec``, in days since the scan
    start: the ``ref_epoch_t`` attribute of ``constant_data`` where a file records it,
    else 0 (the simulator places the catalogue at the scan start)."""
    return float(tree["constant_data"].attrs.get("ref_epoch_t", 0.0))


def export_table(tree: xr.DataTree):
    """The fitted positions and proper motions as an astropy ``QTable``, one row per star.

    Columns (Gaia archive names and units): ``source_id``, ``ra``, ``dec`` [deg],
    ``ra_error`` (sigma of RA*cos Dec), ``dec_error`` [mas], ``pmra`` (mu_alpha* = dRA/dt
    cos Dec), ``pmdec``, ``pmra_error``, ``pmdec_error`` [mas/yr], ``parallax``,
    ``parallax_error`` [mas] where the model has it, ``phot_g_mean_mag``, ``ref_epoch``
    [Julian year, TCB].  Means and sds over the posterior draws: every draw is
    transformed (astropy ``SkyOffsetFrame`` -> ICRS, with its differentials for the
    proper motion).  Positions at the catalogue epoch (:func:`catalogue_epoch`), each
    draw moved there by its own proper motion from the reference frame's epoch.

    The fit's frame is registered to the catalogue positions by a weighted projective
    map (:func:`fit_homography`, see the module docstring); ``meta["REGRMS"]`` is the rms [mas] of the
    registration residuals (the stars' fitted offsets from the catalogue)."""
    import astropy.units as u
    from astropy.coordinates import ICRS, SkyCoord, SkyOffsetFrame
    from astropy.table import QTable
    from astropy.time import Time

    post, cd = _posterior(tree), tree["constant_data"]
    for var in ("eta0", "zeta0"):
        if var not in post:
            raise FileFormatError(f"the fit has no posterior {var}")
    for var in ("ra", "dec", "source_id", "frame_t"):
        if var not in cd:
            raise FileFormatError(f"the file has no constant_data/{var} (catalogue positions)")
    draws = post.stack(sample=("chain", "draw")).transpose("sample", ...) if "chain" in post.dims else \
        post.expand_dims(sample=[0]).transpose("sample", ...)
    g = lambda v: np.asarray(draws[v].values) if v in draws else None
    e0, z0, pe, pz, plx = g("eta0"), g("zeta0"), g("pm_eta"), g("pm_zeta"), g("parallax")
    if pe is None:
        pe, pz = np.zeros_like(e0), np.zeros_like(z0)
    # each draw at the catalogue epoch (frame 0 is the epoch of eta0, zeta0)
    dt = catalogue_epoch(tree) - float(cd["frame_t"].values[0])
    xc, yc = e0 + pe * dt, z0 + pz * dt
    # catalogue positions in gnomonic coordinates about the field's mean direction
    cat = SkyCoord(ra=np.asarray(cd["ra"].values) * u.rad, dec=np.asarray(cd["dec"].values) * u.rad, frame="icrs")
    mean_vec = np.mean(cat.cartesian.xyz.value, axis=1)
    centre = SkyCoord(x=mean_vec[0], y=mean_vec[1], z=mean_vec[2], representation_type="cartesian",
                      frame="icrs")
    centre = SkyCoord(ra=centre.spherical.lon, dec=centre.spherical.lat, frame="icrs")
    off = SkyOffsetFrame(origin=centre)
    cat_off = cat.transform_to(off)
    lon, lat = cat_off.lon.wrap_at(180 * u.deg).rad, cat_off.lat.rad
    xi, et = np.tan(lon), np.tan(lat) / np.cos(lon)
    # registration: fitted = A (xi, eta) + b, weighted by the posterior sd of each star
    xm, ym = xc.mean(0), yc.mean(0)
    wx = 1.0 / np.maximum(xc.var(0), (1e-3 * C.UAS2RAD) ** 2) if xc.shape[0] > 1 else np.ones_like(xm)
    wy = 1.0 / np.maximum(yc.var(0), (1e-3 * C.UAS2RAD) ** 2) if yc.shape[0] > 1 else np.ones_like(ym)
    H = fit_homography(xi, et, xm, ym, wx, wy)
    rx, ry = apply_homography(H, xi, et)
    res = np.stack([xm - rx, ym - ry], -1)
    K = np.linalg.inv(H)
    X, Y = apply_homography(K, xc, yc)  # every draw back to the catalogue's tangent plane
    jxx, jxy, jyx, jyy = homography_jacobian(K, xc, yc)
    dX, dY = jxx * pe + jxy * pz, jyx * pe + jyy * pz  # rad/d in the catalogue's tangent plane
    s = np.sqrt(1.0 + X * X)
    lon_d, lat_d = np.arctan(X), np.arctan(Y / s)
    dlon = dX / (1.0 + X * X)
    f = Y / s
    dlat = (dY / s - Y * X * dX / s**3) / (1.0 + f * f)
    per_day = u.rad / u.day
    sky = SkyCoord(lon=lon_d * u.rad, lat=lat_d * u.rad, pm_lon_coslat=(dlon * np.cos(lat_d)) * per_day,
                   pm_lat=dlat * per_day, frame=off).transform_to(ICRS())
    ra, dec = sky.ra.rad, sky.dec.rad
    pmra = sky.pm_ra_cosdec.to_value(u.mas / u.yr)
    pmdec = sky.pm_dec.to_value(u.mas / u.yr)
    ra_cat = np.asarray(cd["ra"].values)
    dra = np.angle(np.exp(1j * (ra - ra_cat)))  # wrapped to (-pi, pi]
    ra_mean = np.mod(ra_cat + dra.mean(0), 2 * np.pi)
    dec_mean = dec.mean(0)
    ddof = 1 if ra.shape[0] > 1 else 0
    sd = lambda a: a.std(0, ddof=ddof) if a.shape[0] > 1 else np.full(a.shape[1], np.nan)
    t = QTable()
    t["source_id"] = np.asarray(cd["source_id"].values).astype(np.int64)
    t["ra"] = np.degrees(ra_mean) * u.deg
    t["ra_error"] = sd(dra * np.cos(dec_mean)) / C.MAS2RAD * u.mas
    t["dec"] = np.degrees(dec_mean) * u.deg
    t["dec_error"] = sd(dec) / C.MAS2RAD * u.mas
    t["pmra"] = pmra.mean(0) * u.mas / u.yr
    t["pmra_error"] = sd(pmra) * u.mas / u.yr
    t["pmdec"] = pmdec.mean(0) * u.mas / u.yr
    t["pmdec_error"] = sd(pmdec) * u.mas / u.yr
    if plx is not None:
        t["parallax"] = plx.mean(0) / C.MAS2RAD * u.mas
        t["parallax_error"] = sd(plx) / C.MAS2RAD * u.mas
    if "gmag" in cd:
        t["phot_g_mean_mag"] = np.asarray(cd["gmag"].values) * u.mag
    start = tree.attrs.get("start_jd_tcb")
    if start is not None:
        epoch = Time(float(start) + catalogue_epoch(tree), format="jd", scale="tcb")
        t["ref_epoch"] = np.full(len(t), epoch.jyear) * u.yr
        t.meta["EPOCH_JD"] = float(epoch.jd)  # TCB; FITS-safe keys (8 characters) and values
    t.meta.update({
        "ORIGIN": "diffastro_bayes fit: posterior mean, sd at the catalogue epoch",
        "REGISTR": "projective map of frame 0 onto the catalogue (8 parameters)",
        "PMREL": "proper motions relative: mean and linear field are gauge",
        "REGRMS": float(np.sqrt(np.mean(res**2)) / C.MAS2RAD),  # mas: rms of the stars' offsets
        "NDRAWS": int(ra.shape[0]),
    })
    return t


TABLE_FORMATS = {".ecsv": "ascii.ecsv", ".fits": "fits", ".fit": "fits", ".fts": "fits"}
"""Export file suffix -> astropy ``Table.write`` format."""


def table_format(path) -> str:
    """The astropy format for an export path (by suffix), or a clear error."""
    from pathlib import Path

    from diffastro_bayes.errors import UsageError

    suffix = Path(path).suffix.lower()
    if suffix not in TABLE_FORMATS:
        raise UsageError(f"{path}: an export table must end in .ecsv or .fits (got {suffix or 'no suffix'!r})")
    return TABLE_FORMATS[suffix]


def write_table(path, table) -> None:
    """Write an astropy table as ECSV or FITS (by the path's suffix) atomically."""
    import io as _io

    from diffastro_bayes.io import atomic

    fmt = table_format(path)

    def render():
        if fmt == "fits":
            buf = _io.BytesIO()
            table.write(buf, format="fits")
            return buf.getvalue()
        buf = _io.StringIO()
        table.write(buf, format=fmt)
        return buf.getvalue().encode("utf-8")

    atomic.write_bytes(path, render)
