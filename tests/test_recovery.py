"""Truth recovery on the default card over 20 seeds (the frame-solution issue's and issue
12's acceptance test; slow: ``pytest -m "slow or calibration" tests/test_recovery.py -s``).

z = (posterior mean - truth in the fit's gauge) / posterior sd over all free latent
parameters: mean within +-0.05, sd within 0.95..1.05; normalised residual sd, over the
measurements that exist, within 0.93..1.05 of its degrees-of-freedom expectation
sqrt(mean(1 - leverage)) in AL and AC.

* ``gaia``, the default card as shipped (1-D faint AF windows + Sky Mapper AC, the
  population pm prior ``priors.pm.population``, the truth in the posterior-precision metric,
  docs/gauge.md), measured 2026-12-15 (1404 s on the 2-core VM under load 13-15; ``slow``):
  z mean +0.0054, sd 1.0092 (45008 values; per block mean/sd: cal_ac -0.002/0.984, cal_al
  -0.017/1.031, eta0 +0.014/1.058, plate +0.131/0.987, pm_eta +0.005/1.032, pm_zeta
  +0.000/0.979, zeta0 -0.117/0.978); residual sd / expectation AL 0.985..1.010, AC
  0.967..1.010. The raw AC residual sd is ~0.88..0.92: a faint star has 8 SM AC
  measurements for its 2 AC parameters, and the expectation from the leverages says so.
* ``all_2d`` with the weakly informative 1000 mas/yr pm prior (every AF window 2-D, the
  observation model before issue 12; the CI calibration check), measured 2026-12-13:
  z mean +0.040, sd 1.015 (45008 values); residual sd AL 0.961..0.985, AC 0.964..0.983.
"""

import _small_fits
import numpy as np
import pytest

from diffastro_bayes import cards
from diffastro_bayes.analysis import forecast


@pytest.mark.slow
@pytest.mark.parametrize("obs_model", [
    # the observation model every earlier figure was measured on: CI keeps it reproducible
    pytest.param("all_2d", marks=pytest.mark.calibration),
    # the default (issue 12): 1-D faint AF windows + SM AC, the population pm prior
    pytest.param("gaia"),
])
def test_default_card_z_scores_over_20_seeds(obs_model):
    if obs_model == "all_2d":  # the earlier model with its weakly informative pm prior (module doc)
        card = cards.load_card("default", {"observations": {"model": "all_2d"}, "priors": {"pm": {"population": False}}})
        assert card["priors"]["pm"]["scale"] >= 1000.0
    else:  # the default card as shipped
        card = cards.load_card("default")
        assert card["observations"]["model"] == "gaia" and card["priors"]["pm"]["population"]
    rec = _small_fits.recover(card, range(20))
    z, norm = rec.z, rec.norm
    # residual / sigma keeps the variance 1 - h (leverage h, from the Fisher forecast), over
    # the measurements that exist: with 1-D faint windows a faint star has 8 SM AC
    # measurements for its 2 AC parameters, so the AC expectation is ~0.9, not ~1
    sim, res = rec.first
    h = forecast.forecast(sim, card).leverage
    ok = np.asarray(res.data.observed)
    expected = np.array([np.sqrt(np.mean(1.0 - h[ok[:, j], j])) for j in (0, 1)])
    print(f"\ndefault card, observations.model = {obs_model}, 20 seeds: {z.size} free-parameter z-scores: mean {z.mean():+.4f}, sd {z.std():.4f}; "
          f"normalised residual sd AL {norm[:, 0].min():.3f}..{norm[:, 0].max():.3f}, "
          f"AC {norm[:, 1].min():.3f}..{norm[:, 1].max():.3f} (degrees-of-freedom expectation AL {expected[0]:.3f}, "
          f"AC {expected[1]:.3f})")
    print("\n".join(rec.block_lines()))
    assert np.all((0.93 < norm / expected) & (norm / expected < 1.05))
    assert abs(z.mean()) < 0.05
    assert 0.95 < z.std() < 1.05
