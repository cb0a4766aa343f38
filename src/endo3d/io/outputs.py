"""Outputs that never cost a user a file.

Every command that writes checks its outputs before the work starts, writes them all or nothing,
and leaves a manifest (``endo3d-output.json``) in each output folder listing the files it wrote,
with their sizes and SHA-256 digests. The rules:

* an output folder must be new, empty, or an earlier output of the same command (recognised by
  its manifest); then only the files in that manifest are replaced or removed, and only while
  they are as endo3d wrote them. A file the user added there is kept; a folder holding anything
  else is refused, with a hint;
* an output file (``system.json``) must be new or a file of the same kind endo3d wrote;
* an output equal to, inside or containing an input is refused;
* the parent folder must exist and be writable; a file must not stand where a folder is meant;
* new files and folders get the permissions of the user's umask (0644 and 0755 under the usual
  0022), not the 0600/0700 of temporary files.

Each violation is an :class:`OutputError`: one line naming the path and what to do.

Examples
--------
>>> import tempfile, pathlib
>>> root = pathlib.Path(tempfile.mkdtemp())
>>> target = check_output_folder(root / "out", "reconstruct")
>>> with staged_output(target) as tmp:
...     _ = (tmp / "points.ply").write_text("ply")
>>> sorted(p.name for p in (root / "out").iterdir())
['endo3d-output.json', 'points.ply']
>>> _ = (root / "mine").mkdir(); _ = (root / "mine" / "thesis.docx").write_text("years of work")
>>> check_output_folder(root / "mine", "reconstruct")
Traceback (most recent call last):
...
endo3d.io.outputs.OutputError: ... folder is not empty and endo3d did not write it (it holds 'thesis.docx'); ...
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from endo3d import __version__
from endo3d.io.atomic import PART_MARK, folder_mode, is_part_name, write_text_atomic
from endo3d.io.errors import InputError

__all__ = ["MANIFEST_NAME", "OutputError", "OutputFolder", "Manifest", "check_output_folder",
           "check_output_file", "check_apart", "as_output_folder", "staged_output", "StreamedOutput", "claim_folder",
           "read_manifest", "json_kind_is"]

MANIFEST_NAME = "endo3d-output.json"
MANIFEST_KIND = "endo3d-output"
MANIFEST_VERSION = 1
_HASH_CHUNK = 1 << 20


class OutputError(InputError):
    """An output path endo3d refuses to write (the message names it and says what to do)."""


class FileEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")
    size: int = Field(ge=0)
    # None while a streamed output is being written: its size then is only what it was at that time
    sha256: str | None = None


class Manifest(BaseModel):
    """``endo3d-output.json``: what one command wrote into one folder."""

    model_config = ConfigDict(extra="forbid")
    kind: str = MANIFEST_KIND
    version: int = MANIFEST_VERSION
    command: str = Field(min_length=1)
    generator: str = ""
    complete: bool = True
    container: bool = False  # a work or cache folder: its entries carry manifests of their own
    files: dict[str, FileEntry] = {}
    folders: list[str] = []


@dataclass(frozen=True)
class OutputFolder:
    """An output folder that passed :func:`check_output_folder`.

    Attributes
    ----------
    path : Path
        As the user gave it.
    command : str
        The command that writes it (``reconstruct``, ``simulate``, ...).
    exists : bool
        The folder exists (empty, or an earlier output of ``command``).
    earlier : Manifest or None
        The earlier output's manifest: these files are replaced or removed, no others.
    """

    path: Path
    command: str
    exists: bool
    earlier: Manifest | None = None


# ----------------------------------------------------------------------------------------- checks
def _real(p: Path) -> Path:
    return Path(os.path.realpath(p))


def _within(a: Path, b: Path) -> bool:
    """``a`` equals ``b`` or lies inside it (real paths)."""
    return a == b or b in a.parents


def check_apart(out: str | Path, inputs: Iterable[str | Path], option: str = "--out") -> None:
    """OutputError when ``out`` is, lies inside, or contains one of ``inputs``.

    Examples
    --------
    >>> check_apart("/data/frames/out", ["/data/frames"])
    Traceback (most recent call last):
    ...
    endo3d.io.outputs.OutputError: /data/frames/out: the output (--out) is inside the input /data/frames; ...
    >>> check_apart("/data/out", ["/data/frames", "/data/system.json"])
    """
    o = _real(Path(out))
    for inp in inputs:
        if inp is None:
            continue
        i = _real(Path(inp))
        if o == i:
            why = "is the input itself"
        elif _within(o, i):
            why = f"is inside the input {inp}"
        elif _within(i, o):
            why = f"contains the input {inp}"
        else:
            continue
        raise OutputError(f"{out}: the output ({option}) {why}; write it somewhere else")


def _writable(folder: Path) -> bool:
    """New entries can be made in ``folder`` (by the effective user; a read-only disk says no)."""
    eff = os.access in os.supports_effective_ids
    return os.access(folder, os.W_OK | os.X_OK, effective_ids=eff)


def _check_parent(path: Path, option: str) -> None:
    parent = path.parent
    if not parent.exists():
        # the nearest existing ancestor tells a missing folder from a file in the way
        anc = parent
        while not anc.exists() and anc != anc.parent:
            anc = anc.parent
        if anc.exists() and not anc.is_dir():
            raise OutputError(f"{path}: {anc} is a file, not a folder ({option})")
        raise OutputError(f"{path}: its folder {parent} does not exist; create it first ({option})")
    if not parent.is_dir():
        raise OutputError(f"{path}: {parent} is a file, not a folder ({option})")
    if not _writable(parent):
        raise OutputError(f"{path}: cannot write in {parent} (permission denied or a read-only disk) ({option})")


def read_manifest(folder: str | Path) -> Manifest | None:
    """The manifest of an output folder, None when it has none.

    Raises
    ------
    OutputError
        The manifest is there but damaged (then the folder is not recognised as endo3d's).
    """
    p = Path(folder) / MANIFEST_NAME
    if not p.is_file() or p.is_symlink():
        return None
    try:
        m = Manifest.model_validate(json.loads(p.read_text(encoding="utf-8")))
    except (OSError, ValueError, ValidationError) as err:  # JSONDecodeError and UnicodeError are ValueErrors
        raise OutputError(f"{folder}: its {MANIFEST_NAME} is damaged ({type(err).__name__}); "
                          "endo3d cannot tell its own files there; choose another folder") from None
    if m.kind != MANIFEST_KIND or m.version != MANIFEST_VERSION:
        raise OutputError(f"{folder}: its {MANIFEST_NAME} is of another kind or version; choose another folder")
    return m


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _unchanged(path: Path, entry: FileEntry) -> bool:
    """The file is still what endo3d wrote: a regular file of the recorded size and digest (without a
    digest, a file of a streamed output that did not finish: a regular file, of any size)."""
    if path.is_symlink() or not path.is_file():
        return False
    if entry.sha256 is None:
        return True
    return path.stat().st_size == entry.size and file_digest(path) == entry.sha256


def _verify_earlier(folder: Path, m: Manifest) -> None:
    """OutputError when a file of the earlier output was changed or replaced by someone else."""
    for rel, entry in m.files.items():
        p = folder / rel
        if not _safe_rel(rel):
            raise OutputError(f"{folder}: its {MANIFEST_NAME} lists {rel!r}, outside the folder; choose another folder")
        if os.path.lexists(p) and not _unchanged(p, entry):
            raise OutputError(f"{p}: changed since endo3d wrote it, so it is not replaced; "
                              "move it away or choose another folder")


def _safe_rel(rel: str) -> bool:
    parts = Path(rel).parts
    return bool(parts) and not Path(rel).is_absolute() and ".." not in parts


def _foreign_entries(folder: Path) -> list[str]:
    return sorted(e.name for e in folder.iterdir() if not is_part_name(e.name))


def check_output_folder(path: str | Path, command: str, *, inputs: Iterable[str | Path] = (),
                        overwrite: bool = False, needs_overwrite: bool = False,
                        option: str = "--out") -> OutputFolder:
    """Check an output folder before any work: OutputError (one line) for every reason not to write it.

    Parameters
    ----------
    path : path of the folder
    command : str
        The writing command; an earlier output of another command is refused.
    inputs : paths
        The command's inputs: the output must not be, lie in, or contain one.
    overwrite : bool
        The user's ``--overwrite``.
    needs_overwrite : bool
        An earlier output is replaced only with ``overwrite`` (capture sets, pattern folders,
        recordings: slow or impossible to make again); else it is replaced without asking.
    option : str
        The option that named the folder, for the messages.

    Returns
    -------
    OutputFolder
    """
    path = Path(path)
    check_apart(path, inputs, option)
    if os.path.lexists(path) and not path.is_dir():
        raise OutputError(f"{path}: exists and is a file, not a folder ({option} names a folder)")
    if not path.exists():
        _check_parent(path, option)
        return OutputFolder(path, command, exists=False)
    if not _writable(path):
        raise OutputError(f"{path}: cannot write in this folder (permission denied or a read-only disk)")
    m = read_manifest(path)
    if m is None:
        foreign = _foreign_entries(path)
        if foreign:
            shown = ", ".join(repr(n) for n in foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
            raise OutputError(f"{path}: folder is not empty and endo3d did not write it (it holds {shown}); "
                              f"choose a new or empty folder ({option}); --overwrite replaces only endo3d's own "
                              "outputs, never other files")
        return OutputFolder(path, command, exists=True)
    if m.command != command or m.container:
        what = "work folder" if m.container else "output"
        raise OutputError(f"{path}: holds the {what} of `endo3d {m.command}`, not of `endo3d {command}`; "
                          f"choose another folder ({option})")
    if needs_overwrite and not overwrite:
        raise OutputError(f"{path}: holds an earlier `endo3d {command}` output; add --overwrite to replace it "
                          "(only the files endo3d wrote there are replaced) or choose another folder")
    _verify_earlier(path, m)
    return OutputFolder(path, command, exists=True, earlier=m)


def as_output_folder(out: str | Path | OutputFolder, command: str, **checks) -> OutputFolder:
    """``out`` itself when already checked, else :func:`check_output_folder` (``checks``: its keywords)."""
    if isinstance(out, OutputFolder):
        return out
    return check_output_folder(out, command, **checks)


def json_kind_is(*kinds: str) -> Callable[[Path], bool]:
    """A test for :func:`check_output_file`: the file is a JSON object whose ``kind`` is one of ``kinds``."""
    def owned(p: Path) -> bool:
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return False
        return isinstance(data, dict) and data.get("kind") in kinds
    return owned


def check_output_file(path: str | Path, what: str, owned: Callable[[Path], bool], *,
                      inputs: Iterable[str | Path] = (), option: str = "-o") -> Path:
    """Check an output file before any work: new, or a file of this kind that endo3d wrote.

    Parameters
    ----------
    path : path of the file
    what : str
        What the file is, for the messages (``an endo3d calibration``).
    owned : callable(Path) -> bool
        True when an existing file is one endo3d wrote (e.g. :func:`json_kind_is`).
    inputs : paths
        The output must not be, lie in, or contain one.
    option : str
        The option that named it.
    """
    path = Path(path)
    check_apart(path, inputs, option)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; {option} names a file")
    _check_parent(path, option)
    if os.path.lexists(path):
        if path.is_symlink() or not path.is_file() or not owned(path):
            raise OutputError(f"{path}: exists and is not {what}; endo3d replaces only its own files, "
                              f"so choose another name ({option})")
    return path


# ---------------------------------------------------------------------------------------- writing
def _walk(root: Path) -> tuple[list[str], list[str]]:
    """(files, folders) under ``root``, relative POSIX paths, folders before their contents."""
    files, folders = [], []
    for dirpath, dirnames, filenames in os.walk(root):
        d = Path(dirpath)
        dirnames.sort()
        for n in dirnames:
            folders.append((d / n).relative_to(root).as_posix())
        for n in sorted(filenames):
            files.append((d / n).relative_to(root).as_posix())
    return files, folders


def _manifest_of(root: Path, command: str, exclude: str = MANIFEST_NAME) -> Manifest:
    files, folders = _walk(root)
    entries = {rel: FileEntry(size=(root / rel).stat().st_size, sha256=file_digest(root / rel))
               for rel in files if rel != exclude}
    return Manifest(command=command, generator=f"endo3d {__version__} {command}", files=entries, folders=folders)


def _write_manifest(folder: Path, m: Manifest) -> None:
    write_text_atomic(folder / MANIFEST_NAME, m.model_dump_json(indent=1) + "\n")


def _collisions(out: Path, files: list[str], earlier: Manifest | None) -> list[str]:
    """New files whose place holds something endo3d did not write (or a file where a folder goes)."""
    ours = set(earlier.files) if earlier is not None else set()
    bad = []
    for rel in files:
        parts = Path(rel).parts
        for k in range(1, len(parts)):
            q = out.joinpath(*parts[:k])
            if os.path.lexists(q) and (q.is_symlink() or not q.is_dir()):
                bad.append(Path(*parts[:k]).as_posix())
                break
        else:
            if os.path.lexists(out / rel) and rel not in ours and rel != MANIFEST_NAME:
                bad.append(rel)
    return bad


def _remove_earlier(out: Path, earlier: Manifest, keep: set[str], keep_folders: set[str]) -> None:
    """Remove the earlier output's files that the new one does not replace, then its emptied folders."""
    for rel, entry in earlier.files.items():
        p = out / rel
        if rel not in keep and _safe_rel(rel) and _unchanged(p, FileEntry(size=0)):
            p.unlink()
    for rel in sorted(earlier.folders, key=lambda r: -len(Path(r).parts)):
        p = out / rel
        if rel not in keep_folders and _safe_rel(rel) and p.is_dir() and not p.is_symlink():
            try:
                p.rmdir()  # only when empty: a user's file inside keeps it
            except OSError:
                pass


@contextmanager
def staged_output(target: OutputFolder) -> Iterator[Path]:
    """Yield an empty staging folder; when the block ends without error its files become the output.

    A new output folder is staged beside it and renamed into place; an existing one (empty, or an
    earlier output) is staged inside it, then the new files are moved in, the earlier output's
    other files removed and the manifest written last. On any error the staging folder is removed
    and the output is as it was.

    Raises
    ------
    OutputError
        At the end, when a file's place has meanwhile been taken by something endo3d did not write.
    """
    out = target.path
    if target.exists:
        tmp = Path(tempfile.mkdtemp(prefix=PART_MARK, dir=out))
    else:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.resolve().name}{PART_MARK}", dir=out.parent))
    try:
        os.chmod(tmp, folder_mode())
        yield tmp
        m = _manifest_of(tmp, target.command)
        if not target.exists:
            _write_manifest(tmp, m)
            if os.path.lexists(out):
                raise OutputError(f"{out}: appeared while endo3d was working; nothing was written there")
            os.rename(tmp, out)
            return
        files, folders = _walk(tmp)
        bad = _collisions(out, files, target.earlier)
        if bad:
            raise OutputError(f"{out / bad[0]}: was not written by endo3d and would be replaced"
                              f"{f' (and {len(bad) - 1} more)' if len(bad) > 1 else ''}; nothing was changed")
        for rel in folders:
            (out / rel).mkdir(mode=folder_mode(), exist_ok=True)
        for rel in files:
            os.replace(tmp / rel, out / rel)
        if target.earlier is not None:
            _remove_earlier(out, target.earlier, set(files), set(folders))
        _write_manifest(out, m)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def claim_folder(path: str | Path, command: str, *, inputs: Iterable[str | Path] = (),
                 option: str = "--work", create: bool = True) -> Path:
    """A work or cache folder of ``command`` (the bench's sets, the simulator's clips).

    The folder must be new, empty, or already such a folder of ``command``; its entries are
    written by the usual checked writers (each with a manifest of its own). With ``create``, it is
    made and marked now.
    """
    path = Path(path)
    check_apart(path, inputs, option)
    if os.path.lexists(path) and not path.is_dir():
        raise OutputError(f"{path}: exists and is a file, not a folder ({option} names a folder)")
    if path.exists():
        if not _writable(path):
            raise OutputError(f"{path}: cannot write in this folder (permission denied or a read-only disk)")
        m = read_manifest(path)
        if m is not None:
            if not (m.container and m.command == command):
                raise OutputError(f"{path}: holds the output of `endo3d {m.command}`, not a {command} work folder; "
                                  f"choose another folder ({option})")
            return path
        foreign = _foreign_entries(path)
        if foreign:
            raise OutputError(f"{path}: folder is not empty and is not an endo3d {command} work folder (it holds "
                              f"{foreign[0]!r}); choose a new or empty folder ({option})")
    else:
        _check_parent(path, option)
    if create:
        path.mkdir(mode=folder_mode(), exist_ok=True)
        _write_manifest(path, Manifest(command=command, generator=f"endo3d {__version__} {command}", container=True))
    return path


