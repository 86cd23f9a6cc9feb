"""Target stars in the simulated field (card section ``[targets]``).

Targets are stars like every other (the same forward model, the same Table 1 noise) that
the analyst does not use as reference stars by default: ``constant_data/is_target``
marks them.  Two sources, which may be combined:

* ``targets.n`` synthetic targets of magnitude ``targets.gmag``, placed about the window
  centre (where the synthetic reference field has its centroid): ``pattern = "line"``
  evenly spaced from the centre out to ``radius_max_deg`` along the direction
  ``angle_deg`` (from the along-scan axis towards across-scan), so that they run from
  the middle of the reference stars to beyond the field's edge (the window is 0.4 deg
  along scan; a +-15 s time window observes to ~0.25 deg), or ``pattern = "disc"``
  uniform in the disc of that radius; proper motions drawn from the field's lognormal
  law (and parallaxes, when the card has them, from the field's magnitude-dependent
  lognormal, `physics.catalogue.parallax_median_mas`), from their own random stream;
* ``targets.source_ids``: stars of the catalogue (or of the synthetic field) marked as
  targets.
"""

from __future__ import annotations

import numpy as np

from diffastro_bayes.errors import SimulationError
from diffastro_bayes.physics import constants as C
from diffastro_bayes.physics.catalogue import (
    PARALLAX_SIGMA_LN,
    Catalogue,
    _inverse_gnomonic,
    parallax_median_mas,
)


def target_offsets(tg: dict, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Window coordinates (u_al, u_ac) [rad] of the ``targets.n`` synthetic targets."""
    n, rmax = tg["n"], tg["radius_max_deg"] * C.DEG2RAD
    if tg["pattern"] == "line":
        r = np.linspace(0.0, rmax, n) if n > 1 else np.zeros(n)
        a = np.full(n, tg["angle_deg"] * C.DEG2RAD)
    else:  # disc
        r = rmax * np.sqrt(rng.random(n))
        a = 2.0 * np.pi * rng.random(n)
    return r * np.cos(a), r * np.sin(a)


def add_targets(card: dict, cat: Catalogue, window: dict, rng: np.random.Generator) -> tuple[Catalogue, np.ndarray]:
    """The catalogue with the card's synthetic targets appended, and the ``is_target`` flags.

    ``window``: ``center_ra``, ``center_dec``, ``position_angle`` [rad] of the field window."""
    tg = card["targets"]
    is_target = np.isin(cat.source_id, np.asarray(tg["source_ids"], dtype=np.int64))
    missing = sorted(set(tg["source_ids"]) - set(cat.source_id.tolist()))
    if missing:
        raise SimulationError(f"targets.source_ids: {len(missing)} not among the field's stars (first: source_id "
                              f"{missing[0]}; the field holds {len(cat)} stars with the card's G range)")
    n = tg["n"]
    if n == 0:
        return cat, is_target
    sc = card["scenario"]
    u_al, u_ac = target_offsets(tg, rng)
    s, c = np.sin(window["position_angle"]), np.cos(window["position_angle"])
    ra, dec = _inverse_gnomonic(u_al * s + u_ac * c, u_al * c - u_ac * s, window["center_ra"], window["center_dec"])
    mu = np.minimum(sc["pm_median_masyr"] * np.exp(sc["pm_sigma_ln"] * rng.standard_normal(n)), sc["pm_max_masyr"])
    theta = 2.0 * np.pi * rng.random(n)
    plx = (parallax_median_mas(tg["gmag"]) * np.exp(PARALLAX_SIGMA_LN * rng.standard_normal(n)) * C.MAS2RAD
           if card["effects"]["parallax"] else np.zeros(n))
    first = int(cat.source_id.max()) + 1 if len(cat) else 1
    new = Catalogue(source_id=np.arange(first, first + n, dtype=np.int64), ra=ra, dec=dec,
                    pmra=mu * np.sin(theta) * C.MASYR2RADDAY, pmdec=mu * np.cos(theta) * C.MASYR2RADDAY,
                    parallax=plx, gmag=np.full(n, tg["gmag"]))
    both = Catalogue(**{k: np.concatenate([getattr(cat, k), getattr(new, k)]) for k in
                        ("source_id", "ra", "dec", "pmra", "pmdec", "parallax", "gmag")})
    return both, np.concatenate([is_target, np.ones(n, bool)])


def check_observed(is_target: np.ndarray, source: np.ndarray, source_id: np.ndarray, need: int = 2) -> None:
    """Every target must be observed at least ``need`` times (its position and proper
    motion need two epochs): a :class:`SimulationError` naming the first that is not."""
    n_obs = np.bincount(source, minlength=len(is_target))
    bad = np.flatnonzero(is_target & (n_obs < need))
    if len(bad):
        raise SimulationError(
            f"{len(bad)} target(s) observed fewer than {need} times (first: source_id {source_id[bad[0]]}, "
            f"{n_obs[bad[0]]} observations): they lie outside the observed strip (~0.25 deg along scan, the "
            "calibrated CCD rows across scan); reduce targets.radius_max_deg")
