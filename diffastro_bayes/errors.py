"""Every error a user can cause, under one base class.

The command line catches :class:`DiffastroError` and prints its one-line message
(``diffastro COMMAND: error: ...``, exit status 2) without a traceback; anything else
is a bug and keeps its traceback.  Each class also derives from :class:`ValueError`,
so code that caught ``ValueError`` before keeps working.
"""

from __future__ import annotations


class DiffastroError(ValueError):
    """Base of every user error (one-line message)."""


class CardError(DiffastroError):
    """An invalid model card, with a one-line message naming the offending key."""


class SweepError(CardError):
    """An impossible sweep specification."""


class CatalogueError(DiffastroError):
    """A catalogue file or array set that cannot be used."""


class MagnitudeRangeError(DiffastroError):
    """A magnitude outside the tabulated noise model (G = 10..16)."""


class SimulationError(DiffastroError):
    """A scenario that cannot be simulated (no stars, stars off the field, ...)."""


class UnderdeterminedError(DiffastroError):
    """The data cannot determine a parameter block (too few stars or observations)."""


class FileFormatError(DiffastroError):
    """An input file that is not what the command needs."""


class FileKindError(FileFormatError):
    """A file of another kind than the command reads (a fit given for a simulation, ...)."""


class ReportError(FileFormatError):
    """A fit file that lacks what a report needs."""


class OutputError(DiffastroError):
    """An output that could not be written (nothing partial is left behind)."""


class ResourceError(DiffastroError):
    """A job that would need more memory than the machine has (the estimate is in the message)."""


class SBCError(DiffastroError):
    """A card for which the simulation-based calibration is not defined."""


class UsageError(DiffastroError):
    """Command-line options that contradict each other or do not apply."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM received during a write (the partial output was removed)."""

    def __init__(self, signum: int = 2):
        super().__init__(signum)
        self.signum = signum


USER_ERRORS = (DiffastroError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError,
               FileExistsError)
"""What the command line reports as a user's mistake (one line, exit status 2)."""
