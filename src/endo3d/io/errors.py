"""Errors about input files: one clear line naming the file and, where it applies, the field.

A field is written as a path into the file's JSON: dots for nested keys, brackets for list items
(``objects[0].normal``, ``image_size[1]``); a message reads ``FILE: field 'PATH': what is wrong``.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
from pydantic import ValidationError

#: A check's message that starts by naming its field ("normal: must be ...").
_FIELD_PREFIX = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*): (.*)$", re.DOTALL)
_IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
#: How many problems a message spells out; the rest are counted.
MAX_PROBLEMS = 3
#: Longest text of one problem (a check may quote a long input back).
MAX_PROBLEM_CHARS = 300
#: The largest magnitude of a number in an input file: beyond it a float no longer holds every
#: integer (2^53 is 9.0e15), and products of a few such numbers approach the float range.
MAX_NUMBER = 1e15


class InputError(ValueError):
    """Bad input (missing, unreadable, wrong size, out of range): the message names the file or field."""


def field_path(parts) -> str:
    """A field's path as it reads in the JSON: ``objects[0].normal``; keys that are not names are quoted.

    Examples
    --------
    >>> field_path(("stripes", 0, "surface", "normal")), field_path(("quality", "a b")), field_path(())
    ('stripes[0].surface.normal', 'quality["a b"]', '')
    """
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        elif _IDENTIFIER.match(p):
            out += f".{p}" if out else p
        else:
            out += f"[{json.dumps(p)}]"
    return out


def join_field(path: str, name: str) -> str:
    """``path`` extended by a field ``name`` (itself possibly dotted)."""
    return f"{path}.{name}" if path else name


def field_problem(path: str, msg: str) -> str:
    """``field 'PATH': msg``, with a leading field name in ``msg`` moved into the path.

    A model-wide check names the field it is about at the start of its message; that field belongs
    to the path, not to the text.

    Examples
    --------
    >>> field_problem("objects[0]", "normal: must be a non-zero vector")
    "field 'objects[0].normal': must be a non-zero vector"
    >>> field_problem("", "the grid is empty")
    'the grid is empty'
    """
    path, msg = _attach(path, msg)
    msg = _one_line(msg)
    return f"field '{path}': {msg}" if path else msg


def _attach(path: str, msg: str) -> tuple[str, str]:
    """(path, msg) with the field named at the start of ``msg`` moved to the end of ``path``."""
    m = _FIELD_PREFIX.match(msg)
    return (join_field(path, m.group(1)), m.group(2)) if m else (path, msg)


def field_error(source: str, path: str, msg: str) -> str:
    """The one-line message ``source: field 'PATH': msg`` (see :func:`field_problem`)."""
    return f"{source}: {field_problem(path, msg)}"


def _one_line(msg: str) -> str:
    msg = " ".join(msg.split())
    return msg if len(msg) <= MAX_PROBLEM_CHARS else msg[:MAX_PROBLEM_CHARS - 3] + "..."


_REPHRASE = ((re.compile(r"^Field required"), "missing"),
             (re.compile(r"^Extra inputs are not permitted"), "not a known field (remove it or check its spelling)"),
             (re.compile(r"^Input should be a valid dictionary( or (object to extract fields from|instance of \w+))?"),
              "must be a JSON object"),
             (re.compile(r"^Input should be a valid (list|tuple)"), "must be a JSON list"),
             (re.compile(r"^\w+ should have at (least|most) (\d+ items?) after validation, not (\d+)"),
              r"must have at \1 \2, got \3"),
             # a union told apart by a field ("type"): that field is the one to fix
             (re.compile(r"^Input tag (.*) found using '(\w+)' does not match any of the expected tags: (.*)$",
                         re.DOTALL), r"\2: must be one of \3, got \1"),
             (re.compile(r"^Unable to extract tag using discriminator '(\w+)'"), r"\1: missing"),
             (re.compile(r"^Input should be "), "must be "))


def _readable(msg: str) -> str:
    """pydantic's wording made to read as the rest of endo3d's messages."""
    msg = msg.removeprefix("Value error, ").removeprefix("Assertion failed, ")
    for old, new in _REPHRASE:
        msg, n = old.subn(new, msg, count=1)
        if n:
            break
    return msg


def _loc_in_data(loc: tuple, data, missing: bool) -> tuple:
    """The parts of a pydantic location that are places in ``data``, without the union members' tags.

    pydantic puts the member of a union it tried into the location (``primitives.0.plane.normal``);
    that tag is not in the file. Walking the data tells a key of the file from a tag.
    """
    out, node = [], data
    for k, part in enumerate(loc):
        last = k == len(loc) - 1
        if ((isinstance(node, dict) and isinstance(part, str) and part in node)
                or (isinstance(node, (list, tuple)) and isinstance(part, int) and 0 <= part < len(node))):
            out.append(part)
            node = node[part]
        elif isinstance(part, int) or (last and missing):
            out.append(part)  # a missing key or item: a place in the file all the same
            node = None
        # otherwise a union member's tag: not part of the file's path
    return tuple(out)


def format_validation_error(err: ValidationError, source: str, data=None) -> str:
    """One line from a pydantic error: ``source: field 'a.b[0]': problem; ...; and N more problems``.

    Parameters
    ----------
    err : ValidationError
    source : str
        The file (or what stands for it) the message names first.
    data : dict, optional
        The validated input: with it, the union members' tags that pydantic puts into a field's
        location are left out of the path (it then reads as the file does).

    Examples
    --------
    >>> from pydantic import BaseModel
    >>> class M(BaseModel):
    ...     size: tuple[int, int]
    ...     name: str
    >>> try:
    ...     M.model_validate({"size": [3]})
    ... except ValidationError as e:
    ...     print(format_validation_error(e, "m.json", {"size": [3]}))
    m.json: field 'size[1]': missing; field 'name': missing
    """
    problems: dict[str, list[str]] = {}  # path -> messages (a union's members report the same place)
    errors = err.errors()
    locs = [tuple(e["loc"]) for e in errors]
    for e in errors:
        loc = tuple(e["loc"])
        if e["type"] in ("too_short", "too_long") and any(o[:len(loc)] == loc and len(o) > len(loc) for o in locs):
            continue  # a list is short only because an item of it failed: that item is the problem
        if data is not None:
            loc = _loc_in_data(loc, data, e["type"] == "missing")
        path, msg = _attach(field_path(loc), _readable(e["msg"]))  # a model-wide check names its field
        msgs = problems.setdefault(path, [])
        if msg not in msgs:
            msgs.append(msg)
    texts = [f"field '{path}': {_one_line(_joined(msgs))}" if path else _one_line(_joined(msgs))
             for path, msgs in problems.items()]
    shown = texts[:MAX_PROBLEMS]
    rest = len(texts) - len(shown)
    if rest:
        shown.append(f"and {rest} more problem{'s' if rest > 1 else ''}")
    return f"{source}: {'; '.join(shown)}"


def _joined(msgs: list[str]) -> str:
    """Several members' complaints about one field: ``must be a valid number, a valid string or ...``."""
    if len(msgs) == 1:
        return msgs[0]
    if all(m.startswith("must be ") for m in msgs):
        alts = [m.removeprefix("must be ") for m in msgs]
        return "must be " + ", ".join(alts[:-1]) + " or " + alts[-1]
    return " or ".join(msgs)


