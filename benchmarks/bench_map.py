"""MAP solve time: structured Gauss-Newton vs scipy sparse vs NumPyro AutoDelta + Adam.

On the default card and at N ~ 1000 stars, in one run: the MAP wall time after JIT
(min and median of ``--repeat`` warm calls), the share of CPU time the hypervisor took
meanwhile (steal, from /proc/stat: on a shared VM it slows everything by that much),
the JIT time, the scipy sparse (SuperLU KKT) Gauss-Newton from the same start, and
NumPyro AutoDelta + Adam until every prediction is within 0.1 uas of the MAP (capped),
with the ratios (against the minimum).  Run by hand:

    python benchmarks/bench_map.py [--adam-cap 120] [--skip-1000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import reference  # noqa: E402  (the independent scipy solver lives with the tests, as their oracle)

from diffastro_bayes import cards, simulate
from diffastro_bayes.infer import fit
from diffastro_bayes.physics import constants as C
from diffastro_bayes.plate import join_global, predict, unpack


def cpu_times():
    """(steal, total) jiffies of all CPUs from /proc/stat (Linux; None elsewhere)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    return v[7], sum(v[:8])


def steal_since(t0):
    """Fraction of CPU time the hypervisor took (steal) since ``cpu_times()`` gave t0."""
    t1 = cpu_times()
    if t0 is None or t1 is None or t1[1] == t0[1]:
        return float("nan")
    return (t1[0] - t0[0]) / (t1[1] - t0[1])


def time_map(sim, card, repeat):
    """JIT time (first call minus a warm call) and the warm wall times of ``repeat`` calls."""
    t0 = time.perf_counter()
    fit.solve_map(sim, card)
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = fit.solve_map(sim, card)
        warm.append(time.perf_counter() - t0)
    return res, first - min(warm), warm


def time_scipy(res):
    ts0, tg0 = fit.initial_guess(res.layout, res.data)
    reference.solve(res.layout, res.data, res.index, res.constraints, ts0, tg0, max_iter=2)  # warm the jit
    t0 = time.perf_counter()
    ts, tg, it = reference.solve(res.layout, res.data, res.index, res.constraints, ts0, tg0)
    return time.perf_counter() - t0, it


def time_adam(sim, card, res_prior, cap_s):
    """AutoDelta + Adam on the NumPyro model (prior-only gauge, the model as NumPyro sees it)."""
    import numpyro
    from numpyro.infer import SVI, Trace_ELBO
    from numpyro.infer.autoguide import AutoDelta

    from diffastro_bayes.infer import model

    lay, data = res_prior.layout, res_prior.data
    target = np.concatenate([np.asarray(a) for a in predict(res_prior.params, data)])
    ts0, tg0 = fit.initial_guess(lay, data)
    init = model.site_values(lay, ts0, tg0)
    guide = AutoDelta(model.plate_model, init_loc_fn=numpyro.infer.init_to_value(values=init))
    svi = SVI(model.plate_model, guide, numpyro.optim.Adam(1e-9), Trace_ELBO())
    state = svi.init(jax.random.PRNGKey(0), data, lay, card)
    step = jax.jit(lambda s: svi.update(s, data, lay, card)[0])
    t0 = time.perf_counter()
    n = 0
    while True:
        for _ in range(500):
            state = step(state)
        n += 500
        p = guide.median(svi.get_params(state))
        ts = jnp.stack([p[k] for k in lay.star_names()], axis=1)
        parts = {k: p[model.site_name(k)] for k in ("plate", "cal_al", "cal_ac") if model.site_name(k) in p}
        tg = join_global(lay, parts)
        got = np.concatenate([np.asarray(a) for a in predict(unpack(lay, ts, tg), data)])
        err = np.max(np.abs(got - target)) / C.UAS2RAD
        el = time.perf_counter() - t0
        if err < 0.1 or el > cap_s:
            return el, n, err


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--adam-cap", type=float, default=120.0, help="time cap for AutoDelta+Adam [s]")
    ap.add_argument("--skip-1000", action="store_true", help="only the default card")
    ap.add_argument("--repeat", type=int, default=3, help="warm MAP calls per case (min and median reported)")
    args = ap.parse_args()
    cases = [("default (N~320)", {})] + ([] if args.skip_1000 else [("N~1000", {"scenario": {"n_g13": 115.0}})])
    print("| case | stars | MAP after JIT [s] min (median) | CPU steal | JIT [s] | scipy sparse GN [s] | "
          "ratio MAP/scipy | AutoDelta+Adam [s] (steps, final err uas) | ratio Adam/MAP |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, over in cases:
        card = cards.card_from_dict(over)
        sim = simulate.simulate(card, seed=1)
        c0 = cpu_times()
        res, jit, warm = time_map(sim, card, args.repeat)
        steal = steal_since(c0)
        t_map = min(warm)
        t_sp, _ = time_scipy(res)
        pcard = cards.card_from_dict({**over, "gauge": {"mode": "prior"}})
        res_p = fit.solve_map(sim, pcard)
        t_ad, n_ad, err = time_adam(sim, pcard, res_p, args.adam_cap)
        capped = " capped" if err >= 0.1 else ""
        print(f"| {label} | {sim['constant_data'].sizes['source']} | {t_map:.2f} ({np.median(warm):.2f}) | "
              f"{steal:.0%} | {jit:.1f} | {t_sp:.2f} | {t_map / t_sp:.2f} | "
              f"{t_ad:.1f}{capped} ({n_ad}, {err:.2g}) | {t_ad / t_map:.0f}{'+' if capped else ''} |", flush=True)


if __name__ == "__main__":
    main()
