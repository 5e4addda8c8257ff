"""Writing output files safely: whole or not at all, and never over a file the user did not name.

Every file sslang writes (meshes, pictures, token files, corpora, datasets) goes through
:func:`atomic_path` or :func:`write_atomic`: the data is written to a temporary file beside
the target (``.NAME.tmpPID``, plus the target's suffix where a writer chooses its format by
suffix), flushed to disk, and renamed over the target in one step. A kill or a full disk
leaves either the old file or the new one, never half of one; the temporary file is removed
when the write fails, and :func:`is_temporary` names the ones a killed process left behind.

:func:`check_output` is the guard a command runs before it does any work: the output must
not be one of its inputs (compared as files, so a hard link or a symlink to the input is
caught), nor an existing file without ``force``; missing parent folders are created.

>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> write_atomic(d / "a.txt", b"hello").read_bytes()
b'hello'
>>> with atomic_path(d / "b.txt") as tmp:
...     _ = tmp.write_text("world")
>>> (d / "b.txt").read_text(), sorted(p.name for p in d.iterdir())
('world', ['a.txt', 'b.txt'])
"""

from __future__ import annotations

import errno
import os
import re
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import SslangError

__all__ = [
    "OutputError",
    "atomic_path",
    "check_folder",
    "check_output",
    "is_temporary",
    "remove_stale_temporaries",
    "write_atomic",
]

_TEMPORARY = re.compile(r"\..+\.tmp(\d+)(-\d+)?(\.[A-Za-z0-9]+)?")


class OutputError(SslangError):
    """An output file cannot be written (exists, is an input, its folder cannot be made, disk full)."""


def is_temporary(name: str) -> bool:
    """Whether a file name is one of the temporary files :func:`atomic_path` writes.

    >>> is_temporary(".scene.glb.tmp4242.glb"), is_temporary(".points.csv.gz.tmp17"), is_temporary("OUT.tmp.npz")
    (True, True, False)
    """
    return _TEMPORARY.fullmatch(name) is not None


def remove_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove the temporary files (:func:`is_temporary`) in ``folder`` whose writing process is gone
    (a kill mid-write leaves one); those of live processes are kept. Returns the files removed.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> for name in (".a.txt.tmp999999999", f".b.txt.tmp{os.getpid()}", "OUT.tmp.npz"):
    ...     _ = (d / name).write_text("")
    >>> [p.name for p in remove_stale_temporaries(d)], sorted(p.name for p in d.iterdir())[1:]
    (['.a.txt.tmp999999999'], ['OUT.tmp.npz'])
    """
    removed: list[Path] = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        m = _TEMPORARY.fullmatch(p.name)
        if m is None or not p.is_file() or _alive(int(m.group(1))):
            continue
        try:
            p.unlink()
            removed.append(p)
        except OSError:
            pass
    return sorted(removed)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError, OSError):
        return pid < (1 << 22)  # another user's live process (or a pid no system has: gone)
    return True


def _reason(e: OSError) -> str:
    if e.errno == errno.ENOSPC:
        return "no space left on the device"
    if e.errno == errno.EDQUOT:
        return "disk quota exceeded"
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "permission denied (the folder cannot be written)"
    return e.strerror or str(e)


def check_output(path: str | Path, *, force: bool = False, inputs: Iterable[str | Path] = ()) -> Path:
    """Raise :class:`OutputError` unless ``path`` may be written; create its missing parent folders.

    ``inputs`` are the files the command reads (``-`` for stdin is ignored): writing over one
    is refused even with ``force``, and even through a hard link or a symlink.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "in.ssl").write_text("")
    >>> check_output(d / "new" / "out.glb", inputs=[d / "in.ssl"]).parent.is_dir()
    True
    >>> try:
    ...     check_output(d / "in.ssl", force=True, inputs=[d / "in.ssl"])
    ... except OutputError as e:
    ...     print(str(e).replace(str(d), "D"))
    D/in.ssl: refusing to overwrite the input D/in.ssl
    """
    out = Path(path)
    for src in inputs:
        if str(src) == "-":
            continue
        try:
            same = out.exists() and Path(src).exists() and os.path.samefile(out, src)
        except OSError:
            same = False
        if same or out.resolve() == Path(src).resolve():
            raise OutputError(f"{out}: refusing to overwrite the input {src}")
    if out.is_dir():
        raise OutputError(f"{out}: is a folder; name a file to write")
    if out.exists() and not force:
        raise OutputError(f"{out} exists; use --force to overwrite it")
    parent = out.parent
    if not parent.is_dir():
        if parent.exists():
            raise OutputError(f"{out}: {parent} is not a folder")
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"{out}: cannot create the folder {parent}: {_reason(e)}") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{out}: cannot write into {parent}: permission denied")
    return out


def check_folder(path: str | Path) -> Path:
    """An output folder, made with its parents when missing; OutputError when it cannot be made or
    written (a read-only folder, a file in the way), said before any work is done.

    >>> import tempfile, pathlib
    >>> check_folder(pathlib.Path(tempfile.mkdtemp()) / "figures" / "run1").is_dir()
    True
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{folder}: cannot create the folder: {_reason(e)}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{folder}: cannot write into the folder: permission denied")
    return folder


def _reserve(path: Path, keep_suffix: bool) -> Path:
    """Create a new, empty temporary file beside ``path`` (never one that already exists)."""
    suffix = "".join(path.suffixes[-1:]) if keep_suffix else ""
    for n in range(1000):
        extra = f"-{n}" if n else ""
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}{extra}{suffix}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise OutputError(f"{path}: cannot find a free temporary name beside it")


@contextmanager
def atomic_path(path: str | Path, *, overwrite: bool = True, keep_suffix: bool = True) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed over ``path`` when the block succeeds.

    The temporary name ends with ``path``'s suffix (``keep_suffix``) for writers that choose their
    format by suffix. When the block fails, or the data cannot reach the disk, the temporary file
    is removed and nothing is left at ``path``; an OSError becomes an :class:`OutputError` saying why.
    With ``overwrite=False`` an existing ``path`` is never replaced, even one made meanwhile.
    """
    path = Path(path)
    try:
        tmp = _reserve(path, keep_suffix)
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {_reason(e)}") from None
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)  # fails if path exists: no check-then-write race
            except FileExistsError:
                raise OutputError(f"{path} exists; use --force to overwrite it") from None
            except OSError:
                if path.exists():
                    raise OutputError(f"{path} exists; use --force to overwrite it") from None
                os.replace(tmp, path)
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {_reason(e)}; nothing was written") from None
    finally:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        except OSError:
            pass


def write_atomic(path: str | Path, data: bytes, *, overwrite: bool = True) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename: readers never see half a file.

    The temporary file is ``.NAME.tmpPID`` beside ``path``; see :func:`atomic_path`.
    """
    path = Path(path)
    with atomic_path(path, overwrite=overwrite, keep_suffix=False) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
    return path
