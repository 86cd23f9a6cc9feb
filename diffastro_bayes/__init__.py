"""diffastro_bayes: Bayesian differential astrometry for Gaia-like EPSL observations.

Importing the package switches JAX to float64 (``jax_enable_x64``): field angles of
~1000 arcsec measured to 1 micro-arcsecond need ~1e-9 relative precision, which
float32 (~1e-7) cannot give.  Where JAX is not imported yet this is done through the
``JAX_ENABLE_X64`` environment variable that JAX reads when it is imported (so that the
command line's ``--help`` need not load JAX); where it is, through ``jax.config``.

Layers, bottom to top (each imports only from those below it; ``tests/test_layout.py``
checks it): ``errors``; ``physics``; ``io``; ``memory``; ``cards``; ``simulate``; ``plate``;
``solver``; ``infer`` (the only numpyro importer); ``analysis``; ``report`` (the only
matplotlib importer); ``cli``.  See ``docs/design.md``.
"""

from __future__ import annotations

import os
import sys

__version__ = "0.1.0"

if "jax" in sys.modules:
    sys.modules["jax"].config.update("jax_enable_x64", True)
else:
    os.environ["JAX_ENABLE_X64"] = "1"

__all__ = ["__version__"]
