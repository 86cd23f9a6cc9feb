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

import contextlib
import os
import sys
from pathlib import Path

import numpy as np
import xarray as xr

from diffastro_bayes.errors import FileFormatError, FileKindError
from diffastro_bayes.io.atomic import check_output_path, one_line, write_bytes
from diffastro_bayes.physics.constants import (
    AS2RAD,
    CCD_AC_PIXELS,
    CCD_ROW_GAP_AS,
    N_CCD_ROWS,
    PIXEL_AC_RAD,
    UAS2RAD,
)
from diffastro_bayes.physics.instrument import SM_STRIP_OF_FOV, STRIPS

ZLIB = {"zlib": True, "complevel": 1, "shuffle": True}
"""netCDF compression of every numeric array of at least :data:`ZLIB_MIN_BYTES`: zlib
level 1 after HDF5's byte shuffle, lossless (float64 values come back bit for bit).
Measured on a default-card simulation (20672 observations) and its MAP fit (README,
"Repeat commands and file sizes"): the simulation 5.25 -> 2.15 MB (integer labels and
sigmas ~100x, angles and effects 10-70 %), written faster (0.75 -> 0.28 s); the fit
180 -> 143 MB (the pointwise log likelihood, ~90 % of it, by 21 %), written in 3.0
instead of 0.6 s; levels 4 and 6 save under 1 % more and take longer."""
ZLIB_MIN_BYTES = 4096
"""Smaller arrays are stored as they are (a compressed chunk's overhead is not worth it)."""
UNCOMPRESSED_GROUPS = ("/log_likelihood",)
"""Groups stored as they are: the pointwise log likelihood (2 float64 per observation
and draw, most of a fit file) shrinks by only ~21 % for a five times longer write."""


def compression(tree: xr.DataTree) -> dict:
    """The ``encoding`` for :meth:`DataTree.to_netcdf`: :data:`ZLIB` for each numeric
    (integer or float) array of at least :data:`ZLIB_MIN_BYTES`, per group path, except in
    :data:`UNCOMPRESSED_GROUPS`."""
    enc = {}
    for node in tree.subtree:
        if node.path in UNCOMPRESSED_GROUPS:
            continue
        group = {name: dict(ZLIB) for name, v in node.to_dataset(inherit=node is tree).variables.items()
                 if v.ndim and v.dtype.kind in "fiu" and v.nbytes >= ZLIB_MIN_BYTES}
        if group:
            enc[node.path] = group
    return enc


def write_tree(tree: xr.DataTree, path: str | os.PathLike) -> Path:
    """Write ``tree`` to netCDF atomically: a temporary file in the target directory,
    then ``os.replace``.  An existing file is only ever replaced by a complete new one.
    Numeric arrays are zlib-compressed, losslessly (:data:`ZLIB`)."""
    # serialised in memory, then written by plain os.write (see io.atomic): a full disk is
    # an OSError from Python, not a failure inside HDF5; SIGINT/SIGTERM during the
    # serialisation are deferred until h5py returns (io.atomic.serialise)
    check_output_path(path)
    with _no_dask_lookup():
        return write_bytes(path, lambda: tree.to_netcdf(None, engine="h5netcdf", invalid_netcdf=False,
                                                        encoding=compression(tree)))


@contextlib.contextmanager
def _no_dask_lookup():
    """While dask is not imported, tell xarray's writer that no dask scheduler is active
    without asking dask: ``to_netcdf`` imports dask and dask.distributed to find the
    scheduler (~1 s of a command that never uses them; the sweep's Dask option imports
    dask itself, and then xarray asks it as usual).  No array can be a dask array then."""
    if "dask" in sys.modules:
        yield
        return
    from xarray.backends import locks, writers

    saved = [(m, m.get_dask_scheduler) for m in (locks, writers) if hasattr(m, "get_dask_scheduler")]
    for m, _ in saved:
        m.get_dask_scheduler = _no_scheduler
    try:
        yield
    finally:
        for m, f in saved:
            m.get_dask_scheduler = f


