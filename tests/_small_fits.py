"""Fit trees of the shared small simulation (``conftest.small_sim``), built once per
test session and shared by test_report, test_forecast and test_sensitivity."""

from __future__ import annotations

N_DRAWS = 200
"""Laplace draws in the small fit tree (every one of them has a pointwise log likelihood
and log prior, on the posterior's chain and draw coordinates)."""

_CACHE: dict = {}


def fit_tree(sim, res):
    key = (id(sim), id(res))
    if key not in _CACHE:
        from diffastro_bayes.infer import fit

        _CACHE[key] = fit.fit_tree(sim, res, n_draws=N_DRAWS, seed=0)
    return _CACHE[key]
