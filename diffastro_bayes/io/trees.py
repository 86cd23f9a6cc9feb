"""Reading and writing DataTree files: atomic writes, clear errors on bad files.

Every failure a user can cause (a missing, unreadable or malformed file; an output
that cannot be written) raises :class:`FileFormatError` (or its subclass
:class:`OutputError`) with a one-line message, which the CLI prints without a
traceback.  Outputs are written atomically: a temporary file in the target directory
that replaces the target with ``os.replace`` only once it is complete, so a failed
write leaves no partial file and an existing output untouched.  Inputs are only
ever opened for reading.

Known limit: a file whose bytes were damaged in place (random bit flips in the HDF5
metadata, as opposed to a truncated or foreign file) can make the HDF5 library itself
loop while reading an attribute; this cannot be interrupted from Python.  HDF5's
metadata checksums (``libver="latest"``) would turn that into an error, but
``DataTree.to_netcdf`` does not pass file-access options through to h5py.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import xarray as xr

from diffastro_bayes.errors import FileFormatError
from diffastro_bayes.io.atomic import check_output_path, one_line, write_bytes


def write_tree(tree: xr.DataTree, path: str | os.PathLike) -> Path:
    """Write ``tree`` to netCDF atomically: a temporary file in the target directory,
    then ``os.replace``.  An existing file is only ever replaced by a complete new one."""
    # serialised in memory, then written by plain os.write (see io.atomic): a full disk is
    # an OSError from Python, not a failure inside HDF5
    check_output_path(path)
    return write_bytes(path, tree.to_netcdf(None, engine="h5netcdf", invalid_netcdf=False))


def read_tree(path: str | os.PathLike) -> xr.DataTree:
    """Open a DataTree file fully into memory (the file is closed afterwards)."""
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: no such file")
    if path.is_dir():
        raise FileFormatError(f"{path} is a directory, not a netCDF file")
    try:
        import h5py

        with h5py.File(path, "r"):  # first with h5py: a failed h5netcdf open leaves a half-made object behind
            pass
        with xr.open_datatree(path, engine="h5netcdf") as t:
            return t.load()
    except Exception as err:  # noqa: BLE001 - a damaged file can fail in any layer (h5py, netCDF, xarray)
        raise FileFormatError(f"{path}: not a readable netCDF/DataTree file ({one_line(err)})") from None


# --- observation files ------------------------------------------------------------------

OBS_VARS = {"observed_data": {"eta": "rad", "zeta": "rad"}}
CONST_VARS = {
    "source_idx": "1", "frame_idx": "1", "fov_idx": "1", "ccd_row_idx": "1", "ccd_col_idx": "1",
    "t": "d", "mu": "pix", "sigma_eta": "rad", "sigma_zeta": "rad", "plx_factor_eta": "rad/rad",
    "plx_factor_zeta": "rad/rad", "source_id": "1", "gmag": "mag", "frame_t": "d", "frame_eta_ref": "rad",
    "field_rotation_rate": "rad/d",
}
"""Variables the plate model reads, with the ``units`` attribute each must carry."""

_DIMS = {"eta": ("obs",), "zeta": ("obs",), "source_id": ("source",), "gmag": ("source",),
         "frame_t": ("frame",), "frame_eta_ref": ("frame",), "field_rotation_rate": ()}
_INT_VARS = ("source_idx", "frame_idx", "fov_idx", "ccd_row_idx", "ccd_col_idx", "source_id")
# dimensions (and their coordinates) that the model and the fit file use; fixed sizes where known
_REQUIRED_DIMS = {"obs": None, "source": None, "frame": None, "fov": 2, "ccd_row": None, "ccd_col": None,
                  "degree": 3}


def validate_observations(tree: xr.DataTree, name: str = "input") -> None:
    """Check that an observation file has what the plate model reads, with clear errors.

    Groups ``observed_data`` and ``constant_data``; every variable of :data:`OBS_VARS`
    and :data:`CONST_VARS` with its units, dimensions and dtype; finite values; positive
    sigmas; integer labels inside their dimensions (and consistent with the frame
    layout where the file records it); unique ``source_id``; at least one observation
    in the reference frame.  Whether the data determine every parameter block (enough
    observations per star, stars per frame and per CCD) depends on the model and is
    checked by :func:`diffastro_bayes.fit.check_determined` before solving.
    """
    for group in ("observed_data", "constant_data"):
        if group not in tree.children:
            raise FileFormatError(f"{name}: missing group '{group}' (is this a diffastro simulation file?)")
    od, cd = tree["observed_data"], tree["constant_data"]
    for dim, size in _REQUIRED_DIMS.items():
        ds = od if dim == "obs" else cd
        if dim not in ds.sizes:
            where = "observed_data" if dim == "obs" else "constant_data"
            raise FileFormatError(f"{name}: {where} has no '{dim}' dimension")
        if size is not None and ds.sizes[dim] != size:
            raise FileFormatError(f"{name}: constant_data dimension '{dim}' has size {ds.sizes[dim]}, expected {size}")
        if dim != "obs" and dim not in cd.coords:
            raise FileFormatError(f"{name}: constant_data has no coordinate '{dim}'")
    for var, unit in OBS_VARS["observed_data"].items():
        _check_var(od, var, unit, name, "observed_data")
    for var, unit in CONST_VARS.items():
        _check_var(cd, var, unit, name, "constant_data")
    n_obs = od.sizes["obs"]
    if n_obs == 0:
        raise FileFormatError(f"{name}: the file holds no observations")
    if "obs" in cd.sizes and cd.sizes["obs"] != n_obs:
        raise FileFormatError(f"{name}: constant_data has {cd.sizes['obs']} observations, observed_data has {n_obs}")
    for var in ("sigma_eta", "sigma_zeta"):
        v = np.asarray(cd[var].values)
        if np.any(v <= 0):
            raise FileFormatError(f"{name}: constant_data/{var} has {int(np.sum(v <= 0))} non-positive sigmas")
    sizes = {"source_idx": cd.sizes["source"], "frame_idx": cd.sizes["frame"], "fov_idx": cd.sizes["fov"],
             "ccd_row_idx": cd.sizes["ccd_row"], "ccd_col_idx": cd.sizes["ccd_col"]}
    for var, n in sizes.items():
        v = np.asarray(cd[var].values)
        if v.size and (v.min() < 0 or v.max() >= n):
            bad = int(np.sum((v < 0) | (v >= n)))
            raise FileFormatError(f"{name}: constant_data/{var} holds {bad} labels outside 0..{n - 1}")
    frame = np.asarray(cd["frame_idx"].values)
    for obs_var, frame_var in (("fov_idx", "frame_fov"), ("ccd_col_idx", "frame_col")):
        if frame_var in cd.data_vars and cd[frame_var].dims == ("frame",):
            layout = np.asarray(cd[frame_var].values)
            bad = int(np.sum(np.asarray(cd[obs_var].values) != layout[frame]))
            if bad:
                raise FileFormatError(f"{name}: constant_data/{obs_var} disagrees with {frame_var}[frame_idx] "
                                      f"for {bad} observations")
    _check_plausible(od, cd, frame, name)
    sid = np.asarray(cd["source_id"].values)
    uniq, counts = np.unique(sid, return_counts=True)
    if np.any(counts > 1):
        raise FileFormatError(f"{name}: constant_data/source_id {int(uniq[counts > 1][0])} is duplicated "
                              f"({int(np.sum(counts > 1))} duplicated ids)")
    if int(np.sum(frame == 0)) == 0:
        raise FileFormatError(f"{name}: no observation in the reference frame (frame 0)")


MAX_FIELD_ANGLE = 0.035
"""rad (2 deg): the largest |eta - frame_eta_ref| and |zeta| an observation may have (the
astrometric field is 0.7 deg across); values beyond it are in other units or frames."""
MAX_SIGMA = 1e-4
"""rad (~20 arcsec): the largest plausible measurement sigma (Table 1 gives ~0.1..4 mas)."""
MAX_FRAME_OFFSET = 0.01
"""d (~14 min): the largest |t - frame_t| (observations lie within seconds of the frame epoch)."""


def _check_plausible(od, cd, frame, name):
    """Values that are finite and correctly labelled but cannot be field angles in rad, times
    in days or sigmas in rad (the usual sign of a unit mix-up such as mas labelled rad)."""
    d_eta = np.abs(np.asarray(od["eta"].values) - np.asarray(cd["frame_eta_ref"].values)[frame])
    checks = [
        ("observed_data/eta - frame_eta_ref", d_eta, MAX_FIELD_ANGLE, "rad"),
        ("observed_data/zeta", np.abs(np.asarray(od["zeta"].values)), MAX_FIELD_ANGLE, "rad"),
        ("constant_data/sigma_eta", np.asarray(cd["sigma_eta"].values), MAX_SIGMA, "rad"),
        ("constant_data/sigma_zeta", np.asarray(cd["sigma_zeta"].values), MAX_SIGMA, "rad"),
        ("constant_data/t - frame_t", np.abs(np.asarray(cd["t"].values) - np.asarray(cd["frame_t"].values)[frame]),
         MAX_FRAME_OFFSET, "d"),
    ]
    for what, v, limit, unit in checks:
        bad = v > limit
        if np.any(bad):
            raise FileFormatError(f"{name}: {what} reaches {v.max():.3g} {unit} for {int(bad.sum())} observations "
                                  f"(at most {limit:g} {unit} is plausible: wrong units?)")


def _check_var(ds, var, unit, name, group):
    if var not in ds.data_vars:
        raise FileFormatError(f"{name}: missing variable {group}/{var}")
    got = ds[var].attrs.get("units")
    if got != unit:
        raise FileFormatError(f"{name}: {group}/{var} has units {got!r}, expected {unit!r}")
    dims = _DIMS.get(var, ("obs",))
    if ds[var].dims != dims:
        raise FileFormatError(f"{name}: {group}/{var} has dimensions {ds[var].dims}, expected {dims}")
    v = np.asarray(ds[var].values)
    if var in _INT_VARS:
        if v.dtype.kind not in "iu":
            raise FileFormatError(f"{name}: {group}/{var} must hold integers, has dtype {v.dtype}")
        return
    if v.dtype.kind not in "fiu":
        raise FileFormatError(f"{name}: {group}/{var} must be numeric, has dtype {v.dtype}")
    if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
        raise FileFormatError(f"{name}: {group}/{var} has {int(np.sum(~np.isfinite(v)))} NaN or infinite values")


# --- names and operations shared by the simulator and the fits ---------------------------------------

PLATE_COEFFS = ["a", "b", "c", "d", "e", "f"]
"""Coordinate ``plate_coeff`` of the plate constants (Eq. 6), in simulation and fit files."""
QUAD_COEFFS = ["eta_xx", "eta_xy", "eta_yy", "zeta_xx", "zeta_xy", "zeta_yy"]
"""Coordinate ``quad_coeff`` of the quadratic plate terms (Eq. 5)."""


def with_observations(tree: xr.DataTree, eta, zeta) -> xr.DataTree:
    """An observation tree with ``tree``'s root attributes and ``constant_data`` and
    ``observed_data`` holding ``eta``, ``zeta`` [rad] on the same observations.

    Every other group is left out: a ``truth`` (and its ``effects``) or a fit's groups
    describe the original observations, not these."""
    od = tree["observed_data"].to_dataset().copy()
    od["eta"] = od["eta"].copy(data=np.asarray(eta, dtype=float))
    od["zeta"] = od["zeta"].copy(data=np.asarray(zeta, dtype=float))
    return xr.DataTree.from_dict({"/": xr.Dataset(attrs=dict(tree.attrs)), "observed_data": od,
                                  "constant_data": tree["constant_data"].to_dataset()})
