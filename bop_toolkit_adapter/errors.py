"""Errors that are reported to the user as one readable line (no traceback)."""


class BopInputError(ValueError):
    """Bad or missing input; the message names the file, line or field."""

    def __init__(self, message: str, path=None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line
