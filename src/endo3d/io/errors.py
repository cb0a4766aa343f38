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


def read_json_object(path, error: type[InputError] = InputError, missing_hint: str = "") -> dict:
    """Read a JSON file that must hold an object; ``error`` (an InputError type) names the file on failure."""
    import json
    from pathlib import Path

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: no such file{f' ({missing_hint})' if missing_hint else ''}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a folder, not a JSON file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise error(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise error(f"{path}: must hold a JSON object")
    return data
