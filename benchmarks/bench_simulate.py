"""Simulate time for the default card and for 10x the stars (run by hand).

Prints the JIT (first call) and steady-state times of the jitted forward model and of
the whole ``simulate`` (catalogue, ephemeris, noise, truth, DataTree), and the ratio
against the default card measured in the same run.

    python benchmarks/bench_simulate.py [--scale 10]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from diffastro_bayes import cards, simulate
from diffastro_bayes.physics import ephemeris, scanning


def forward_inputs(card, seed=0):
    law = scanning.build_scan(card)
    rng = np.random.default_rng(seed)
    cat = simulate.make_catalogue(card, law, rng)
    cal_al, cal_ac = simulate.draw_calibration(card, rng)
    state = ephemeris.gaia_state(law.jd(law.frame_t))
    stars = simulate.Stars(*(jnp.asarray(getattr(cat, k)) for k in ("ra", "dec", "pmra", "pmdec", "parallax")))
    frame, source = (a.ravel() for a in np.meshgrid(np.arange(law.n_frames), np.arange(len(cat)), indexing="ij"))
    geo = simulate.frame_geometry(law, source, frame, state)
    rows = (card["instrument"]["ccd_rows"][0], len(card["instrument"]["ccd_rows"]))
    return (stars, jnp.asarray(cal_al), jnp.asarray(cal_ac), geo, simulate.law_tuple(law), rows,
            simulate.flags_from_card(card)), len(frame)


def time_forward(args, repeat=5):
    t0 = time.perf_counter()
    jax.block_until_ready(simulate.forward_jit(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(simulate.forward_jit(*args))
        ts.append(time.perf_counter() - t0)
    return first, min(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", type=float, default=10.0, help="star-count multiple of the second case (default 10)")
    a = ap.parse_args(argv)
    rows = []
    for label, over in (("default", {}), (f"{a.scale:g}x stars", {"scenario": {"n_g13": 37.0 * a.scale}})):
        card = cards.card_from_dict({**over})
        args, n_obs = forward_inputs(card)
        first, steady = time_forward(args)
        t0 = time.perf_counter()
        simulate.simulate(card, seed=1)
        t_sim1 = time.perf_counter() - t0
        t0 = time.perf_counter()
        simulate.simulate(card, seed=1)
        t_sim2 = time.perf_counter() - t0
        rows.append((label, n_obs, first - steady, steady, t_sim1, t_sim2))
    base = rows[0][3]
    print("| case | observations | forward JIT [s] | forward after JIT [s] | ratio to default | "
          "simulate() first [s] | simulate() warm [s] | obs/s after JIT |")
    print("|---|---|---|---|---|---|---|---|")
    for label, n, jit, steady, s1, s2 in rows:
        print(f"| {label} | {n} | {jit:.2f} | {steady:.3f} | {steady / base:.1f} | {s1:.2f} | {s2:.2f} | {n / steady:.3g} |")
    print(f"target: 1e5 observations in < 1 s after JIT -> {1e5 / (rows[-1][1] / rows[-1][3]):.2f} s")


if __name__ == "__main__":
    main()
