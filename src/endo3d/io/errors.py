"""Errors about input files: one clear line naming the file and, where it applies, the field."""

from __future__ import annotations

from pydantic import ValidationError


class InputError(ValueError):
    """Bad input (missing, unreadable, wrong size, out of range): the message names the file or field."""


def format_validation_error(err: ValidationError, source: str) -> str:
    """One line from a pydantic error: ``source: field.path: message (and N more)``."""
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"]) or "(root)"
    msg = first["msg"].removeprefix("Value error, ")
    extra = f" (and {err.error_count() - 1} more problems)" if err.error_count() > 1 else ""
    return f"{source}: {loc}: {msg}{extra}"
