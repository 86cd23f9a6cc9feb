"""Helpers shared by test files: fit trees of the shared small simulation
(``conftest.small_sim``), built once per test session and shared by test_report,
test_forecast and test_sensitivity; and the truth-recovery loop (:func:`recover`: per-block
z-scores and normalised residual sd over seeds) of test_recovery and test_tdcal."""

from __future__ import annotations

import numpy as np

from diffastro_bayes import simulate
from diffastro_bayes.infer import fit
from diffastro_bayes.plate import residuals

N_DRAWS = 200
"""Laplace draws in the small fit tree (every one of them has a pointwise log likelihood
and log prior, on the posterior's chain and draw coordinates)."""

_CACHE: dict = {}


def fit_tree(sim, res):
    key = (id(sim), id(res))
    if key not in _CACHE:
        _CACHE[key] = fit.fit_tree(sim, res, n_draws=N_DRAWS, seed=0)
    return _CACHE[key]


class Recovery:
    """Truth recovery of MAP fits over seeds (:func:`recover`): ``blocks`` maps each latent
    block to its z-scores = (MAP - truth in the fit's gauge) / Laplace sd over the free
    parameters (sd > 0), all seeds concatenated; ``norm`` is (n_seeds, 2), the std of residual
    / sigma in AL and AC over the measurements that exist; ``first`` the first seed's
    ``(sim, res)``."""

    def __init__(self, blocks, norm, first):
        self.blocks, self.norm, self.first = blocks, norm, first

    @property
    def z(self):
        """Every free-parameter z-score of every block and seed."""
        return np.concatenate(list(self.blocks.values()))

    def block_lines(self):
        """One line per block: its count, mean and sd of z."""
        return [f"  {k}: {v.size} z-scores, mean {v.mean():+.3f}, sd {v.std():.3f}" for k, v in self.blocks.items()]


def block_z_scores(res, truth):
    """{block: z over its free parameters} of one MAP fit ``res`` against ``truth``
    (``fit.truth_in_gauge`` of the simulated truth)."""
    est, sd = res.params, res.sd()
    out = {}
    for k in est:
        s = np.asarray(sd[k])
        free = s > 0
        out[k] = (np.asarray(est[k]) - np.asarray(truth[k]))[free] / s[free]
    return out


def normalised_residual_sd(res):
    """(AL, AC) std of the MAP residual / sigma, over the measurements that exist (NaN where
    a direction was not measured)."""
    re, rz = residuals(res.params, res.data)
    return float(np.nanstd(re / res.data.sigma_eta)), float(np.nanstd(rz / res.data.sigma_zeta))


def recover(card, seeds, *, verbose=False):
    """Simulate ``card`` at each seed, solve the MAP, and collect :class:`Recovery`: the
    per-block z-score loop of the truth-recovery tests (tests/test_recovery.py,
    tests/test_tdcal.py). ``verbose`` prints a running line per seed."""
    blocks, norm, first = {}, [], None
    for seed in seeds:
        sim = simulate.simulate(card, seed=seed)
        res = fit.solve_map(sim, card)
        first = first or (sim, res)
        for k, z in block_z_scores(res, fit.truth_in_gauge(res, sim["truth"].to_dataset())).items():
            blocks.setdefault(k, []).append(z)
        norm.append(normalised_residual_sd(res))
        if verbose:
            z = np.concatenate([zz for v in blocks.values() for zz in v])
            print(f"seed {seed}: z mean {z.mean():+.4f} sd {z.std():.4f}; residual sd {norm[-1][0]:.3f} "
                  f"{norm[-1][1]:.3f}", flush=True)
    return Recovery({k: np.concatenate(v) for k, v in blocks.items()}, np.array(norm), first)
