"""Reading and writing DataTree files: atomic writes, clear errors on bad files."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import xarray as xr


class FileFormatError(ValueError):
    """An input file that is not what the command needs (one-line message)."""


def write_tree(tree: xr.DataTree, path: str | os.PathLike) -> Path:
    """Write ``tree`` to netCDF atomically: a temporary file in the target directory,
    then ``os.replace``.  An existing file is only ever replaced by a complete new one."""
    path = Path(path)
    if path.is_dir():
        raise FileFormatError(f"{path} is a directory, not an output file")
    if not path.parent.exists():
        raise FileFormatError(f"output directory {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        tree.to_netcdf(tmp, engine="h5netcdf", invalid_netcdf=False)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_tree(path: str | os.PathLike) -> xr.DataTree:
    """Open a DataTree file fully into memory (the file is closed afterwards)."""
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: no such file")
    try:
        with xr.open_datatree(path, engine="h5netcdf") as t:
            return t.load()
    except (OSError, ValueError) as err:
        raise FileFormatError(f"{path}: not a readable netCDF/DataTree file ({err.__class__.__name__}: {err})") from None


OBS_VARS = {"observed_data": {"eta": "rad", "zeta": "rad"}}
CONST_VARS = {
    "source_idx": "1", "frame_idx": "1", "fov_idx": "1", "ccd_row_idx": "1", "ccd_col_idx": "1",
    "t": "d", "mu": "pix", "sigma_eta": "rad", "sigma_zeta": "rad", "plx_factor_eta": "rad/rad",
    "plx_factor_zeta": "rad/rad", "source_id": "1", "gmag": "mag", "frame_t": "d", "frame_eta_ref": "rad",
    "field_rotation_rate": "rad/d",
}


def validate_observations(tree: xr.DataTree, name: str = "input") -> None:
    """Check that an observation file has what the plate model reads, with clear errors."""
    for group in ("observed_data", "constant_data"):
        if group not in tree.children:
            raise FileFormatError(f"{name}: missing group '{group}' (is this a diffastro simulation file?)")
    od, cd = tree["observed_data"], tree["constant_data"]
    for var, unit in {**OBS_VARS["observed_data"]}.items():
        _check_var(od, var, unit, name, "observed_data")
    for var, unit in CONST_VARS.items():
        _check_var(cd, var, unit, name, "constant_data")
    n_obs = od["eta"].size
    for var in ("zeta",):
        if od[var].size != n_obs:
            raise FileFormatError(f"{name}: observed_data/{var} has {od[var].size} values, eta has {n_obs}")
    for var in ("sigma_eta", "sigma_zeta"):
        v = np.asarray(cd[var].values)
        if np.any(v <= 0):
            raise FileFormatError(f"{name}: constant_data/{var} has {int(np.sum(v <= 0))} non-positive sigmas")
    n_src, n_frame = cd.sizes.get("source", 0), cd.sizes.get("frame", 0)
    for var, n in (("source_idx", n_src), ("frame_idx", n_frame)):
        v = np.asarray(cd[var].values)
        if v.size != n_obs:
            raise FileFormatError(f"{name}: constant_data/{var} has {v.size} values for {n_obs} observations")
        if v.size and (v.min() < 0 or v.max() >= n):
            raise FileFormatError(f"{name}: constant_data/{var} holds labels outside 0..{n - 1}")
    if int(np.asarray(cd["frame_idx"].values == 0).sum()) == 0:
        raise FileFormatError(f"{name}: no observation in the reference frame (frame 0)")


def _check_var(ds, var, unit, name, group):
    if var not in ds.data_vars:
        raise FileFormatError(f"{name}: missing variable {group}/{var}")
    got = ds[var].attrs.get("units")
    if got != unit:
        raise FileFormatError(f"{name}: {group}/{var} has units {got!r}, expected {unit!r}")
    v = np.asarray(ds[var].values)
    if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
        raise FileFormatError(f"{name}: {group}/{var} has {int(np.sum(~np.isfinite(v)))} NaN or infinite values")
