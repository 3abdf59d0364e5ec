"""Errors that name what is wrong with the user's input.

``InputError`` is raised for malformed files and arguments (corrupt image, missing
camera, malformed rig, NaN, wrong size). The CLI turns it into a one-line message
and exit code 2. Programming errors (wrong array shapes passed to the library)
raise ``ValueError`` instead.

``InputWarning`` (a ``warnings`` category) is for input that is accepted after a
correction the user should know of, such as a rig rotation printed with rounding
and projected to the nearest rotation. The CLI prints it as one line.
"""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad user input, naming the file and the field where they are known."""

    def __init__(self, message: str, *, path: str | Path | None = None, field: str | None = None):
        self.path = None if path is None else str(path)
        self.field = field
        self.reason = message
        where = []
        if self.path is not None:
            where.append(self.path)
        if field is not None:
            where.append(f"field '{field}'")
        prefix = ": ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class InputWarning(UserWarning):
    """Input accepted after a correction (the message names the file and the field)."""
