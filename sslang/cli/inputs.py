"""What every subcommand shares: the ``--ext`` option, the language it selects, reading scene
files with their ``# ext:`` pragmas, and failing with a message instead of a traceback."""

from __future__ import annotations

import itertools
import os
import sys
import traceback
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NoReturn

import click

from ..catalog import is_path_extension
from ..errors import Diagnostic, SceneError, SslangError
from ..language import (
    Language,
    available_extensions,
    load_language,
    neighbour_hints,
    pragmas_trusted,
    read_scene_file,
    scene_language,
)
from ..reader import MAX_FILE_BYTES, line_chunks
from ..scene import SCENE_SUFFIXES as SCENE_SUFFIXES  # re-exported for the subcommand modules
from ..scene import Scene, scene_paths

__all__ = [
    "SCENE_SUFFIXES",
    "USAGE",
    "ext_option",
    "fail",
    "file_language",
    "language_of",
    "read_or_exit",
    "read_path",
    "require_paths",
    "scene_files",
    "set_debug",
    "trust_pragmas",
]

_DEBUG = False

#: The exit status of a usage error (click's): an unknown --ext, an input path that does not exist.
USAGE = 2


def set_debug(on: bool) -> None:
    """``sslang --debug``: :func:`fail` also prints the traceback of the error being handled
    (for extension authors: where in their GEOMETRY or SAMPLER it went wrong)."""
    global _DEBUG
    _DEBUG = on


def ext_option(f):
    """``--ext NAME`` (repeatable): an extension name, entry point or ``.lark`` path."""
    return click.option(
        "--ext",
        "exts",
        multiple=True,
        metavar="NAME",
        help="Select an extension (repeatable): " + ", ".join(available_extensions()) + ", or a .lark path "
        "(whose .py beside it may then run).",
    )(f)


def language_of(exts: Sequence[str]) -> Language:
    """The Language of ``--ext`` options; declaration errors exit 1 with their messages, an
    ``--ext`` that names no extension (an unknown name, a missing file) exits 2."""
    try:
        return load_language(exts)
    except SslangError as e:
        fail(str(e), USAGE if any(_names_nothing(x) for x in exts) else 1)


def _names_nothing(ext: str) -> bool:
    """Whether ``--ext ext`` names no extension at all (a usage error), rather than one whose
    declarations are invalid (bad input)."""
    if is_path_extension(ext):
        try:
            return not Path(ext).is_file()
        except OSError:  # a name too long for the file system
            return True
    return ext not in available_extensions()


def fail(message: str, code: int = 1) -> NoReturn:
    """Print ``message`` on stderr and exit with ``code`` (with ``--debug``, the traceback first)."""
    if _DEBUG and sys.exc_info()[1] is not None:
        click.echo("".join(traceback.format_exception(sys.exc_info()[1])).rstrip(), err=True)
    click.echo(message, err=True)
    sys.exit(code)


def scene_files(paths: Iterable[str]) -> list[Path]:
    """Files named (``-`` is stdin), and scene files (``*.ssl``, ``*.txt``) found under folders, sorted;
    a folder without any exits 1."""
    out: list[Path] = []
    for p in map(Path, paths):
        if str(p) == "-":
            out.append(p)
        elif p.is_dir():
            unreadable: list[OSError] = []
            for _ in os.walk(p, onerror=unreadable.append):  # rglob skips what it cannot read, silently
                pass
            if unreadable:
                e = unreadable[0]
                raise click.BadParameter(f"{e.filename}: cannot read the folder: {e.strerror or e}", param_hint="FILE")
            found = scene_paths(p)
            if not found:  # otherwise nothing is checked and that reads as "ok"
                suffixes = ", ".join(f"*{s}" for s in SCENE_SUFFIXES)
                fail(f"{p}: no scene files ({suffixes}) in the folder")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise click.BadParameter(f"{p}: no such file or folder", param_hint="FILE")
    return out


def require_paths(*paths: str | Path) -> None:
    """Exit 2 (a usage error, as click's ``exists=True``) at the first path that does not exist."""
    for p in paths:
        if not os.path.exists(p):
            fail(f"{p}: no such file or folder", USAGE)


def trust_pragmas() -> bool:
    """Whether ``# ext:`` comments may run the Python beside the ``.lark`` files they name: only
    when the user says so, with the environment variable ``SSLANG_TRUST_PRAGMAS=1`` (``--ext PATH``
    trusts one extension)."""
    return pragmas_trusted()


def file_language(lang: Language, text: str, path: Path | None = None) -> Language:
    """``lang`` plus the extensions the file names in a ``# ext: ...`` comment
    (``.lark`` paths there are relative to the file); SceneError located at the comment."""
    return scene_language(lang, text, path, trust_pragma=trust_pragmas())


def read_path(lang: Language, path: str | Path, *, lenient: bool = False) -> Scene:
    """Read a scene file (``-`` for stdin) with ``lang`` and the extensions the file names
    in a ``# ext: ...`` comment; SceneError (bytes that are not UTF-8 included) or OSError."""
    if str(path) == "-":
        # bytes, as files are read: lines that are not UTF-8 are located errors (skipped with lenient)
        data = sys.stdin.buffer.read(MAX_FILE_BYTES + 1)
        if len(data) > MAX_FILE_BYTES:
            too_big = "the input is larger than the most sslang reads as one scene"
            raise SceneError([Diagnostic("<stdin>", 1, 1, too_big)])
        text = data.decode("utf-8", "surrogateescape")
        return file_language(lang, text).reader.read_bytes(data, "<stdin>", lenient=lenient)
    return read_scene_file(path, lang, lenient=lenient, trust_pragma=trust_pragmas())


def check_path(lang: Language, path: str | Path, *, lenient: bool = False) -> tuple[int, list[Diagnostic]]:
    """Check a scene file (``-`` for stdin) as :func:`read_path` reads it, streaming a file chunk by
    chunk (memory is not a multiple of the file): (entities kept, diagnostics, errors included).
    SceneError for what stops the reading (a bad ``# ext:`` comment, a NUL byte), or OSError."""
    if str(path) == "-":
        scene = read_path(lang, path, lenient=lenient)
        return len(scene), list(scene.warnings)
    chunks = line_chunks(path)
    # The '# ext:' comment leads the file: the chunks up to its first line that is not a comment
    # name the language (a chunk can hold a single line).
    head: list[bytes] = []
    for chunk in chunks:
        head.append(chunk)
        if any(ln.strip() and not ln.lstrip().startswith(b"#") for ln in chunk.splitlines()):
            break
    text = b"".join(head).decode("utf-8", "surrogateescape")
    language = file_language(lang, text, Path(path))
    count, diags = language.reader.check_chunks(itertools.chain(head, chunks), str(path), lenient=lenient)
    return count, neighbour_hints(diags, path)


def read_or_exit(lang: Language, path: str | Path, *, lenient: bool = False) -> Scene:
    """:func:`read_path`, or print the diagnostics and exit 1 (2 when ``path`` does not exist)."""
    try:
        return read_path(lang, path, lenient=lenient)
    except SceneError as e:
        fail(str(e))
    except OSError as e:
        fail(f"{path}: {e.strerror or e}", USAGE if isinstance(e, FileNotFoundError) else 1)
