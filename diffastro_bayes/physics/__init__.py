"""The physics the simulator uses: numbers, the instrument, the scanning law, the ephemeris,
relativistic effects, tangent-plane geometry and the star field.  numpy, JAX and astropy
only: nothing here imports numpyro, xarray or matplotlib, or any other layer of the package."""
