"""``diffastro sensitivity``."""

from __future__ import annotations

import logging

from diffastro_bayes.cli import options

logger = logging.getLogger(__name__)

# --- command line ------------------------------------------------------------------------------------


def _csv_outputs(args) -> dict:
    """--csv and, with --sweep, the ``<stem>_sweep_*.csv`` files derived from it."""
    outs = {"--csv": args.csv}
    if args.csv and args.sweep is not None:
        stem = args.csv.removesuffix(".csv")
        outs["--csv (shifts)"] = f"{stem}_sweep_shifts.csv"
        outs["--csv (stability)"] = f"{stem}_sweep_stability.csv"
    return outs


def _split_sweep(args):
    """``sensitivity --sweep fit.nc``: ``--sweep`` takes any number of KEY=v1,v2 values, so
    argparse gives it the fit file too; a value without '=' is the positional fit file."""
    from diffastro_bayes.errors import UsageError

    if args.sweep:
        files = [v for v in args.sweep if "=" not in v]
        args.sweep = [v for v in args.sweep if "=" in v]
        if args.fit is None and len(files) == 1:
            args.fit = files[0]
        elif files:
            raise UsageError(f"--sweep takes KEY=v1,v2 values; {', '.join(files)} is not one (the fit file "
                             "comes once, before or after the options)")
    if args.fit is None:
        raise UsageError("the fit file is required: diffastro sensitivity FIT [--sweep ...]")
    if args.relative and args.sweep is None:
        raise UsageError("--relative applies to --sweep values only")


def _fmt(v):
    from diffastro_bayes.analysis.summary import human

    return human(v, 3)


def cmd_sensitivity(args):
    from diffastro_bayes import cards, io
    from diffastro_bayes.analysis.sensitivity import (
        prior_sweep,
        psense_blocks,
        psense_view,
        with_log_groups,
    )

    _split_sweep(args)
    io.check_outputs(_csv_outputs(args), [args.fit])
    tree = io.read_tree(args.fit, kinds=io.FIT_KINDS, command="sensitivity")
    if not ("log_prior" in tree.children and "log_likelihood" in tree.children):
        logger.info("note: the file has no log_prior/log_likelihood groups; computing them from its posterior draws")
        tree = with_log_groups(tree)
    tab = psense_blocks(tree, args.threshold, n_noise=args.noise_shuffles)
    n = psense_view(tree)["posterior"].sizes
    print(f"power-scaling sensitivity of {args.fit} ({n['chain']} chain(s) x {n['draw']} draws with a pointwise "
          f"log likelihood; threshold {args.threshold}):")
    print(tab.to_string(index=False, float_format=_fmt))
    print("(prior/likelihood: psense above its noise floor, NaN where the draws do not resolve it; prior_share: "
          "fraction of the Laplace posterior precision supplied by the prior)")
    prior_sens = [b for b, d in zip(tab.block, tab.diagnosis) if d.startswith("prior")]
    lik = [b for b, d in zip(tab.block, tab.diagnosis) if d.startswith("likelihood-dominated")]
    print(f"prior-sensitive blocks: {', '.join(prior_sens) or 'none'}; likelihood-dominated: {', '.join(lik) or 'none'}")
    if args.csv:
        from diffastro_bayes.io import write_csv

        write_csv(args.csv, tab)
    if args.sweep is not None:
        grid = cards.parse_grids(args.sweep, "--sweep") if args.sweep else None
        res = prior_sweep(tree, grid=grid, relative=args.relative if grid else True, log=logger.info)
        cols = [c for c in res.shifts.columns if not c.startswith("t_")]
        print("\nshift of the reference positions against the baseline fit [µas, µas/yr]:")
        print(res.shifts[cols].to_string(index=False, float_format=_fmt))
        print("\nstability per G bin of each refit [µas]:")
        stab = res.stability.assign(value=[_fmt(v) if isinstance(v, float) else v for v in res.stability["value"]])
        st = stab.pivot_table(index=["key", "value"], columns=["direction", "gmag_bin"], values="stability_uas",
                              sort=False)
        print(st.to_string(float_format=lambda v: f"{v:.1f}"))
        if args.csv:
            from diffastro_bayes.io import write_csv

            outs = _csv_outputs(args)
            write_csv(outs["--csv (shifts)"], res.shifts)
            write_csv(outs["--csv (stability)"], res.stability)


def add_cli(sub):
    from diffastro_bayes.analysis.sensitivity import N_NOISE, THRESHOLD

    s = options.command_parser(sub, "sensitivity", fit="optional", description=
                               "Power-scaling sensitivity (arviz_stats.psense) of every parameter block of a fit "
                               "file: prior-sensitive, likelihood-dominated or in conflict. With --sweep, refit "
                               "the file's observations over prior scales and tabulate the shift of the "
                               "reference positions and the stability table.")
    s.add_argument("--threshold", type=float, default=THRESHOLD, help=f"sensitivity threshold (default {THRESHOLD})")
    s.add_argument("--noise-shuffles", type=options.int_at_least(2), default=N_NOISE,
                   help=f"shuffles of the log groups that measure psense's noise floor (default {N_NOISE}, >= 2)")
    s.add_argument("--sweep", nargs="*", default=None, metavar="KEY=v1,v2",
                   help="refit over card values; no argument: the default grid (cal, pm and plate_linear prior scales "
                        "x 0.1 and x 10); values are absolute unless --relative")
    s.add_argument("--relative", action="store_true", help="--sweep values are factors on the card's value")
    s.add_argument("--csv", default=None, help="write the table(s) to this CSV file (and *_sweep_*.csv)")
    s.set_defaults(func=cmd_sensitivity)
