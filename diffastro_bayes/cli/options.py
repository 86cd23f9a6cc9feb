"""Option types and the checks every command makes before any work.

The ``type=`` functions refuse impossible values at parse time (argparse prints the
usage line and ``diffastro CMD: error: argument --seed: ...``, exit status 2).  The
check functions run at the top of every ``cmd_*`` function, before a big input is
read or anything is simulated or solved: every output path must be writable and none
may be one of the command's inputs (the card file, the catalogue it names, the input
files), compared by resolved path and inode (:mod:`diffastro_bayes.io.atomic`).

This module imports nothing of the package at import time (``diffastro --help`` loads
no layer below ``cli``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

SEED_MAX = 2**32 - 1
"""The largest seed: seeds feed 32-bit generator keys (JAX PRNG keys, numpy seed
sequences mixed into uint32 words); a larger one overflows after the simulation."""


def seed(text: str) -> int:
    """``--seed``/``--base-seed``: an integer in 0..2**32-1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a seed must be an integer in 0..{SEED_MAX}, got {text!r}") from None
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"a seed must be an integer in 0..{SEED_MAX}, got {value}")
    return value


def int_at_least(low: int, what: str = "an integer"):
    """An argparse type: an integer >= ``low``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected {what} >= {low}, got {value}")
        return value

    parse.__name__ = f"int_at_least_{low}"
    return parse


positive_int = int_at_least(1)
nonnegative_int = int_at_least(0)


def card_inputs(card_arg, card: dict | None = None) -> list[Path]:
    """The files a card brings in: the card file itself (not a shipped card's name) and
    the catalogue named by its ``scenario.catalogue``."""
    paths = []
    if card_arg is not None:
        from diffastro_bayes import cards, errors

        try:
            paths.append(cards.resolve_card_path(card_arg))
        except errors.CardError:  # loading the card reports it
            pass
    if card is not None and card.get("scenario", {}).get("catalogue"):
        paths.append(Path(card["scenario"]["catalogue"]))
    return paths


def add_set_option(parser, help: str = "override a card entry (repeatable)") -> None:
    """``--set KEY=VALUE`` (repeatable), parsed by ``cards.override`` / ``cards.load_card``."""
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help=help)


FIT_HELP = "fit file from 'diffastro solve' or 'diffastro run'"


def command_parser(sub, name: str, description: str, epilog: str | None = None, fit: str | None = None):
    """The sub-parser of command ``name``, with its one-line help from
    :data:`diffastro_bayes.cli.main.COMMANDS` and its ``description``; ``fit="required"``
    or ``"optional"`` adds the positional fit file (``fit``)."""
    from diffastro_bayes.cli.main import COMMANDS

    s = sub.add_parser(name, help=COMMANDS[name][1], description=description, epilog=epilog)
    if fit is not None:
        s.add_argument("fit", nargs="?" if fit == "optional" else None, default=None, help=FIT_HELP)
    return s
