"""``diffastro report`` and ``diffastro paper``."""

from __future__ import annotations

import time
from pathlib import Path

# --- command line ----------------------------------------------------------------------------------


def cmd_report(args):
    from diffastro_bayes.report import make_report, use_agg

    use_agg()
    written = make_report(args.fits, args.out, labels=args.label)
    print(f"report of {len(args.fits)} fit(s) -> {args.out}: " + ", ".join(sorted(written)))


def cmd_paper(args):
    import pandas as pd

    from diffastro_bayes.report import run_paper, use_agg

    use_agg()
    t0 = time.perf_counter()
    records = run_paper(args.out, quick=args.quick, seed=args.seed, cards_list=args.cards, overrides=args.set,
                        progress=not args.quiet, write_fits=not args.no_fits, reuse=args.reuse)
    findings = pd.read_csv(Path(args.out) / "paper_findings.csv")
    print(f"{len(records)} experiments in {time.perf_counter() - t0:.0f} s -> {args.out}/paper.md")
    for _, row in findings.iterrows():
        print(f"- {row['finding']}: {row['this package']}  [reproduced: {row['reproduced']}]")


def add_cli(sub):
    from diffastro_bayes.report.paper import PAPER_SEED

    s = sub.add_parser("report", help="stability table, paper-style figures and index.html for fit files",
                       description="Write stability.csv (residual std per G bin vs input sigma, AL and AC), the "
                                   "figures of Abbas et al. (2017) Figs. 3-7 as PNG and a one-page index.html "
                                   "for one or more fit files (several fits are overlaid in Figs. 5 and 7).")
    s.add_argument("fits", nargs="+", help="fit files from 'diffastro solve' or 'diffastro run'")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--label", action="append", help="legend label per fit, in order (default: card names)")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("paper", help="run the paper's experiments and compare with its findings",
                       description="Simulate and MAP-solve the paper's cards (perfect, linear_pm, full at G < 13..16) "
                                   "and write our numbers next to the paper's findings (paper.md, paper_findings.csv, "
                                   "paper_runs.csv) with the figures. An under-determined card (the full model at "
                                   "G < 13) is recorded as a finding.")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--quick", action="store_true",
                   help="reduced sizes: G < 13 and 14 only, 4 transits, 100 Laplace draws (for tests)")
    s.add_argument("--cards", nargs="+", default=None, help="run only these cards (default: all of the study)")
    s.add_argument("--seed", type=int, default=PAPER_SEED,
                   help=f"random seed, the same for every card (default {PAPER_SEED}: a field with 38 stars at G < 13, "
                        "like the paper's 37)")
    s.add_argument("--reuse", action="store_true", help="read existing fits/<card>.nc instead of refitting")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override an entry of every card")
    s.add_argument("--no-fits", action="store_true", help="do not keep the fit files (fits/<card>.nc)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=cmd_paper)