def _no_scheduler(get=None, collection=None):
    return None


def read_tree(path: str | os.PathLike, kinds=None, command: str | None = None) -> xr.DataTree:
    """Open a DataTree file fully into memory (the file is closed afterwards).

    With ``kinds`` (names of :data:`KINDS`), a file of another kind is refused with
    :class:`~diffastro_bayes.errors.FileKindError` (see :func:`require_kind`);
    ``command`` names the command in that message."""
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
            tree = t.load()
    except Exception as err:  # noqa: BLE001 - a damaged file can fail in any layer (h5py, netCDF, xarray)
        raise FileFormatError(f"{path}: not a readable netCDF/DataTree file ({one_line(err)})") from None
    if kinds is not None:
        require_kind(tree, kinds, path, command)
    return with_source_ids(tree)


# --- file kinds ---------------------------------------------------------------------------

KIND_ATTR = "diffastro_kind"
"""Root attribute that records what a file is (a key of :data:`KINDS`)."""
KINDS = {
    "simulation": ("a simulation file", "a simulation (from 'diffastro simulate')"),
    "map_fit": ("a MAP fit file", "a MAP fit (from 'diffastro solve')"),
    "nuts_fit": ("a NUTS fit file", "a NUTS fit (from 'diffastro solve --method nuts')"),
    "sweep": ("a sweep file", "a sweep file (from 'diffastro sweep')"),
    "sbc": ("an SBC file", "an SBC file (from 'diffastro sbc')"),
}
"""Kind -> (what a file of that kind is called, what a command that needs it asks for)."""
FIT_KINDS = ("map_fit", "nuts_fit")


def file_kind(tree: xr.DataTree) -> str | None:
    """The kind of a diffastro file: its ``diffastro_kind`` root attribute, or for files
    written before that attribute existed, inferred from the groups (``posterior`` and
    ``sample_stats``: NUTS fit; ``posterior``: MAP fit; ``members``: sweep; ``prior_sbc``:
    SBC; ``observed_data`` with ``truth`` or ``constant_data``: simulation).  ``None``
    when neither tells (the readers then report what is missing)."""
    kind = tree.attrs.get(KIND_ATTR)
    if kind is not None:
        return str(kind)
    groups = set(tree.children)
    if "posterior" in groups:
        return "nuts_fit" if "sample_stats" in groups else "map_fit"
    if "members" in groups:
        return "sweep"
    if "prior_sbc" in groups:
        return "sbc"
    if "observed_data" in groups and groups & {"truth", "constant_data"}:
        return "simulation"
    return None


def require_kind(tree: xr.DataTree, kinds, path, command: str | None = None) -> str | None:
    """Refuse a file of another kind than ``kinds`` with a one-line
    :class:`~diffastro_bayes.errors.FileKindError` ("fit.nc is a MAP fit file; 'diffastro
    solve' needs a simulation (from 'diffastro simulate')").  A file whose kind cannot be
    told passes (the command's own checks name what it lacks).  Returns the kind."""
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    kind = file_kind(tree)
    if kind is None or kind in kinds:
        return kind
    what = KINDS[kind][0] if kind in KINDS else f"a file of unknown kind {kind!r} ({KIND_ATTR} attribute)"
    if set(kinds) == set(FIT_KINDS):
        need = "a fit file (from 'diffastro solve' or 'diffastro run')"
    else:
        need = " or ".join(KINDS[k][1] for k in kinds)
    who = f"'diffastro {command}'" if command else "this"
    raise FileKindError(f"{path} is {what}; {who} needs {need}")


# --- observation files ------------------------------------------------------------------

OBS_VARS = {"observed_data": {"eta": "rad", "zeta": "rad"}}
CONST_VARS = {
    "source_idx": "1", "frame_idx": "1", "fov_idx": "1", "ccd_row_idx": "1", "ccd_col_idx": "1",
    "t": "d", "mu": "pix", "sigma_eta": "rad", "sigma_zeta": "rad", "plx_factor_eta": "rad/rad",
    "plx_factor_zeta": "rad/rad", "source_id": "1", "gmag": "mag", "frame_t": "d", "frame_eta_ref": "rad",
    "field_rotation_rate": "rad/d",
}
"""Variables the plate model reads, with the ``units`` attribute each must carry."""

