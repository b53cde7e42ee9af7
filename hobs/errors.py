"""The exceptions hobs raises on purpose; the CLI turns each into one line and exit status 2."""

from __future__ import annotations


class HobsError(Exception):
    """Base class of every error hobs reports to the user without a traceback."""


class ConfigError(HobsError, ValueError):
    """A configuration that cannot be used: ``field`` names where, ``reason`` says why.

    Positions in ``field`` count from 1, like the agents' labels in the paper:
    ``agents[2].K`` is agent 2's gain and ``system.A[3][1]`` row 3, column 1 of A.
    """

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


class RecordingError(HobsError):
    """A recording that cannot be read back: ``path`` names the file, ``reason`` says why."""

    def __init__(self, path: object, reason: str) -> None:
        super().__init__(f"{path}: not a readable recording ({reason})")
        self.path = path
        self.reason = reason
