"""The population proper-motion prior (``priors.pm.population``, issue 12): the scale is the
scenario's own rms per component, from the formula of ``physics.catalogue.pm_component_rms``
checked here against a Monte Carlo of the simulator's draw (``synthetic_field``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from diffastro_bayes import cards, solver
from diffastro_bayes.physics import catalogue
from diffastro_bayes.physics import constants as C
from diffastro_bayes.plate import layout_from


@pytest.mark.parametrize("median, sigma_ln, cap", [(20.0, 1.1, 1000.0), (20.0, 1.1, 60.0), (5.0, 0.4, 1000.0)])
def test_component_rms_equals_a_monte_carlo_of_the_draw(median, sigma_ln, cap):
    """~3e5 stars from the field's own draw (lognormal |mu| redrawn above the cap, uniform
    direction): the mean square per component lies within 4 of its Monte Carlo standard errors
    (~1 % here; the uncapped lognormal is 4.5 % off for the default scenario, 10 standard errors)."""
    rng = np.random.default_rng(7)
    f = catalogue.synthetic_field(rng, center_ra=0.0, center_dec=1.2, position_angle=0.0, width_al=0.01,
                                  width_ac=0.01, gmag_max=13.0, n_g13=3e5, pm_median_masyr=median,
                                  pm_sigma_ln=sigma_ln, pm_max_masyr=cap)
    x2 = np.concatenate([f.pmra, f.pmdec]) ** 2 / C.MASYR2RADDAY**2
    se = np.std(x2) / np.sqrt(x2.size)
    rms = catalogue.pm_component_rms(median, sigma_ln, cap)
    assert abs(np.mean(x2) - rms**2) < 4 * se
    if cap == 1000.0 and median == 20.0:
        uncapped = median * math.exp(sigma_ln**2) / math.sqrt(2.0)
        assert abs(np.mean(x2) - uncapped**2) > 8 * se  # the cap matters: the test can tell


def test_default_card_takes_the_population_scale():
    """The default card's pm prior is the population (45.3 mas/yr); an explicit scale override
    (a --set, a sweep) is that scale; the paper cards keep their 47 mas/yr."""
    card = cards.load_card("default")
    sc = card["scenario"]
    want = catalogue.pm_component_rms(sc["pm_median_masyr"], sc["pm_sigma_ln"], sc["pm_max_masyr"])
    assert card["priors"]["pm"]["population"] and cards.prior_scale(card, "pm") == want
    assert 45.0 < want < 45.6
    moved = cards.override(card, ["scenario.pm_median_masyr=10"])
    assert cards.prior_scale(moved, "pm") == pytest.approx(want / 2, rel=0.05)  # follows the scenario
    explicit = cards.override(card, ["priors.pm.scale=10"])
    assert not explicit["priors"]["pm"]["population"] and cards.prior_scale(explicit, "pm") == 10.0
    assert cards.prior_scale(cards.load_card("full_g16"), "pm") == 47.0


def test_prior_vectors_read_the_population_scale(tiny_sim):
    card = cards.card_from_dict({"scan": {"n_transits": 4, "n_columns": 4}, "scenario": {"gmag_max": 14.0},
                                 "observations": {"model": "all_2d"}, "priors": {"pm": {"population": True}}})
    pv = solver.prior_vectors(card, layout_from(tiny_sim, card))
    pm = np.asarray(pv.scale_s)[:, 2:4] / C.MASYR2RADDAY
    np.testing.assert_allclose(pm, cards.prior_scale(card, "pm"), rtol=1e-12)


def test_population_prior_is_the_synthetic_fields_only(tmp_path):
    """A catalogue's motions have no scenario population: its card's scale applies."""
    card = cards.card_from_dict({"scenario": {"catalogue": str(tmp_path / "stars.csv")},
                                 "priors": {"pm": {"population": True, "scale": 1000.0}}})
    assert cards.prior_scale(card, "pm") == 1000.0