MASK_VARS = {"eta": "al_observed", "zeta": "ac_observed"}
"""Optional boolean ``constant_data`` variables on ``obs`` (units ``"1"``) that say which
observations measured AL (``eta``) and AC (``zeta``); a file without one measured that
direction everywhere.  Where a mask is false the measurement does not exist: the angle
and its sigma are NaN (never a placeholder value or a huge sigma) and no consumer
(likelihood, residuals, stability table, forecast) counts it.  A 1-D (AL-only) AF window
has ``ac_observed = false``; a star missing from a frame (a row gap) has no ``obs`` row at
all."""
MASK_SIGMA = {"sigma_eta": "al_observed", "sigma_zeta": "ac_observed"}
STRIP_VAR = "strip"
"""Optional string ``constant_data`` variable on ``obs`` (units ``"1"``): the CCD strip of each
observation, one of :data:`physics.instrument.STRIPS` ("AF1".."AF9", "SM1", "SM2"); a file
without it holds AF observations only.  A Sky Mapper row (SM1 sees the preceding FoV, SM2 the
following) measures AC only (``al_observed`` false: no SM AL is modelled) and belongs to its
transit's AF1 frame (``ccd_col_idx`` 0), beside that frame's AF1 row of the same star; the
optional ``zeta_drift`` (rad, on ``obs``) is its known AC aberration drift to the AF1 epoch
(Gaia's acceleration), 0 on AF rows, which the plate model subtracts from ``zeta``."""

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

    Well-formed but implausible files are refused too (a refusal, not a warning, where
    the fit would silently be wrong; every check passes for any file ``diffastro
    simulate`` writes, outliers included):

    * a sigma below :data:`MIN_SIGMA` (1e-3 uas: a thousand times below any astrometric
      measurement; subnormal values such as 1e-310 overflow the weights 1/sigma^2) or
      above :data:`MAX_SIGMA`;
    * a (source, frame) pair observed more than once: a star crosses a CCD column once
      per frame, and a repeated row would count the same measurement twice (every
      Laplace sd shrinks by 1/sqrt(2)), so it is an error in the file, not more data;
    * AC field angles outside their CCD row (``ccd_row_idx``, rows of
      :data:`ROW_PITCH_RAD` centred at ``(r - 4)``
      row pitches) for more than half the observations, the sign of ``eta`` and ``zeta``
      swapped (a card's outliers are fewer than half by construction, so only a
      majority is refused); field angles beyond :data:`MAX_FIELD_ANGLE` or times beyond
      :data:`MAX_FRAME_OFFSET` of their frame (other units).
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
    n_obs = od.sizes["obs"]
    if n_obs == 0:
        raise FileFormatError(f"{name}: the file holds no observations")
    if "obs" in cd.sizes and cd.sizes["obs"] != n_obs:
        raise FileFormatError(f"{name}: constant_data has {cd.sizes['obs']} observations, observed_data has {n_obs}")
    masks = _check_masks(cd, n_obs, name)
    for var, unit in OBS_VARS["observed_data"].items():
        _check_var(od, var, unit, name, "observed_data", masks.get(MASK_VARS[var]))
    for var, unit in CONST_VARS.items():
        _check_var(cd, var, unit, name, "constant_data", masks.get(MASK_SIGMA.get(var)))
    for var in ("sigma_eta", "sigma_zeta"):
        v = np.asarray(cd[var].values)
        v = v[masks[MASK_SIGMA[var]]] if MASK_SIGMA[var] in masks else v
        if np.any(v <= 0):
            raise FileFormatError(f"{name}: constant_data/{var} has {int(np.sum(v <= 0))} non-positive sigmas")
        if np.any(v < MIN_SIGMA):
            raise FileFormatError(f"{name}: constant_data/{var} is below {MIN_SIGMA / UAS2RAD:g} µas for "
                                  f"{int(np.sum(v < MIN_SIGMA))} observations (smallest {v.min():.3g} rad): "
                                  "not a measurement sigma")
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
    sm = _check_strip(cd, masks, name)
    _check_plausible(od, cd, frame, name)
    sid = np.asarray(cd["source_id"].values)
    uniq, counts = np.unique(sid, return_counts=True)
    if np.any(counts > 1):
        raise FileFormatError(f"{name}: constant_data/source_id {int(uniq[counts > 1][0])} is duplicated "
                              f"({int(np.sum(counts > 1))} duplicated ids)")
    _check_pairs(cd, frame, sid, name, sm)
    if int(np.sum(frame == 0)) == 0:
        raise FileFormatError(f"{name}: no observation in the reference frame (frame 0)")


