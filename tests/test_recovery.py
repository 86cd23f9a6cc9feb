"""Truth recovery on the default card over 20 seeds (the frame-solution issue's
acceptance test; slow: run with ``pytest -m slow tests/test_recovery.py``)."""

import numpy as np
import pytest

from diffastro_bayes import cards, fit, simulate
from diffastro_bayes.plate import residuals


@pytest.mark.slow
def test_default_card_z_scores_over_20_seeds():
    card = cards.load_card("default")
    z_all, norm = [], []
    for seed in range(20):
        sim = simulate.simulate(card, seed=seed)
        res = fit.solve_map(sim, card)
        truth = fit.truth_in_gauge(res, sim["truth"].to_dataset())
        est, sd = res.params, res.sd()
        for k in est:
            s = np.asarray(sd[k])
            free = s > 0
            z_all.append(((np.asarray(est[k]) - np.asarray(truth[k]))[free] / s[free]))
        re, rz = residuals(res.params, res.data)
        norm.append((np.std(re / res.data.sigma_eta), np.std(rz / res.data.sigma_zeta)))
    z = np.concatenate(z_all)
    assert abs(z.mean()) < 0.05
    assert 0.95 < z.std() < 1.05
    norm = np.array(norm)
    assert np.all((0.93 < norm) & (norm < 1.05))
