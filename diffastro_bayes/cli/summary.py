"""``diffastro summary``: a fit in µas, mas/yr and mas; export to an astropy table."""

from __future__ import annotations

import logging

from diffastro_bayes.cli import options

logger = logging.getLogger(__name__)


def cmd_summary(args):
    from diffastro_bayes import io
    from diffastro_bayes.analysis import summary

    outputs = {"--csv": args.csv, "--export": args.export}
    if args.export:
        summary.table_format(args.export)  # a wrong suffix is refused before the file is read
    io.check_outputs(outputs, [args.fit])
    tree = io.read_tree(args.fit, kinds=io.FIT_KINDS, command="summary")
    tab = summary.source_summary(tree) if args.sources else summary.summary(tree)
    what = "per star" if args.sources else "per parameter block"
    print(f"posterior of {args.fit} {what}: mean and sd; positions relative to each star's reference position "
          "(its observed place in the reference frame)")
    print(summary.format_summary(tab))
    if args.csv:
        io.write_csv(args.csv, tab)
        logger.info(f"wrote {args.csv}")
    if args.export:
        table = summary.export_table(tree)
        summary.write_table(args.export, table)
        logger.info(f"wrote {args.export}: {len(table)} stars, RA/Dec/pmra/pmdec at the catalogue epoch "
                    f"(registration rms {summary.human(table.meta['REGRMS'], 3)} mas)")


def add_cli(sub):
    s = options.command_parser(sub, "summary", fit="required", description=
                               "Posterior mean and sd of every parameter block of a fit file in µas, mas/yr and "
                               "mas (star positions relative to their reference positions), or per star with "
                               "--sources; --export writes RA, Dec, pmra, pmdec and their uncertainties at the "
                               "catalogue epoch as an astropy table (ECSV or FITS, by the file's suffix).")
    s.add_argument("--sources", action="store_true", help="one row per star (source_id, G) instead of per block")
    s.add_argument("--csv", default=None, help="also write the printed table to this CSV file")
    s.add_argument("--export", default=None, metavar="TABLE.ecsv|TABLE.fits",
                   help="write the fitted positions and proper motions as an astropy table")
    s.set_defaults(func=cmd_summary)