MAX_FIELD_ANGLE = 0.035
"""rad (2 deg): the largest |eta - frame_eta_ref| and |zeta| an observation may have (the
astrometric field is 0.7 deg across); values beyond it are in other units or frames."""
MAX_SIGMA = 1e-4
"""rad (~20 arcsec): the largest plausible measurement sigma (Table 1 gives ~0.1..4 mas)."""
MIN_SIGMA = 1e-3 * UAS2RAD
"""rad (1e-3 uas): the smallest plausible measurement sigma, a thousand times below the
best astrometric measurement (Table 1: 71 uas at G = 10; Gaia's best ~10 uas)."""
ROW_PITCH_RAD = CCD_AC_PIXELS * PIXEL_AC_RAD + CCD_ROW_GAP_AS * AS2RAD
"""rad (356.6 arcsec): AC pitch of the CCD rows (as ``physics.instrument.ROW_PITCH_RAD``)."""
ROW_MARGIN = 0.1
"""Row pitches (~36 arcsec) by which an AC field angle may lie outside its CCD row's
band (calibration, noise and the 9 arcsec gap are far smaller)."""
MAX_FRAME_OFFSET = 0.01
"""d (~14 min): the largest |t - frame_t| (observations lie within seconds of the frame epoch)."""


def observed_mask(cd) -> np.ndarray:
    """(obs, 2) bool: which observations of ``constant_data`` measured AL (column 0) and AC
    (column 1), from the optional :data:`MASK_VARS` (absent: measured everywhere)."""
    n = cd.sizes["obs"]
    cols = [np.asarray(cd[m].values, dtype=bool) if m in cd.data_vars else np.ones(n, bool)
            for m in MASK_VARS.values()]
    return np.stack(cols, axis=1)


def _check_masks(cd, n_obs, name) -> dict:
    """The observation masks the file has (name -> (obs,) bool), checked."""
    out = {}
    for m in MASK_VARS.values():
        if m not in cd.data_vars:
            continue
        v = cd[m]
        if v.attrs.get("units") != "1":
            raise FileFormatError(f"{name}: constant_data/{m} has units {v.attrs.get('units')!r}, expected '1'")
        if v.dims != ("obs",):
            raise FileFormatError(f"{name}: constant_data/{m} has dimensions {v.dims}, expected ('obs',)")
        a = np.asarray(v.values)
        if a.dtype.kind != "b" and not (a.dtype.kind in "iu" and np.all((a == 0) | (a == 1))):
            raise FileFormatError(f"{name}: constant_data/{m} must hold booleans, has dtype {a.dtype}")
        out[m] = a.astype(bool)
    if len(out) == 2 and not np.all(out["al_observed"] | out["ac_observed"]):
        bad = int(np.sum(~(out["al_observed"] | out["ac_observed"])))
        raise FileFormatError(f"{name}: {bad} observations measure neither AL nor AC (al_observed and ac_observed "
                              "both false): leave such rows out")
    return out


