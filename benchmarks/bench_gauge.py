"""The gauge analysis alone (``gauge.analyse`` on the matrix ``fit.solve_map`` analyses), on a
card, optionally against another version of ``solver/gauge.py`` in the same process.

    python benchmarks/bench_gauge.py epsl7_tdcal                                   # 7 days, daily segments
    python benchmarks/bench_gauge.py epsl7_tdcal --compare /path/to/main/diffastro_bayes/solver/gauge.py

Prints each analysis' wall time, the time to read its spectrum (the gap above the null
space, computed lazily), its summary, and with ``--compare`` whether both chose the same
constraints and how far their null Ritz values differ (relative to the largest).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from diffastro_bayes import cards, simulate, solver
from diffastro_bayes.cards import ac_cal_by_prior
from diffastro_bayes.infer import fit
from diffastro_bayes.solver import gauge
from diffastro_bayes.solver import order as elimination


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("card")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--compare", default=None, help="another solver/gauge.py to time on the same matrix")
    a = p.parse_args(argv)
    card = cards.load_card(a.card, a.set or None)
    sim = simulate.simulate(card, seed=a.seed)
    lay, data, idx = fit.problem(sim, card)
    prior = solver.prior_vectors(card, lay)
    ts, tg = fit.initial_guess(lay, data)
    order = elimination.choose(lay, card["solver"]["elimination"])
    r, Js, Jg = solver.linearize(lay, ts, tg, data, idx)
    nm = solver.assemble_jit(lay, r, Js, Jg, idx, jnp.ones_like(r), order=order)
    red = jax.block_until_ready(solver.reduce_stars(fit.gauge_matrix(lay, nm, ts, prior, order, ac_cal_by_prior(card))))
    print(f"card {card['name']}: {lay.n_src} stars, {lay.n_frame} frames, {lay.n_seg} segment(s), order {order}, "
          f"analysed matrix {red.Sc.shape[0]} x {red.Sc.shape[0]}", flush=True)
    mods = [("this", gauge)]
    if a.compare:
        spec = importlib.util.spec_from_file_location("gauge_other", a.compare)
        other = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(other)
        mods.append(("other", other))
    out = {}
    for label, mod in mods:
        t0 = time.perf_counter()
        cons, an = mod.analyse(lay, card, red, np.asarray(ts[:, 0]), np.asarray(ts[:, 1]), order=order)
        t1 = time.perf_counter()
        _ = an.spectrum
        print(f"{label}: analyse {t1 - t0:.1f} s, spectrum (gap) {time.perf_counter() - t1:.1f} s; {an.summary()}",
              flush=True)
        out[label] = (cons, an)
    if a.compare:
        (ca, aa), (cb, ab) = out["this"], out["other"]
        k = ab.n_null
        diff = np.max(np.abs(aa.spectrum[:k] - ab.spectrum[:k])) / max(ab.spectrum[k - 1], 1e-300) if k else 0.0
        print(f"same constraints: {ca.names == cb.names} ({len(ca.names)}); null Ritz values differ by {diff:.1e} "
              f"of the largest; gap {aa.spectrum[k]:.3g} vs {ab.spectrum[k]:.3g}")
    print(f"(load average at the end {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
