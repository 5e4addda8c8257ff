"""What every subcommand shares: the ``--ext`` option, the language it selects, reading scene
files with their ``# ext:`` pragmas, and failing with a message instead of a traceback."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NoReturn

import click

from ..errors import SceneError, SslangError
from ..language import Language, available_extensions, load_language, pragma_extensions
from ..scene import SCENE_SUFFIXES as SCENE_SUFFIXES  # re-exported for the subcommand modules
from ..scene import Scene, scene_paths

__all__ = [
    "SCENE_SUFFIXES",
    "ext_option",
    "fail",
    "file_language",
    "language_of",
    "read_or_exit",
    "read_path",
    "scene_files",
]


def ext_option(f):
    """``--ext NAME`` (repeatable): an extension name, entry point or ``.lark`` path."""
    return click.option(
        "--ext",
        "exts",
        multiple=True,
        metavar="NAME",
        help="Select an extension (repeatable): " + ", ".join(available_extensions()) + ", or a .lark path.",
    )(f)


def language_of(exts: Sequence[str]) -> Language:
    """The Language of ``--ext`` options; declaration errors exit 1 with their messages."""
    try:
        return load_language(exts)
    except SslangError as e:
        fail(str(e))


def fail(message: str, code: int = 1) -> NoReturn:
    """Print ``message`` on stderr and exit with ``code``."""
    click.echo(message, err=True)
    sys.exit(code)


def scene_files(paths: Iterable[str]) -> list[Path]:
    """Files named (``-`` is stdin), and scene files (``*.ssl``, ``*.txt``) found under folders, sorted."""
    out: list[Path] = []
    for p in map(Path, paths):
        if str(p) == "-":
            out.append(p)
        elif p.is_dir():
            out.extend(scene_paths(p))
        elif p.exists():
            out.append(p)
        else:
            raise click.BadParameter(f"{p}: no such file or folder", param_hint="FILE")
    return out


def file_language(lang: Language, text: str, path: Path | None = None) -> Language:
    """``lang`` plus the extensions the file names in a ``# ext: ...`` comment
    (``.lark`` paths there are relative to the file)."""
    extra = []
    for e in pragma_extensions(text):
        if e.endswith(".lark") and path is not None and not Path(e).is_absolute():
            e = str(path.parent / e)
        if e not in lang.extensions and Path(e).stem not in lang.extensions:
            extra.append(e)
    return language_of((*_selection(lang), *extra)) if extra else lang


def _selection(lang: Language) -> tuple[str, ...]:
    # Extensions loaded by path are named by their stem; reload them by their file.
    files = {
        f.extension: f.name
        for f in lang.fragments
        if f.extension and f.name.endswith(".lark") and not f.name.startswith("extensions/")
    }
    return tuple(files.get(e, e) for e in lang.extensions)


def read_path(lang: Language, path: str | Path, *, lenient: bool = False) -> Scene:
    """Read a scene file (``-`` for stdin) with ``lang`` and the extensions the file names
    in a ``# ext: ...`` comment; SceneError (bytes that are not UTF-8 included) or OSError."""
    if str(path) == "-":
        text = sys.stdin.read()
        return file_language(lang, text).read(text, "<stdin>", lenient=lenient)
    data = Path(path).read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return lang.read_file(path, lenient=lenient)  # raises the located decoding error
    return file_language(lang, text, Path(path)).read(text, str(path), lenient=lenient)


def read_or_exit(lang: Language, path: str | Path, *, lenient: bool = False) -> Scene:
    """:func:`read_path`, or print the diagnostics and exit 1."""
    try:
        return read_path(lang, path, lenient=lenient)
    except SceneError as e:
        fail(str(e))
    except OSError as e:
        fail(f"{path}: {e.strerror or e}")