def _bad_number(data) -> tuple[tuple, str] | None:
    """The first number in a JSON value that no endo3d file may hold, as (location, what is wrong)."""
    stack = [((), data)]
    while stack:  # iterative: a deeply nested file must not exhaust the recursion limit
        loc, node = stack.pop()
        if isinstance(node, (int, float)) and not isinstance(node, bool):
            if isinstance(node, float) and math.isnan(node):
                return loc, "must be a finite number, got NaN"
            if isinstance(node, float) and math.isinf(node):
                return loc, "must be a finite number, got an infinite number (or one beyond 1.8e308)"
            if abs(node) > MAX_NUMBER:
                return loc, f"must be within -{MAX_NUMBER:.0e} to {MAX_NUMBER:.0e}, got {_number_text(node)}"
        elif isinstance(node, dict):
            stack.extend(((*loc, k), v) for k, v in reversed(node.items()))
        elif isinstance(node, (list, tuple)):
            stack.extend(((*loc, i), v) for i, v in reversed(list(enumerate(node))))
    return None


def _number_text(x: int | float) -> str:
    if isinstance(x, float):
        return f"{x:.3g}"
    digits = len(str(abs(x)))  # JSON's integers have at most 4300 digits: str() takes them
    return str(x) if digits <= 20 else f"an integer of {digits} digits"


