"""Bayesian inference: the NumPyro model, the MAP/Laplace fit and its DataTree, NUTS and
simulation-based calibration.  The only layer that imports numpyro."""
