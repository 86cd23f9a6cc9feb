"""Repeat-command benchmark: the first and the second ``diffastro solve`` of the same
simulation, each in a new process (issue 15, "Fast repeat commands").

    python benchmarks/bench_repeat.py                 # tiny and default card, 3 tries each
    python benchmarks/bench_repeat.py --tries 5 --cards tiny

Each try empties a private cache folder (``DIFFASTRO_JAX_CACHE``: JAX's compilation cache
and the traced-programs store beside it), runs ``python -m diffastro_bayes.cli solve SIM
--quiet --out FIT`` once (empty cache) and once more (filled cache), timing each process
from the outside.  The simulations are made once, first: ``diffastro simulate default
--seed 1`` and, for the tiny card, the same with ``--set scan.n_transits=4 --set
scan.n_columns=4 --set scenario.gmag_max=14.0``.  The table gives every try's times and
ratio and the load average (1 min) after each pair; only a quiet machine gives figures
worth quoting.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TINY = ["--set", "scan.n_transits=4", "--set", "scan.n_columns=4", "--set", "scenario.gmag_max=14.0"]


def _cli(args, env):
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "diffastro_bayes.cli", *args], env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--tries", type=int, default=3, help="first/second pairs per card")
    p.add_argument("--cards", nargs="+", default=["tiny", "default"], choices=("tiny", "default"))
    a = p.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench_repeat_"))
    try:
        env = {**os.environ, "DIFFASTRO_JAX_CACHE": str(work / "cache")}
        for c in a.cards:
            _cli(["simulate", "default", "--seed", "1", "--quiet", "--out", str(work / f"{c}.nc"),
                  *(TINY if c == "tiny" else [])], env)
        print("| card | try | 1st (empty cache) [s] | 2nd [s] | 1st / 2nd | load |")
        print("|---|---|---|---|---|---|")
        for t in range(1, a.tries + 1):
            for c in a.cards:
                for d in (work / "cache", work / "cache-programs"):
                    shutil.rmtree(d, ignore_errors=True)
                solve = ["solve", str(work / f"{c}.nc"), "--quiet", "--out", str(work / f"fit_{c}.nc")]
                first, second = _cli(solve, env), _cli(solve, env)
                print(f"| {c} | {t} | {first:.2f} | {second:.2f} | {first / second:.2f}x | "
                      f"{os.getloadavg()[0]:.2f} |", flush=True)
        print(f"\n(cpus: {os.cpu_count()})")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