def _check_numbers(source, data, error: type[InputError]) -> None:
    bad = _bad_number(data)
    if bad is not None:
        raise error(field_error(str(source), field_path(bad[0]), bad[1]))


def _parse(path: Path, text: str, error: type[InputError]):
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise error(f"{path}: not valid JSON ({err})") from None
    except RecursionError:
        raise error(f"{path}: not valid JSON (nested too deeply)") from None
    except ValueError as err:  # an integer of more digits than Python converts
        raise error(f"{path}: not valid JSON ({_one_line(str(err).split(';')[0])})") from None


def check_file_version(v: int, expected: int, kind: str) -> int:
    """``v`` if it is the file version this endo3d reads, else a ValueError for a pydantic validator.

    >>> check_file_version(1, 1, "scene")
    1
    """
    if v != expected:
        raise ValueError(f"unsupported {kind} file version {v}, this endo3d reads version {expected}")
    return v


def validate_file_model(model_cls, data: dict, source: str, error: type[InputError] = InputError):
    """``model_cls`` (a pydantic model) validated from ``data``, a file's parsed JSON; ``error`` naming
    the file and the fields on failure (:func:`format_validation_error`).

    Besides the model's own checks, every number of the result must be finite and within
    :data:`MAX_NUMBER`: pydantic reads strings such as ``"nan"`` or ``"1e300"`` as numbers, and the
    checks of a model would overflow on them. Those checks run with NumPy's floating-point warnings
    off; the number is named afterwards.
    """
    try:
        with np.errstate(all="ignore"):
            model = model_cls.model_validate(data)
    except ValidationError as err:
        raise error(format_validation_error(err, source, data)) from None
    except ArithmeticError as err:  # Python's own float arithmetic on such a number (x ** 2 of 1e300)
        raise error(f"{source}: a number is out of range ({err})") from None
    _check_numbers(source, model.model_dump(), error)
    return model


def read_json_object(path, error: type[InputError] = InputError, missing_hint: str = "") -> dict:
    """Read a JSON file that must hold an object; ``error`` (an InputError type) names the file on failure.

    NaN, infinite numbers and numbers beyond :data:`MAX_NUMBER` (which Python reads, though JSON has
    no NaN or infinity) are errors naming their field.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: no such file{f' ({missing_hint})' if missing_hint else ''}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a folder, not a JSON file") from None
    except UnicodeDecodeError as err:
        raise error(f"{path}: not valid JSON (not UTF-8 text: {err.reason} at byte {err.start})") from None
    except (OSError, ValueError) as err:  # unreadable, or a path the system refuses (too long, NUL)
        raise error(f"{path}: cannot read the file ({getattr(err, 'strerror', None) or err})") from None
    data = _parse(path, text, error)
    if not isinstance(data, dict):
        raise error(f"{path}: must hold a JSON object")
    _check_numbers(path, data, error)
    return data
