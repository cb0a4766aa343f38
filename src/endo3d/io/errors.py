"""Errors about input files: one clear line naming the file and, where it applies, the field."""

from __future__ import annotations

import re

from pydantic import ValidationError

_FIELD_PREFIX = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*): (.*)$", re.S)


class InputError(ValueError):
    """Bad input (missing, unreadable, wrong size, out of range): the message names the file or field."""


def format_validation_error(err: ValidationError, source: str) -> str:
    """One line from a pydantic error: ``source: field.path: message (and N more)``."""
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"]) or "(root)"
    msg = first["msg"].removeprefix("Value error, ")
    m = _FIELD_PREFIX.match(msg)
    if m:  # a model-level check that names its field: attach it to the location
        loc = f"{loc}.{m.group(1)}" if loc != "(root)" else m.group(1)
        msg = m.group(2)
    extra = f" (and {err.error_count() - 1} more problems)" if err.error_count() > 1 else ""
    return f"{source}: {loc}: {msg}{extra}"
