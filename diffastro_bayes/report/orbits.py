"""The detection study of injected target orbits (:func:`analysis.orbit_study.detection_table`):
its figure, and ``python -m diffastro_bayes.report.orbits --out DIR`` (table and figure)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import pandas as pd

from diffastro_bayes.report.figures import plt, save_figure

logger = logging.getLogger(__name__)


def figure_detection(df: pd.DataFrame):
    """One panel per baseline: the 3-sigma threshold of the photocentre's semi-major axis
    against the target's G, a line per period (solid: with the frame's covariance; dotted:
    the target's own noise alone), and Table 1's white-noise expectation (grey)."""
    groups = list(df.groupby("n_transits"))
    fig, axes = plt.subplots(1, len(groups), figsize=(5.2 * len(groups), 4.2), constrained_layout=True, squeeze=False,
                             sharey=True)
    for ax, (_, g) in zip(axes[0], groups):
        for i, (p, gp) in enumerate(g.groupby("period_d")):
            gp = gp.sort_values("G")
            ax.plot(gp.G, gp.threshold_uas, "-o", color=f"C{i}", ms=4, label=f"P = {p:g} d")
            ax.plot(gp.G, gp.own_noise_uas, ":", color=f"C{i}", lw=1)
        w = g.drop_duplicates("G").sort_values("G")
        ax.plot(w.G, w.white_uas, "--", color="0.5", lw=1.5, label="3 sigma_AL sqrt(2/N_AL)")
        ax.set_yscale("log")
        ax.set(xlabel="target G [mag]", ylabel="3-sigma threshold of a [µas]",
               title=f"baseline {g.baseline_d.iloc[0]:.1f} d ({g.n_transits.iloc[0]} transits)")
        ax.legend(fontsize=7)
    return fig


def markdown_table(df: pd.DataFrame) -> str:
    """The README table: threshold [uas] per (baseline, G) row, a column per period."""
    piv = df.pivot_table(index=["baseline_d", "G"], columns="period_d", values="threshold_uas")
    extra = df.groupby(["baseline_d", "G"])[["sigma_al_uas", "white_uas", "frame_adds_pct"]].agg(
        {"sigma_al_uas": "first", "white_uas": "first", "frame_adds_pct": "max"})
    head = ["baseline [d]", "G", *[f"P = {p:g} d" for p in piv.columns], "sigma_AL (Table 1)",
            "3 sigma_AL sqrt(2/N_AL)", "frame adds (max)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (b, gm), row in piv.iterrows():
        e = extra.loc[(b, gm)]
        lines.append(f"| {b:g} | {gm:g} | " + " | ".join(f"{v:.0f}" for v in row.values) +
                     f" | {e.sigma_al_uas:.0f} | {e.white_uas:.0f} | {e.frame_adds_pct:.1f} % |")
    return "\n".join(lines)


def frame_table(df: pd.DataFrame) -> str:
    """What the frame adds: the threshold with the frame's covariance over the target's
    own (Table 1) noise alone, ``100 (with / own - 1)`` [%], per (baseline, G) row and period."""
    piv = df.pivot_table(index=["baseline_d", "G"], columns="period_d", values="frame_adds_pct")
    head = ["baseline [d]", "G", *[f"P = {p:g} d" for p in piv.columns]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (b, gm), row in piv.iterrows():
        lines.append(f"| {b:g} | {gm:g} | " + " | ".join(f"{v:.2f} %" for v in row.values) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from diffastro_bayes import cards
    from diffastro_bayes.analysis import orbit_study
    from diffastro_bayes.errors import DiffastroError
    from diffastro_bayes.io.atomic import make_output_dir, write_csv, write_text

    ap = argparse.ArgumentParser(prog="python -m diffastro_bayes.report.orbits",
                                 description="detection thresholds of target orbits (table and figure)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--transits", type=int, nargs="+", default=[8], help="baselines as scan.n_transits (8 = 1 day)")
    ap.add_argument("--seed", type=int, default=1, help="random seed of the simulated field (default: %(default)s)")
    args = ap.parse_args(argv)
    if min(args.transits) < 2:
        ap.error("--transits: every baseline needs at least 2 transits")
    logging.basicConfig(format="%(message)s")
    logging.getLogger("diffastro_bayes").setLevel(logging.INFO)
    try:
        out = make_output_dir(args.out)
        df = orbit_study.detection_table(cards.default_card(), baselines_transits=tuple(args.transits),
                                         seed=args.seed)
    except DiffastroError as err:  # a user mistake: one line, no traceback (as the diffastro CLI)
        ap.exit(2, f"{ap.prog}: error: {err}\n")
    write_csv(Path(out) / "orbit_detection.csv", df)
    md = markdown_table(df) + "\n\nWhat the frame adds to the threshold (with the frame / own noise alone - 1):\n\n" + \
        frame_table(df)
    write_text(Path(out) / "orbit_detection.md", md + "\n")
    save_figure(figure_detection(df), Path(out) / "fig_orbit_detection.png")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
