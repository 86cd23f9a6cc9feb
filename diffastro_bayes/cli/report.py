"""``diffastro report`` and ``diffastro paper``."""

from __future__ import annotations

import fnmatch
import logging
import time
from pathlib import Path

from diffastro_bayes.cli import options
from diffastro_bayes.cli.main import COMMANDS

logger = logging.getLogger(__name__)

# --- command line ----------------------------------------------------------------------------------

REPORT_FILES = ("stability.csv", "fig3_field.png", "fig4_effects.png", "fig5_std.png", "fig6_residuals.png",
                "fig7_stability.png", "index.html")
"""What ``diffastro report`` writes into --out (and ``fig6_residuals_<label>.png`` per extra fit)."""
PAPER_FILES = REPORT_FILES + ("paper.md", "paper_findings.csv", "paper_runs.csv", "forecast_vs_fit.csv",
                              "fig_forecast.png", "paper_plate_coordinates.csv",
                              "target_tests_noise.csv", "target_tests_distance.csv", "target_tests_distance_rows.csv",
                              "target_tests_slopes.csv", "target_tests_redraw.csv", "target_tests_redraw_fields.csv",
                              "target_tests_redraw_rows.csv", "fig_targets.png")
"""What ``diffastro paper`` writes into --out (and ``fits/<card>.nc``)."""


def _no_input_named(out: Path, inputs, pattern: str):
    from diffastro_bayes.errors import OutputError

    for inp in inputs:
        p = Path(inp)
        if p.resolve().parent == out.resolve() and fnmatch.fnmatch(p.name, pattern):
            raise OutputError(f"--out {out}: the input {inp} has the name of an output ({pattern}); "
                              "choose another output directory")


def cmd_report(args):
    from diffastro_bayes import io
    from diffastro_bayes.report import make_report, use_agg

    if args.label is not None and len(args.label) != len(args.fits):
        from diffastro_bayes.errors import UsageError

        raise UsageError(f"--label gives {len(args.label)} label(s) for {len(args.fits)} fit file(s): one per fit, "
                         "in order (e.g. --label MAP NUTS)")
    labels = args.label or [Path(f).stem for f in args.fits]  # default: the file names the user typed
    out = io.check_output_dir(args.out, args.fits, REPORT_FILES)
    _no_input_named(out, args.fits, "fig6_residuals_*.png")
    trees = [io.read_tree(f, kinds=io.FIT_KINDS, command="report") for f in args.fits]
    use_agg()
    written = make_report(trees, out, labels=labels)
    logger.info(f"report of {len(args.fits)} fit(s) -> {args.out}: " + ", ".join(sorted(written)))


def cmd_paper(args):
    import pandas as pd

    from diffastro_bayes import io
    from diffastro_bayes.report import run_paper, use_agg
    from diffastro_bayes.report.paper import PAPER_CARDS, QUICK_CARDS

    names = list(args.cards or (QUICK_CARDS if args.quick else PAPER_CARDS))
    card_files = [p for n in names for p in options.card_inputs(n)]
    out = io.check_output_dir(args.out, card_files, PAPER_FILES + tuple(f"fits/{n}.nc" for n in names)
                                 + tuple(f"fits/{n}@field_angles.nc" for n in names)
                                 + tuple(f"fits/{n}@all_2d.nc" for n in names))
    _no_input_named(out, card_files, "fig6_residuals_*.png")
    use_agg()
    t0 = time.perf_counter()
    records = run_paper(args.out, quick=args.quick, seed=args.seed, cards_list=args.cards, overrides=args.set,
                        progress=not args.quiet, write_fits=not args.no_fits, reuse=args.reuse,
                        plate_coordinates=("field_angles",) if args.both_plate_coordinates else (),
                        target_tests=not (args.no_target_tests or args.cards),
                        observation_models=("all_2d",) if args.both_observation_models else ())
    findings = pd.read_csv(Path(args.out) / "paper_findings.csv")
    logger.info(f"{len(records)} experiments in {time.perf_counter() - t0:.0f} s -> {args.out}/paper.md")
    for _, row in findings.iterrows():
        print(f"- {row['finding']}: {row['this package']}  [reproduced: {row['reproduced']}]")


def add_cli(sub):
    from diffastro_bayes.report.paper import PAPER_SEED

    s = sub.add_parser("report", help=COMMANDS["report"][1],
                       description="Write stability.csv (residual std per G bin vs input sigma, AL and AC), the "
                                   "figures of Abbas et al. (2017) Figs. 3-7 as PNG and a one-page index.html "
                                   "for one or more fit files (several fits are overlaid in Figs. 5 and 7).")
    s.add_argument("fits", nargs="+", help="fit files from 'diffastro solve' or 'diffastro run'")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--label", nargs="+", action="extend", metavar="LABEL",
                   help="one legend label per fit, in order, e.g. --label MAP NUTS (default: the file names "
                        "without .nc)")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("paper", help=COMMANDS["paper"][1],
                       description="Simulate and MAP-solve the paper's cards (perfect, linear_pm, full at G < 13..16) "
                                   "and write our numbers next to the paper's findings (paper.md, paper_findings.csv, "
                                   "paper_runs.csv) with the figures. An under-determined card (the full model at "
                                   "G < 13) is recorded as a finding.")
    s.add_argument("--out", required=True, help="output directory")
    s.add_argument("--quick", action="store_true",
                   help="reduced sizes: G < 13 and 14 only, 4 transits, 100 Laplace draws (for tests)")
    s.add_argument("--cards", nargs="+", default=None, help="run only these cards (default: all of the study)")
    s.add_argument("--seed", type=options.seed, default=PAPER_SEED,
                   help=f"random seed, the same for every card (default {PAPER_SEED}: a field with 38 stars at G < 13, "
                        "like the paper's 37)")
    s.add_argument("--reuse", action="store_true", help="read existing fits/<card>.nc instead of refitting")
    options.add_set_option(s, "override an entry of every card")
    s.add_argument("--no-fits", action="store_true", help="do not keep the fit files (fits/<card>.nc)")
    s.add_argument("--both-plate-coordinates", action="store_true",
                   help="also fit every card with the paper's literal Eq. 6 in field angles "
                        "(model.plate_coordinates = field_angles) and compare (paper_plate_coordinates.csv)")
    s.add_argument("--no-target-tests", action="store_true",
                   help="skip the paper's two target tests (sd of reconstructed target positions against the input "
                        "noise and the distance from the reference centre; README 'The paper's two target tests'); "
                        "--cards skips them too")
    s.add_argument("--both-observation-models", action="store_true",
                   help="also fit every card with every AF window 2-D and no Sky Mapper (observations.model = "
                        "all_2d) and compare (paper_observation_models.csv)")
    s.set_defaults(func=cmd_paper)
