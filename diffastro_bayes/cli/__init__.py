"""``diffastro``: the command line, one module per command group."""

from diffastro_bayes.cli.main import main  # noqa: F401
