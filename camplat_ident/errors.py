"""Errors raised by camplat_ident.

Every error the library raises on purpose derives from :class:`CamplatError`, so a caller (the
CLI in particular) can catch the project's own errors and let real bugs surface.
"""

from __future__ import annotations


class CamplatError(Exception):
    """Root of all errors raised by camplat_ident."""


class OptionError(CamplatError, ValueError):
    """An option or parameter record was given an invalid value.

    The message names the option and the offending value.
    """


class DataError(CamplatError, ValueError):
    """Input data (arrays, logs) cannot be used as given."""
