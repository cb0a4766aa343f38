"""Atomic files: written under a hidden temporary name beside the target, renamed into place at the end.

A reader never sees half a file, an error midway leaves the target as it was, and the temporary
name is created exclusively (``mkstemp``), so it can never be a file of the user's.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_file", "write_bytes_atomic", "write_text_atomic", "umask", "file_mode", "folder_mode",
           "PART_MARK"]

#: What every temporary name endo3d makes contains (files and staging folders alike).
PART_MARK = ".endo3d-part-"


def _read_umask() -> int:
    """The process's umask, read without changing it (Linux reports it in /proc), else by setting it back."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def umask() -> int:
    """The user's umask (e.g. ``0o022``): the permissions endo3d's outputs follow."""
    return _read_umask()


def file_mode() -> int:
    """Mode of a new file under the user's umask (``0o644`` under the usual ``0o022``)."""
    return 0o666 & ~umask()


def folder_mode() -> int:
    """Mode of a new folder under the user's umask (``0o755`` under the usual ``0o022``)."""
    return 0o777 & ~umask()


def is_part_name(name: str) -> bool:
    """True for the temporary names endo3d makes (``.NAME.endo3d-part-XXXX`` and ``.endo3d-part-XXXX``)."""
    return name.startswith(".") and re.search(re.escape(PART_MARK) + r"[A-Za-z0-9_]+$", name) is not None


@contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block ends without error it replaces ``path``.

    The temporary file is created exclusively, with the mode a new file gets under the user's
    umask; on any error it is removed and ``path`` is untouched.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_file(d / "a.txt") as tmp:
    ...     _ = tmp.write_text("hello")
    >>> (d / "a.txt").read_text(), sorted(p.name for p in d.iterdir())
    ('hello', ['a.txt'])
    """
    path = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.name[:80]}{PART_MARK}", dir=path.parent)
    tmp = Path(name)
    try:
        os.close(fd)
        os.chmod(tmp, file_mode())
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_file`)."""
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically (see :func:`atomic_file`)."""
    return write_bytes_atomic(path, text.encode("utf-8"))