def _check_plausible(od, cd, frame, name):
    """Values that are finite and correctly labelled but cannot be field angles in rad, times
    in days or sigmas in rad (the usual sign of a unit mix-up such as mas labelled rad).
    Measurements that do not exist (NaN under a false mask) are not checked."""
    mask = observed_mask(cd)
    d_eta = np.abs(np.asarray(od["eta"].values) - np.asarray(cd["frame_eta_ref"].values)[frame])
    checks = [
        ("observed_data/eta - frame_eta_ref", d_eta[mask[:, 0]], MAX_FIELD_ANGLE, "rad"),
        ("observed_data/zeta", np.abs(np.asarray(od["zeta"].values))[mask[:, 1]], MAX_FIELD_ANGLE, "rad"),
        ("constant_data/sigma_eta", np.asarray(cd["sigma_eta"].values)[mask[:, 0]], MAX_SIGMA, "rad"),
        ("constant_data/sigma_zeta", np.asarray(cd["sigma_zeta"].values)[mask[:, 1]], MAX_SIGMA, "rad"),
        ("constant_data/t - frame_t", np.abs(np.asarray(cd["t"].values) - np.asarray(cd["frame_t"].values)[frame]),
         MAX_FRAME_OFFSET, "d"),
    ]
    for what, v, limit, unit in checks:
        bad = v > limit
        if np.any(bad):
            raise FileFormatError(f"{name}: {what} reaches {v.max():.3g} {unit} for {int(bad.sum())} observations "
                                  f"(at most {limit:g} {unit} is plausible: wrong units?)")
    rows = np.asarray(cd["ccd_row"].values)
    if rows.dtype.kind not in "iu" or rows.min() < 1 or rows.max() > N_CCD_ROWS:
        raise FileFormatError(f"{name}: constant_data coordinate ccd_row must hold CCD row numbers 1..{N_CCD_ROWS}, "
                              f"has {rows.tolist()}")
    row = rows[np.asarray(cd["ccd_row_idx"].values)][mask[:, 1]]
    off = np.abs(np.asarray(od["zeta"].values)[mask[:, 1]] - (row - 4.0) * ROW_PITCH_RAD)
    outside = off > (0.5 + ROW_MARGIN) * ROW_PITCH_RAD
    if 2 * int(outside.sum()) > outside.size:
        raise FileFormatError(f"{name}: observed_data/zeta lies outside its CCD row (ccd_row_idx) for "
                              f"{int(outside.sum())} of {outside.size} observations: are eta (AL) and zeta (AC) "
                              "swapped?")


def sky_mapper_mask(cd) -> np.ndarray:
    """(obs,) bool: the Sky Mapper observations of ``constant_data`` (:data:`STRIP_VAR`
    SM1 or SM2); a file without ``strip`` has none."""
    if STRIP_VAR not in cd.data_vars:
        return np.zeros(cd.sizes["obs"], bool)
    return np.char.startswith(np.asarray(cd[STRIP_VAR].values).astype(str), "SM")


