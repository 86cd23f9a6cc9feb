"""``diffastro sweep``."""

from __future__ import annotations

import logging
import time

from diffastro_bayes.cli import options

logger = logging.getLogger(__name__)

# --- command line ---------------------------------------------------------------------------------


def cmd_sweep(args):
    from diffastro_bayes import cards, io
    from diffastro_bayes.analysis.sweep import (
        dask_client,
        parse_seeds,
        sweep_map,
    )
    from diffastro_bayes.errors import SweepError
    from diffastro_bayes.infer import fit

    if args.workers is not None and args.workers < 1:
        raise SweepError("--workers must be at least 1")
    local = [o for o, given in (("--workers", args.workers is not None), ("--processes", args.processes)) if given]
    if local and (args.scheduler or not args.dask):
        raise SweepError(f"{' and '.join(local)} set up a Dask LocalCluster: use with --dask, not "
                         + ("with --scheduler (a running cluster)" if args.scheduler else "without it"))
    if args.input:
        io.check_outputs({"--out": args.out}, [args.input, *options.card_inputs(args.card)])
        sim = io.read_tree(args.input, kinds=("simulation",), command="sweep --input")
        card = cards.load_card(args.card, args.set) if args.card else cards.override(fit.recorded_card(sim), args.set)
    else:
        sim = None
        card = cards.load_card(args.card, args.set)
        io.check_outputs({"--out": args.out}, options.card_inputs(args.card, card))
    seeds = parse_seeds(args.seeds) if args.seeds else None
    grid = cards.parse_grids(args.prior, "--prior") if args.prior else None
    t0 = time.perf_counter()
    if args.dask or args.scheduler:
        with dask_client(args.scheduler, args.workers, args.processes) as client:
            logger.info(f"dask: {len(client.scheduler_info().get('workers', {}))} workers at {client.scheduler.address}")
            tree = sweep_map(card, seeds, grid, client=client, progress=not args.quiet, base_seed=args.base_seed,
                             sim=sim, n_iter=args.n_iter, batch_size=args.batch_size)
    else:
        tree = sweep_map(card, seeds, grid, progress=not args.quiet, base_seed=args.base_seed, sim=sim,
                         n_iter=args.n_iter, batch_size=args.batch_size)
    io.write_tree(tree, args.out)
    m = tree["members"]
    n, conv = tree.attrs["n_members"], int(m["converged"].sum())
    print(f"sweep of {n} members ({tree.attrs['varies']}) in {time.perf_counter() - t0:.1f} s, "  # the result
          f"{tree.attrs['n_iter']} Gauss-Newton steps each: {conv}/{n} converged (largest last step "
          f"{float(m['last_step_uas'].max()):.2g} µas); normalised residual std AL "
          f"{float(m['resid_std_eta'].mean()):.3f}, AC {float(m['resid_std_zeta'].mean()):.3f} (mean) -> {args.out}")


def add_cli(subparsers):
    s = options.command_parser(subparsers, "sweep",
        description="Solve many noise realisations (--seeds) and/or prior settings (--prior) of one scenario "
                    "with one jitted, vmapped MAP + Laplace solve, in this process or on a Dask cluster "
                    "(--dask: a LocalCluster; --scheduler ADDRESS: a running one). The catalogue, calibration "
                    "and observation layout come from the base simulation (--base-seed) or --input; seeds vary "
                    "the noise only. Writes one DataTree with dimension 'sweep'.",
        epilog="Examples: diffastro sweep full_g13 --seeds 0:20 --out sweep.nc; "
               "diffastro sweep --seeds 0:100 --prior priors.pm.scale=10,47,100 --dask --out sens.nc")
    s.add_argument("card", nargs="?", default=None, help="model card (default: the default card, or the card "
                   "recorded in --input)")
    options.add_set_option(s)
    s.add_argument("--seeds", default=None, metavar="START:STOP[:STEP]|S1,S2,...",
                   help="noise seeds, e.g. 0:20 (default: the base observations only)")
    s.add_argument("--prior", action="append", metavar="priors.BLOCK.FIELD=V1,V2,...",
                   help="prior values to sweep (repeatable: outer product), e.g. priors.pm.scale=10,47,100")
    s.add_argument("--base-seed", type=options.seed, default=0, help="seed of the base simulation (default 0)")
    s.add_argument("--input", default=None, help="base observation file instead of simulating the card")
    s.add_argument("--n-iter", type=options.positive_int, default=None, help="Gauss-Newton steps per member (default: 8, or "
                   "solver.max_iter for Student-t/Laplace terms)")
    s.add_argument("--batch-size", type=options.positive_int, default=None, help="members per vmapped batch / Dask task")
    s.add_argument("--dask", action="store_true", help="run the batches on a Dask LocalCluster")
    s.add_argument("--scheduler", default=None, metavar="ADDRESS", help="Dask scheduler address (implies --dask)")
    s.add_argument("--workers", type=int, default=None, help="LocalCluster workers (default: CPUs, at most 4)")
    s.add_argument("--processes", action="store_true", help="LocalCluster workers as processes (default: threads)")
    s.add_argument("--out", required=True, help="output sweep file (.nc)")
    s.set_defaults(func=cmd_sweep)
