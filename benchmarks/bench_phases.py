"""Where a warm ``fit.solve_map`` spends its time, phase by phase (issue 13).

    python benchmarks/bench_phases.py --days 7 --stars 300      # leaf timers, two timed warm calls
    python benchmarks/bench_phases.py --days 1 --stars 1000 --cprofile

The default card with ``scenario.n_g13`` scaled to N stars and ``scan.n_transits = 8 *
days`` (as ``bench_scaling.py``), seed 1.  The first call compiles, the second is the
warm time without timers; then two warm calls with a timer (``jax.block_until_ready``)
around each leaf of the solve: the checks (``problem``), the start, every linearisation,
assembly, prior, star/plate elimination (``reduce``), KKT factorisation, step (``step_with``:
the KKT solve and the prediction change), chord gradient, the gauge analysis, the rank
check and the Laplace covariance / marginal sd, with the number of calls of each.  The
timers block where the solve would overlap work (the first step's elimination runs while
the gauge analysis does), so the timed total exceeds the untimed one.  ``--cprofile``
prints the 40 most expensive calls of one warm call instead."""

from __future__ import annotations

import argparse
import json
import os
import resource
import time

import jax

from diffastro_bayes import cards, simulate, solver
from diffastro_bayes.infer import fit
from diffastro_bayes.solver import gauge
from diffastro_bayes.solver import normal_equations as ne

LEAVES = ((fit, "problem"), (fit, "initial_guess"), (solver, "linearize"), (solver, "assemble_jit"),
          (solver, "add_prior"), (solver, "reduce_stars"), (solver, "factorize_reduced"), (solver, "step_with"),
          (ne, "_posterior_gradient"), (gauge, "analyse"), (fit, "gauge_matrix"), (fit, "_check_rank"),
          (solver, "covariance"), (solver, "marginals"))


def instrument(phase: dict, calls: dict) -> None:
    """Wrap every leaf (in the package namespace and in ``normal_equations``, whose
    composite steps call them by their module names) with a blocking timer."""
    for mod, name in LEAVES:
        f = getattr(mod, name)

        def wrapper(*a, _f=f, _k=name, **k):
            t = time.perf_counter()
            out = jax.block_until_ready(_f(*a, **k))
            phase[_k] = phase.get(_k, 0.0) + time.perf_counter() - t
            calls[_k] = calls.get(_k, 0) + 1
            return out

        setattr(mod, name, wrapper)
        if mod is solver and hasattr(ne, name):
            setattr(ne, name, wrapper)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--days", type=int, default=7)
    p.add_argument("--stars", type=float, default=300)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--cprofile", action="store_true")
    args = p.parse_args(argv)
    card = cards.card_from_dict({"scenario": {"n_g13": 37.0 * args.stars / 312.0},
                                 "scan": {"n_transits": 8 * args.days}})
    sim = simulate.simulate(card, seed=args.seed)
    t = time.perf_counter()
    fit.solve_map(sim, card)
    first = time.perf_counter() - t
    t = time.perf_counter()
    res = fit.solve_map(sim, card)
    warm = time.perf_counter() - t
    print(f"{args.days} d, {res.layout.n_src} stars, order {res.order}, G {res.layout.n_global}, "
          f"{res.n_iter} iterations (last step {res.last_step_uas:.2g} uas): first {first:.2f} s, warm {warm:.2f} s")
    if args.cprofile:
        import cProfile
        import pstats

        prof = cProfile.Profile()
        prof.enable()
        fit.solve_map(sim, card)
        prof.disable()
        pstats.Stats(prof).sort_stats("cumulative").print_stats(40)
        return
    phase, calls = {}, {}
    instrument(phase, calls)
    for _ in range(2):
        phase.clear()
        calls.clear()
        t = time.perf_counter()
        fit.solve_map(sim, card)
        total = time.perf_counter() - t
        print(f"timed warm {total:.2f} s: " + json.dumps({k: f"{v:.3f} s / {calls[k]}" for k, v in phase.items()}))
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB, "
          f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