def _check_strip(cd, masks, name) -> np.ndarray:
    """The ``strip`` labels, checked against the frame layout and the masks; returns
    :func:`sky_mapper_mask`."""
    if "zeta_drift" in cd.data_vars:
        _check_var(cd, "zeta_drift", "rad", name, "constant_data")
    if STRIP_VAR not in cd.data_vars:
        if "zeta_drift" in cd.data_vars and np.any(np.asarray(cd["zeta_drift"].values) != 0):
            raise FileFormatError(f"{name}: constant_data/zeta_drift is non-zero but the file has no Sky Mapper "
                                  f"rows ({STRIP_VAR})")
        return np.zeros(cd.sizes["obs"], bool)
    v = cd[STRIP_VAR]
    if v.attrs.get("units") != "1" or v.dims != ("obs",):
        raise FileFormatError(f"{name}: constant_data/{STRIP_VAR} must be on ('obs',) with units '1', has "
                              f"{v.dims} and {v.attrs.get('units')!r}")
    lab = np.asarray(v.values).astype(str)
    unknown = ~np.isin(lab, STRIPS)
    if np.any(unknown):
        raise FileFormatError(f"{name}: constant_data/{STRIP_VAR} holds {int(unknown.sum())} unknown labels "
                              f"(first {lab[unknown][0]!r}; expected one of {', '.join(STRIPS)})")
    sm = np.char.startswith(lab, "SM")
    col, fov = np.asarray(cd["ccd_col_idx"].values), np.asarray(cd["fov_idx"].values)
    expect = np.where(sm, np.asarray(SM_STRIP_OF_FOV)[np.clip(fov, 0, 1)], col + 2)
    wrong = np.asarray(STRIPS)[np.clip(expect, 0, len(STRIPS) - 1)] != lab
    if np.any(wrong):
        raise FileFormatError(f"{name}: constant_data/{STRIP_VAR} disagrees with the CCD column or FoV for "
                              f"{int(wrong.sum())} observations (AF<n> is ccd_col_idx n - 1; SM1 sees only the "
                              "preceding FoV, SM2 only the following)")
    if np.any(sm & (col != 0)):
        raise FileFormatError(f"{name}: {int(np.sum(sm & (col != 0)))} Sky Mapper observations are not in an AF1 "
                              "frame (ccd_col_idx 0): an SM observation belongs to its transit's AF1 frame")
    if "zeta_drift" in cd.data_vars and np.any(np.asarray(cd["zeta_drift"].values)[~sm] != 0):
        raise FileFormatError(f"{name}: constant_data/zeta_drift is non-zero on AF rows (it is the Sky Mapper "
                              "rows' AC aberration drift to the AF1 epoch; 0 elsewhere)")
    al = masks.get("al_observed", np.ones(len(lab), bool))
    if np.any(sm & al):
        raise FileFormatError(f"{name}: {int(np.sum(sm & al))} Sky Mapper observations measure AL (al_observed "
                              "true): SM AL is not modelled (no cited SM AL sigma); SM rows are AC only")
    return sm


def _check_pairs(cd, frame, sid, name, sm=None):
    """Each star is observed at most once per frame and strip (AF, and SM in AF1 frames)."""
    src = np.asarray(cd["source_idx"].values).astype(np.int64)
    key = (src * (int(frame.max()) + 1) + frame) * 2 + (0 if sm is None else sm)
    uniq, first, counts = np.unique(key, return_index=True, return_counts=True)
    dup = counts > 1
    if np.any(dup):
        i = int(np.min(first[dup]))
        frames = np.asarray(cd["frame"].values)
        raise FileFormatError(f"{name}: {int(np.sum(counts[dup] - 1))} repeated (source, frame) observations, the "
                              f"first of source_id {int(sid[src[i]])} in frame {frames[frame[i]]} (each star is "
                              "observed once per frame and strip; repeated rows would count a measurement twice)")


def _check_var(ds, var, unit, name, group, observed=None):
    """One variable's units, dims, dtype and finiteness; with ``observed`` (obs,) bool, the
    values must be finite exactly where it is true and NaN where it is false."""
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
    if observed is not None:
        if v.dtype.kind != "f":
            raise FileFormatError(f"{name}: {group}/{var} must be floating point (NaN where not measured), "
                                  f"has dtype {v.dtype}")
        absent = ~np.isnan(v[~observed])
        if np.any(absent):
            raise FileFormatError(f"{name}: {group}/{var} holds {int(absent.sum())} values where "
                                  f"{MASK_VARS.get(var) or MASK_SIGMA[var]} is false (a measurement that does not "
                                  "exist must be NaN)")
        v = v[observed]
    if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
        raise FileFormatError(f"{name}: {group}/{var} has {int(np.sum(~np.isfinite(v)))} NaN or infinite values")


# --- names and operations shared by the simulator and the fits ---------------------------------------

