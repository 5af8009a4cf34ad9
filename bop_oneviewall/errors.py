"""Errors reported to the user as one readable line (no traceback).

The method core raises these; ``bop_toolkit_adapter.errors`` re-exports them so that the BOP
adapter and the core share one error type.
"""

from __future__ import annotations

import os


class BopInputError(ValueError):
    """Bad or missing input; the message names the file, line or field.

    Example:
        >>> str(BopInputError("bad score", path="m_lmo-test.csv", line=3))
        'm_lmo-test.csv:3: bad score'
    """

    def __init__(self, message: str, path: str | os.PathLike | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line
