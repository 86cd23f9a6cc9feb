"""``diffastro targets``: the target stars of a fit file, measured against its frame."""

from __future__ import annotations

import logging

from diffastro_bayes.cli import options

logger = logging.getLogger(__name__)


def cmd_targets(args):
    from diffastro_bayes import errors, io
    from diffastro_bayes.analysis import targets

    io.check_outputs({"--csv": args.csv}, [args.fit])
    tree = io.read_tree(args.fit, kinds=io.FIT_KINDS, command="targets")
    if "targets" not in tree.children:
        raise errors.FileFormatError(
            f"{args.fit} has no targets group: simulate with targets (--set targets.n=10, or targets.source_ids) "
            "and solve that file")
    g = tree["targets"].to_dataset()
    tab = targets.table(g)
    n = g.sizes
    print(f"{n['source']} target(s) of {args.fit}, mode {g.attrs['mode']} ({g.attrs['method']}; "
          f"{n['chain']} x {n['draw']} draws in the file). Positions relative to the reference stars' centroid "
          "[arcsec], sd and errors [µas], proper motions [mas/yr]; frame_share: the frame's share of the eta0 variance")
    print(tab.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    if "truth" in g:
        z = targets.z_scores(g)
        print(f"z = (estimate - truth in the fit's gauge) / sd over {z.size} values: mean {z.mean():+.3f}, "
              f"sd {z.std():.3f}")
    if args.csv:
        io.write_csv(args.csv, tab)
        logger.info(f"wrote {args.csv}")


def add_cli(sub):
    s = options.command_parser(sub, "targets", fit="required", description=
                               "Print each target star's reconstructed reference-epoch position and proper "
                               "motion with its posterior sd (the target's own noise plus the frame's "
                               "uncertainty), from the targets group of a fit file ('diffastro solve' of a "
                               "simulation with targets: card section [targets]).")
    s.add_argument("--csv", default=None, help="also write the table to this CSV file")
    s.set_defaults(func=cmd_targets)