PLATE_COEFFS = ["a", "b", "c", "d", "e", "f"]
"""Coordinate ``plate_coeff`` of the plate constants (Eq. 6), in simulation and fit files."""
PLATE_UNITS = "1"
"""``units`` of the ``plate`` variables: one astropy-parsable string for the whole array.
The six coefficients of Eq. 6 mix a, b, d, e (rad per rad: dimensionless) with the
offsets c, f (rad, itself dimensionless in SI); their own units are the variable's
``plate_coeff_units`` attribute (:data:`PLATE_ATTRS`), one per ``plate_coeff`` label:
``dict(zip(PLATE_COEFFS, ds.plate.attrs["plate_coeff_units"].split()))["c"]`` is ``"rad"``.
(An attribute, not a coordinate on ``plate_coeff``: ArviZ's ``summary`` concatenates the
variables and refuses a coordinate that only some of them have.)"""
PLATE_COEFF_UNITS = ["1", "1", "rad", "1", "1", "rad"]
"""Unit of each plate coefficient (:data:`PLATE_COEFFS`)."""
PLATE_ATTRS = {"units": PLATE_UNITS, "plate_coeff_units": " ".join(PLATE_COEFF_UNITS)}
"""Attributes of every ``plate`` variable (and ``plate_quadfit_linear``)."""
LOG_DENSITY_UNITS = "1"
"""``units`` of ``log_likelihood`` and ``log_prior`` variables: natural-log densities
(nats) of the data and parameters in the file's internal units (rad, rad/d), a pure number."""


SOURCE_COORD_ATTRS = {"long_name": "Gaia source_id", "units": "1"}
"""Attributes of the ``source`` coordinate: it holds each star's ``source_id`` (so that
``tree.posterior.eta0.sel(source=<source_id>)`` works); ``source_idx`` counts positions."""


def with_source_ids(tree: xr.DataTree) -> xr.DataTree:
    """``tree`` with the ``source`` coordinate of every group set to
    ``constant_data/source_id`` (files written before the coordinate held the ids had
    0..n-1 there).  Trees without ``constant_data/source_id`` are returned as they are."""
    if "constant_data" not in tree.children or "source_id" not in tree["constant_data"].data_vars:
        return tree
    ids = np.asarray(tree["constant_data"]["source_id"].values)
    if ids.ndim != 1 or len(np.unique(ids)) != ids.size:  # validate_observations names the problem
        return tree
    cur = tree["constant_data"].coords.get("source")
    if cur is not None and np.array_equal(np.asarray(cur.values), ids):
        return tree
    groups = {}
    for node in tree.subtree:
        ds = node.to_dataset(inherit=False)
        if "source" in ds.indexes and ds.sizes["source"] == ids.size:
            ds = ds.assign_coords(source=xr.Variable("source", ids, SOURCE_COORD_ATTRS))
        groups[node.path] = ds
    return xr.DataTree.from_dict(groups)
QUAD_COEFFS = ["eta_xx", "eta_xy", "eta_yy", "zeta_xx", "zeta_xy", "zeta_yy"]
"""Coordinate ``quad_coeff`` of the quadratic plate terms (Eq. 5)."""


def with_observations(tree: xr.DataTree, eta, zeta) -> xr.DataTree:
    """An observation tree with ``tree``'s root attributes and ``constant_data`` and
    ``observed_data`` holding ``eta``, ``zeta`` [rad] on the same observations
    (NaN where ``constant_data``'s masks say a direction was not measured).

    Every other group is left out: a ``truth`` (and its ``effects``) or a fit's groups
    describe the original observations, not these."""
    mask = observed_mask(tree["constant_data"])
    eta = np.where(mask[:, 0], np.asarray(eta, dtype=float), np.nan)
    zeta = np.where(mask[:, 1], np.asarray(zeta, dtype=float), np.nan)
    od = tree["observed_data"].to_dataset().copy()
    od["eta"] = od["eta"].copy(data=np.asarray(eta, dtype=float))
    od["zeta"] = od["zeta"].copy(data=np.asarray(zeta, dtype=float))
    return xr.DataTree.from_dict({"/": xr.Dataset(attrs=dict(tree.attrs)), "observed_data": od,
                                  "constant_data": tree["constant_data"].to_dataset()})