class StreamedOutput:
    """An output folder written while the work runs (``endo3d run``: results a line at a time).

    :meth:`begin` makes the folder (or removes the earlier output's files) and writes a manifest
    marked incomplete, so that even a killed run's folder is recognised as endo3d's;
    :meth:`finish` records every file with its digest; :meth:`abort` removes this run's files.
    """

    def __init__(self, target: OutputFolder):
        self.target = target
        self.path = target.path
        self._created = False
        self._files: list[str] = []
        self._lock = threading.Lock()  # workers register their files from their own threads

    def begin(self) -> Path:
        t = self.target
        if not t.exists:
            self.path.mkdir(mode=folder_mode())
            self._created = True
        elif t.earlier is not None:
            _remove_earlier(self.path, t.earlier, set(), set())
        self._manifest(complete=False)
        return self.path

    def file(self, rel: str) -> Path:
        """Register and return the path of a file this output writes (its folders are made)."""
        p = self.path / rel
        bad = _collisions(self.path, [rel], None)
        if bad:
            raise OutputError(f"{self.path / bad[0]}: was not written by endo3d; it is not replaced")
        with self._lock:
            p.parent.mkdir(mode=folder_mode(), parents=True, exist_ok=True)
            if rel not in self._files:
                self._files.append(rel)
                self._manifest(complete=False)
        return p

    def _folders(self) -> list[str]:
        out = set()
        for rel in self._files:
            parts = Path(rel).parts
            out.update(Path(*parts[:k]).as_posix() for k in range(1, len(parts)))
        return sorted(out)

    def _manifest(self, complete: bool) -> None:
        entries = {}
        for rel in self._files:
            p = self.path / rel
            if complete and p.is_file():
                entries[rel] = FileEntry(size=p.stat().st_size, sha256=file_digest(p))
            elif not complete:  # registered before it is written: listed already, without a digest
                entries[rel] = FileEntry(size=p.stat().st_size if p.is_file() else 0)
        c = self.target.command
        _write_manifest(self.path, Manifest(command=c, generator=f"endo3d {__version__} {c}", complete=complete,
                                            files=entries, folders=self._folders()))

    def finish(self) -> None:
        """Record the written files with their digests (the output is complete)."""
        with self._lock:
            self._manifest(complete=True)

    def abort(self) -> None:
        """Remove this output's files (and the folder, when this output made it and it is empty)."""
        for rel in self._files:
            (self.path / rel).unlink(missing_ok=True)
        for rel in sorted(self._folders(), key=lambda r: -len(Path(r).parts)):
            try:
                (self.path / rel).rmdir()
            except OSError:
                pass
        (self.path / MANIFEST_NAME).unlink(missing_ok=True)
        if self._created:
            try:
                self.path.rmdir()
            except OSError:
                pass
