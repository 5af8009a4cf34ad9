"""Errors reported to the user as one readable line (no traceback).

The error type lives in the method core (``bop_oneviewall.errors``) so that the core never imports
this adapter; it is re-exported here for the adapter's modules and for users.
"""

from bop_oneviewall.errors import BopInputError

__all__ = ["BopInputError"]
