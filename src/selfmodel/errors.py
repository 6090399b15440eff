"""User-facing errors.

Every problem a user can cause (bad input, a missing file, an output folder that exists)
raises :class:`SelfModelError`. The CLI prints its message as one line and exits non-zero;
the Python API lets it propagate so callers can catch it.
"""

from __future__ import annotations


class SelfModelError(Exception):
    """A problem with the user's input or environment, explained in one line."""

    exit_code: int = 2

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))
