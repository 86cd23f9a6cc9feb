"""Compressed netCDF outputs (io.write_tree): lossless, float64 bit for bit."""

from __future__ import annotations

import numpy as np
import xarray as xr
from test_model import toy_tree

from diffastro_bayes import io
from diffastro_bayes.io import trees


def _bits(a):
    a = np.ascontiguousarray(a)
    return a.view(f"u{a.dtype.itemsize}") if a.dtype.kind == "f" else a


def test_float64_round_trips_bit_for_bit(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 4000)) * np.logspace(-300, 300, 4000)
    special = [np.nan, -np.nan, np.inf, -np.inf, -0.0, 0.0, 5e-324, np.finfo(float).max, np.finfo(float).tiny]
    x[0, : len(special)] = special
    x[1, :4] = np.array([0x7FF8000000000123, 0xFFF0000000000001, 1, 0x8000000000000001], dtype=np.uint64).view(float)
    tree = toy_tree()
    tree["extra"] = xr.DataTree(xr.Dataset({"x": (("a", "b"), x), "k": ("b", np.arange(4000, dtype=np.int64) * 7919),
                                            "small": ("c", np.array([np.pi, -0.0]))}))
    out = io.write_tree(tree, tmp_path / "t.nc")
    back = io.read_tree(out)
    for node in tree.subtree:
        for name, v in node.to_dataset(inherit=False).variables.items():
            if v.dtype.kind in "fiu":
                np.testing.assert_array_equal(_bits(back[node.path][name].values), _bits(v.values),
                                              err_msg=f"{node.path}/{name}")
    enc = back["extra"]["x"].encoding
    assert enc.get("zlib") and enc.get("shuffle") and enc.get("complevel") == 1
    assert not back["extra"]["small"].encoding.get("zlib")  # below ZLIB_MIN_BYTES: stored as it is


def test_compression_saves_space_on_observation_files(tmp_path):
    tree = toy_tree(n_src=200)
    plain = len(tree.to_netcdf(None, engine="h5netcdf"))
    packed = io.write_tree(tree, tmp_path / "t.nc").stat().st_size
    assert packed < 0.8 * plain
    assert set(trees.compression(tree)["/constant_data"]) >= {"source_idx", "frame_idx", "sigma_eta", "t"}
