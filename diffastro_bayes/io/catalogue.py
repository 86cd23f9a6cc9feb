"""Catalogue files: Gaia-archive column names and units in, :class:`Catalogue` out.

Files use the Gaia archive column names and units (``source_id``, ``ra`` [deg], ``dec``
[deg], ``pmra`` [mas/yr], ``pmdec`` [mas/yr], ``parallax`` [mas], ``phot_g_mean_mag``
[mag]).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from diffastro_bayes.errors import CatalogueError
from diffastro_bayes.io.atomic import write_text
from diffastro_bayes.physics.catalogue import Catalogue
from diffastro_bayes.physics.constants import DEG2RAD, MAS2RAD, MASYR2RADDAY

# --- file columns --------------------------------------------------------------------
_REQUIRED_COLUMNS = ("source_id", "ra", "dec", "pmra", "pmdec", "phot_g_mean_mag")
# file column -> (Catalogue field, file unit string, factor file-unit -> internal)
_FLOAT_COLUMNS = {
    "ra": ("ra", "deg", DEG2RAD),
    "dec": ("dec", "deg", DEG2RAD),
    "pmra": ("pmra", "mas / yr", MASYR2RADDAY),
    "pmdec": ("pmdec", "mas / yr", MASYR2RADDAY),
    "parallax": ("parallax", "mas", MAS2RAD),
    "phot_g_mean_mag": ("gmag", "mag", 1.0),
}



def _read_table(path: Path):
    from astropy.table import Table

    suffix = path.suffix.lower()
    fmt = {".ecsv": "ascii.ecsv", ".csv": "ascii.csv"}.get(suffix)
    if fmt is None:
        raise CatalogueError(
            f"unknown catalogue format {path.suffix!r} for {path} (use .ecsv or .csv)"
        )
    try:
        table = Table.read(path, format=fmt)
    except Exception as exc:  # noqa: BLE001 - any reader failure is one clear error
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise CatalogueError(f"cannot read {path} as {fmt[6:].upper()}: {msg}") from None
    return table


def _column_values(col, name: str, file_unit: str, factor: float) -> np.ndarray:
    """Float64 values of a column in internal units; masked entries become NaN."""
    import astropy.units as u

    if col.dtype.kind not in "fiu":
        raise CatalogueError(f"column {name!r} is not numeric (dtype {col.dtype})")
    data = np.array(np.ma.getdata(col), dtype=np.float64)
    mask = np.ma.getmaskarray(col)
    unit = getattr(col, "unit", None)
    if unit is None:  # plain CSV / unit-less ECSV column: Gaia archive units assumed
        values = data * factor
    else:
        try:
            # phot_g_mean_mag: only magnitudes (identity) convert to 'mag'
            values = (data * u.Unit(unit)).to_value(u.Unit(file_unit)) * factor
        except (u.UnitsError, TypeError, ValueError):
            raise CatalogueError(
                f"column {name!r} has unit '{unit}', not convertible to '{file_unit}'"
            ) from None
    values = np.array(values, dtype=np.float64)
    values[mask] = np.nan
    return values


def _source_ids(col) -> np.ndarray:
    kind = col.dtype.kind
    if np.ma.getmaskarray(col).any():
        raise CatalogueError(
            f"column 'source_id' has {int(np.ma.getmaskarray(col).sum())} missing values"
        )
    data = np.array(np.ma.getdata(col))
    if kind == "i":
        return data.astype(np.int64)
    if kind == "u":
        if data.size and int(data.max()) > np.iinfo(np.int64).max:
            raise CatalogueError("column 'source_id' has values beyond int64 range")
        return data.astype(np.int64)
    if kind == "f":
        finite = np.isfinite(data)
        integral = finite & (data == np.round(data)) & (np.abs(data) <= 2.0**53)
        if not integral.all():
            first = data[~integral][0]
            raise CatalogueError(
                f"column 'source_id' must hold integers; found non-integer value {first!r}"
            )
        return data.astype(np.int64)
    raise CatalogueError(f"column 'source_id' must hold integers (dtype {col.dtype})")


def load_catalogue(path) -> Catalogue:
    """Read an ECSV or CSV (chosen by suffix) catalogue with Gaia archive columns.

    ECSV columns with units are converted with astropy units; columns without a unit
    (plain CSV) are taken as deg (ra, dec), mas/yr (pmra = mu_alpha*, pmdec), mas
    (parallax) and mag (phot_g_mean_mag).  A missing ``parallax`` column gives zeros;
    other Gaia columns are required.  Parallaxes may be negative (as in Gaia).
    Raises :class:`CatalogueError` with a one-line message on any problem.
    """
    path = Path(path)
    if not path.exists():
        raise CatalogueError(f"catalogue file not found: {path}")
    if not path.is_file():
        raise CatalogueError(f"catalogue path is not a file: {path}")
    table = _read_table(path)

    missing = [c for c in _REQUIRED_COLUMNS if c not in table.colnames]
    if missing:
        raise CatalogueError(
            f"{path.name}: missing required column(s): {', '.join(missing)}"
        )
    n = len(table)
    if n == 0:
        raise CatalogueError(f"{path.name}: empty catalogue (no rows)")

    source_id = _source_ids(table["source_id"])
    values = {}
    for name, (field, file_unit, factor) in _FLOAT_COLUMNS.items():
        if name not in table.colnames:  # only parallax is optional
            values[field] = np.zeros(n)
            continue
        v = _column_values(table[name], name, file_unit, factor)
        nbad = int(np.count_nonzero(~np.isfinite(v)))
        if nbad:
            raise CatalogueError(
                f"{path.name}: column {name!r} has {nbad} NaN/inf/missing value(s)"
            )
        values[field] = v

    ids, counts = np.unique(source_id, return_counts=True)
    if np.any(counts > 1):
        dup = int(ids[counts > 1][0])
        raise CatalogueError(
            f"{path.name}: duplicated source_id {dup} ({int((counts > 1).sum())} duplicated)"
        )
    dec_deg = values["dec"] / DEG2RAD
    if np.any(np.abs(dec_deg) > 90.0 + 1e-9):
        bad = dec_deg[np.abs(dec_deg) > 90.0 + 1e-9][0]
        raise CatalogueError(f"{path.name}: dec outside [-90, 90] deg (e.g. {bad!r})")
    values["dec"] = np.clip(values["dec"], -0.5 * math.pi, 0.5 * math.pi)
    ra_deg = values["ra"] / DEG2RAD
    if np.any((ra_deg < -1e-9) | (ra_deg > 360.0 + 1e-9)):
        bad = ra_deg[(ra_deg < -1e-9) | (ra_deg > 360.0 + 1e-9)][0]
        raise CatalogueError(f"{path.name}: ra outside [0, 360] deg (e.g. {bad!r})")

    return Catalogue(source_id=source_id, **values)


def save_catalogue(cat: Catalogue, path) -> None:
    """Write ``cat`` as ECSV (Gaia column names and units) atomically.

    The table is rendered in memory and written by :mod:`diffastro_bayes.io.atomic` (a
    temporary file in the target directory, then ``os.replace``).  ``path`` must end in
    ``.ecsv``.
    """
    path = Path(path)
    if path.suffix.lower() != ".ecsv":
        raise CatalogueError(f"save_catalogue writes ECSV; path must end in .ecsv: {path}")
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise CatalogueError(f"directory does not exist: {directory}")
    table = cat.to_table()
    table.meta["comments"] = ["diffastro_bayes catalogue (Gaia archive names and units)"]

    def render():  # in memory, signals deferred (io.atomic.serialise), then one atomic write
        import io as _io

        buf = _io.StringIO()
        table.write(buf, format="ascii.ecsv")
        return buf.getvalue()

    write_text(path, render)
