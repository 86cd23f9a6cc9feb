"""diffastro_bayes: Bayesian differential astrometry for Gaia-like EPSL observations.

Importing the package switches JAX to float64 (``jax_enable_x64``): field angles of
~1000 arcsec measured to 1 micro-arcsecond need ~1e-9 relative precision, which
float32 (~1e-7) cannot give.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

__all__ = ["__version__"]
