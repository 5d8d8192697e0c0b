"""The exceptions seqlap raises.

Every error a user can cause is an :class:`InputError` (also a ``ValueError``) whose
message names the file or argument, what is wrong and how to fix it.  Solver
failures that a caller asked to be raised are :class:`SolverError`, carrying the
status and the solver statistics.
"""

from __future__ import annotations

from typing import Any


class SeqlapError(Exception):
    """Base class of every exception raised on purpose by seqlap."""


class InputError(SeqlapError, ValueError):
    """Bad input: a file, a field of it, an option or an argument.

    The message names where the problem is (file, line or key), what is wrong and
    what to do about it.
    """


class SolverError(SeqlapError):
    """A solver did not reach an acceptable solution.

    Attributes:
        status: canonical status string (``infeasible``, ``max_iterations``, ``failed``).
        stats: solver statistics (iterations, timings, residuals) as a plain dict.
    """

    def __init__(self, message: str, status: str, stats: dict[str, Any] | None = None):
        super().__init__(message)
        self.status = status
        self.stats = dict(stats or {})
