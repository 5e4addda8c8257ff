"""The Language: a selection of declarations, loaded once, immutable and hashed.

Everything else derives from a Language: the reader and writer, the tokenizer
profiles, and (in later modules) the decoding automaton, the compiler dispatch
and the scene sampler. Derived tables are computed once per Language.

>>> from sslang import load_language
>>> base = load_language()
>>> list(base.commands)
['make_wall', 'make_door', 'make_window', 'make_bbox']
>>> full = load_language(["prim", "pillar"])
>>> list(full.commands)[-2:], full.hash != base.hash
(['make_prim', 'make_pillar'], True)
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.util
import os
import re
import sys
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path
from types import MappingProxyType, ModuleType
from typing import TYPE_CHECKING

from lark import Lark
from lark.exceptions import GrammarError

from .catalog import (
    ENTRY_POINT_GROUP,
    available_extensions,
    base_fragments,
    extension_commands,
    extension_fragment,
    is_path_extension,
    module_source,
    pragma_entries,
    pragma_extensions,
)
from .declarations import CommandDecl, Fragment, read_declarations
from .errors import DeclarationError, Diagnostic, SceneError, SslangError, suggest
from .reader import Reader, read_scene_bytes
from .tokenizer import Tokenizer, make_tokenizer
from .values import ValueType

if TYPE_CHECKING:
    from .scene import Scene

# The catalogue's names are re-exported: they were documented here first.
__all__ = [
    "ENTRY_POINT_GROUP",
    "TRUST_ENV",
    "ExtensionCodeRefused",
    "Language",
    "available_extensions",
    "build_language",
    "extension_commands",
    "load_language",
    "neighbour_hints",
    "pragma_extensions",
    "pragmas_trusted",
    "read_scene",
    "read_scene_file",
    "scene_language",
    "user_code_failure",
]

# The hash covers the declarations and, for extensions with a module, the module's source; the
# base language (no modules) keeps the hash it always had.
_HASH_VERSION = b"sslang-language-1\n"


class ExtensionCodeRefused(SslangError):
    """An extension's Python would have to run, but only a scene's ``# ext:`` comment named it.

    A comment in a data file never runs code: the user allows a path-named extension's module
    with ``--ext PATH`` (or ``load_language([PATH])`` from Python).
    """


@dataclass(frozen=True, eq=False)
class Language:
    """An immutable set of command declarations and everything derived from them."""

    fragments: tuple[Fragment, ...]
    extensions: tuple[str, ...]
    commands: Mapping[str, CommandDecl]
    types: Mapping[str, ValueType]
    #: stable content hash of the declarations (sha256 hex); records that carry
    #: derived artifacts (vocabularies, checkpoints) store it
    hash: str
    #: how to load the same language again: extension names, and absolute ``.lark`` paths
    selection: tuple[str, ...] = ()
    #: extensions (by name) whose Python module must not be imported: path-named extensions that
    #: only a scene's ``# ext:`` comment selected (see :class:`ExtensionCodeRefused`)
    untrusted: frozenset[str] = frozenset()
    _cache: dict = field(default_factory=dict, repr=False)

    def command(self, name: str) -> CommandDecl:
        """The declaration of a command; SslangError with a suggestion when unknown."""
        try:
            return self.commands[name]
        except KeyError:
            hint = suggest(name, list(self.commands))
            raise SslangError(f"unknown command '{name}'" + (f"; {hint}" if hint else "")) from None

    @cached_property
    def order(self) -> tuple[str, ...]:
        """Commands in dependency order: a referenced command comes before those that refer to it.

        Ties keep declaration order. Tokenizers emit entities in this order, so
        every reference points back to an entity already emitted.
        """
        deps = {
            c.name: {p.type.command for p in c.params if p.is_ref and p.type.command != c.name}  # type: ignore[attr-defined]
            for c in self.commands.values()
        }
        done: list[str] = []
        pending = list(self.commands)
        while pending:
            for name in pending:
                if deps[name] <= set(done):
                    done.append(name)
                    pending.remove(name)
                    break
            else:  # a cycle: keep declaration order for the rest
                done.extend(pending)
                break
        return tuple(done)

    @cached_property
    def grammar(self) -> str:
        """The merged Lark grammar of this language (what ``sslang grammar`` prints)."""
        parts = []
        for f in self.fragments:
            parts.append(f"// ---- {f.name} ----\n{f.text.rstrip()}\n")
        return "\n".join(parts)

    @cached_property
    def lark(self) -> Lark:
        """The LALR parser of the merged grammar: the formal definition, and the
        source of "expected ..." sets in syntax errors."""
        return _build_lark(self)

    @cached_property
    def reader(self) -> Reader:
        return Reader(self)

    @property
    def modules(self) -> dict[str, str]:
        """Python modules beside the selected extensions' declarations, by extension name."""
        return {f.extension: f.module for f in self.fragments if f.extension and f.module}

    def extension_modules(self) -> list[tuple[str, ModuleType]]:
        """Those modules imported, once per Language, in selection order: where the compiler
        finds ``GEOMETRY`` and the sampler ``SAMPLER``. A module that fails to import is an
        SslangError naming the extension."""
        if "modules" not in self._cache:
            refused = [(ext, name) for ext, name in self.modules.items() if ext in self.untrusted]
            if refused:
                raise ExtensionCodeRefused(_refusal(self, refused))
            loaded = []
            for ext, name in self.modules.items():
                try:
                    loaded.append((ext, _import_module(name)))
                except SslangError:
                    raise
                except Exception as e:  # a user's module failing to import is their error, reported by name
                    raise SslangError(f"extension '{ext}': cannot import {name}: {e}") from e
            self._cache["modules"] = loaded
        return self._cache["modules"]

    def read(self, text: str, filename: str = "<string>", *, lenient: bool = False) -> Scene:
        """Read scene text (see :class:`sslang.reader.Reader`)."""
        return self.reader.read(text, filename, lenient=lenient)

    def read_file(self, path: str | Path, *, lenient: bool = False) -> Scene:
        """Read a scene file (UTF-8)."""
        return self.reader.read_file(path, lenient=lenient)

    def tokenizer(self, profile: str = "native", **options: object) -> Tokenizer:
        """The tokenizer of a profile ("native" or "ase"), built once per option set."""
        key = ("tokenizer", profile, tuple(sorted((k, _hashable(v)) for k, v in options.items())))
        if key not in self._cache:
            self._cache[key] = make_tokenizer(self, profile, **options)
        return self._cache[key]

    def describe(self) -> list[dict[str, object]]:
        """The commands and their parameters as plain data (``sslang commands --json``)."""
        return [c.as_dict() for c in self.commands.values()]

    def __repr__(self) -> str:
        ext = ", ".join(self.extensions) or "base"
        return f"Language({ext}; {len(self.commands)} commands; {self.hash[:12]})"


def _refusal(lang: Language, refused: list[tuple[str, str]]) -> str:
    lark = {f.extension: f.name for f in lang.fragments if f.extension}
    lines = []
    for ext, module in refused:
        lines.append(
            f"extension '{ext}' was named by a data file (a scene's '# ext:' comment or a dataset manifest), "
            f"not by you: running it would import {module}, and data never runs code. To allow it, pass "
            f"--ext {lark.get(ext, ext)} (or set {TRUST_ENV}=1)"
        )
    return "\n".join(lines)


def user_code_failure(exc: BaseException) -> str:
    """``ZeroDivisionError: division by zero at radiator.py:13``: an exception raised in an
    extension's code (GEOMETRY, SAMPLER, METRIC), with its innermost frame outside sslang's own
    modules (the bundled extensions count as extension code).

    >>> try:
    ...     1 / 0
    ... except ZeroDivisionError as e:
    ...     user_code_failure(e).split(" at ")[0]
    'ZeroDivisionError: division by zero'
    """
    import traceback

    frames = traceback.extract_tb(exc.__traceback__)
    own = str(Path(__file__).resolve().parent)
    sep = "/" if "/" in own else "\\"
    mine = [
        f
        for f in frames
        if not str(Path(f.filename).resolve()).startswith(own + sep) or f"{sep}extensions{sep}" in f.filename
    ]
    frame = (mine or frames or [None])[-1]
    text = f"{type(exc).__name__}" + (f": {exc}" if str(exc) else "")
    return text + (f" at {Path(frame.filename).name}:{frame.lineno}" if frame is not None else "")


#: the source checksum of each extension file module when it was last imported
_stamps: dict[str, int] = {}


def _import_module(name: str) -> ModuleType:
    """A dotted module, or a ``.py`` file beside a user's ``.lark`` (under a private, path-unique name).

    While a file module runs, its folder is first on ``sys.path``, so that it can import a helper
    file beside it (``import radiator_shapes``).
    """
    if is_path_extension(name) or name.endswith(".py"):
        path = Path(name)
        # One module per file and source (its own and its helpers'): an edit is a new module, as it is
        # a new language hash.
        source = path.read_bytes() if path.is_file() else b""
        stamp = zlib.crc32(b"".join(f.read_bytes() for f in sorted(path.parent.glob("*.py")) if f.is_file()))
        key = f"sslang_user_ext_{path.stem}_{zlib.crc32(str(path.resolve()).encode()):08x}_{stamp:08x}"
        if key in sys.modules:
            return sys.modules[key]
        spec = importlib.util.spec_from_file_location(key, path)
        if spec is None or spec.loader is None:
            raise SslangError(f"cannot load extension module {name}")
        mod = importlib.util.module_from_spec(spec)
        folder = str(path.resolve().parent)
        edited = _stamps.get(str(path.resolve()), stamp) != stamp
        _stamps[str(path.resolve())] = stamp
        # The helpers it may import are the files beside it: a module of that name from another
        # folder (another extension's helper), or from before an edit, must not stand in for them.
        for helper in path.parent.glob("*.py"):
            other = sys.modules.get(helper.stem)
            f = getattr(other, "__file__", None)
            if other is None or helper.stem in sys.stdlib_module_names or (f and "site-packages" in f):
                continue  # never an installed module (a helper named like one would shadow it anyway)
            if edited or not f or str(Path(f).resolve().parent) != folder:
                del sys.modules[helper.stem]
        sys.path.insert(0, folder)
        sys.modules[key] = mod  # for pickling (spawned workers) and dataclasses in the module
        # No cached bytecode beside a user's files: an edit within the same second, of the same
        # size, would otherwise load the old code.
        write_bytecode, sys.dont_write_bytecode = sys.dont_write_bytecode, True
        try:
            exec(compile(source, str(path), "exec", dont_inherit=True), mod.__dict__)  # the source read above
        except BaseException:
            sys.modules.pop(key, None)
            raise
        finally:
            sys.dont_write_bytecode = write_bytecode
            with contextlib.suppress(ValueError):
                sys.path.remove(folder)
        return mod
    return importlib.import_module(name)


def _hashable(v: object) -> object:
    if isinstance(v, list | tuple):
        return tuple(_hashable(x) for x in v)
    if isinstance(v, dict):
        return tuple(sorted((k, _hashable(x)) for k, x in v.items()))
    return v


def _build_lark(lang: Language) -> Lark:
    try:
        return Lark(lang.grammar, parser="lalr", start="start", propagate_positions=False)
    except GrammarError as e:
        msg = str(e).strip().splitlines()[0]
        # Point at the declaration of the first symbol the message names.
        for word in re.findall(r"[A-Za-z_][A-Za-z0-9_]*", msg):
            for f in lang.fragments:
                m = re.search(rf"^(?:%(?:extend|override)\s+)?{word}\s*[:{{]", f.text, re.M)
                if m:
                    line = f.text.count("\n", 0, m.start()) + 1
                    src = f.text.splitlines()[line - 1]
                    raise DeclarationError([Diagnostic(f.name, line, 1, f"grammar conflict: {msg}", src)]) from None
        raise DeclarationError([Diagnostic(lang.fragments[0].name, 1, 1, f"grammar conflict: {msg}")]) from None


def load_language(extensions: Iterable[str] = (), *, trusted: Iterable[str] | None = None) -> Language:
    """The base language plus the named extensions (names, ``.lark`` paths or entry points).

    ``trusted``: the ``.lark`` paths whose Python module may be imported (bundled and entry-point
    extensions are installed code and always may). None, the default, trusts every path named
    here: naming it in a program is the user's word. Languages are cached: the same selection
    returns the same object.

    >>> load_language(["door_state"]).command("make_door").keys[-3:]
    ('open_degree', 'hinge_side', 'open_direction')
    """
    names = tuple(dict.fromkeys(extensions))  # each extension once, in the order first named
    if trusted is None:
        refused: frozenset[str] = frozenset()
    else:
        ok = {_resolved(t) for t in trusted if is_path_extension(t)}
        refused = frozenset(_resolved(e) for e in names if is_path_extension(e) and _resolved(e) not in ok)
    paths = tuple(_resolved(e) if is_path_extension(e) else e for e in names)
    return _load(paths, refused, _stamp(paths))


def _stamp(names: tuple[str, ...]) -> tuple:
    """The content of path-named extensions' files (a checksum each): an edited file loads anew."""
    out = []
    for name in names:
        if not is_path_extension(name):
            continue
        folder = Path(name).parent
        try:
            files = [Path(name), *sorted(folder.glob("*.py"))]
            out.append(tuple((f.name, zlib.crc32(f.read_bytes())) for f in files if f.is_file()))
        except OSError:
            out.append(())
    return tuple(out)


def _resolved(name: str) -> str:
    try:
        return str(Path(name).resolve())
    except (OSError, RuntimeError):
        return name


@lru_cache(maxsize=64)
def _load(extensions: tuple[str, ...], refused: frozenset[str], _stamp: tuple = ()) -> Language:
    own = [extension_fragment(e) for e in extensions]
    lang = build_language(base_fragments() + own, tuple(f.extension for f in own))
    untrusted = frozenset(f.extension for f, e in zip(own, extensions, strict=True) if e in refused and f.module)
    if not untrusted:
        return lang
    return Language(lang.fragments, lang.extensions, lang.commands, lang.types, lang.hash, lang.selection, untrusted)


def _spec(f: Fragment) -> str:
    """How to name a fragment's extension to load it again: its name, or its ``.lark`` path."""
    installed = f.name.startswith("extensions/") or (f.module and not is_path_extension(f.module))
    return f.extension if installed or not f.name.endswith(".lark") else _resolved(f.name)


def build_language(fragments: Sequence[Fragment], extensions: tuple[str, ...] = ()) -> Language:
    """A Language from explicit fragments (tests and tools that assemble their own).

    Its hash covers the declarations and the source of the extensions' Python modules
    (:func:`~sslang.catalog.module_source`): editing a sampler changes the language.
    """
    commands, types = read_declarations(fragments)
    h = hashlib.sha256(_HASH_VERSION)
    for f in fragments:
        h.update(f.text.encode("utf-8"))
        h.update(b"\0")
        source = module_source(f)
        if source:
            h.update(b"module\0" + source + b"\0")
    lang = Language(
        fragments=tuple(fragments),
        extensions=extensions,
        commands=MappingProxyType({c.name: c for c in commands}),
        types=MappingProxyType(dict(types)),
        hash=h.hexdigest(),
        selection=tuple(_spec(f) for f in fragments if f.extension),
    )
    _ = lang.lark  # grammar conflicts surface when the language loads, not at first use
    return lang


def read_scene(
    text: str, language: Language | None = None, filename: str = "<string>", *, lenient: bool = False
) -> Scene:
    """Read scene text with ``language`` (the base language by default).

    >>> scene = read_scene("make_window, id=2000, wall_id=0, wall1_id=-1, position_x=1.0, position_y=0.0, "
    ...                    "position_z=1.5, width=1.0, height=1.0", lenient=True)
    >>> len(scene), [str(w).splitlines()[0] for w in scene.warnings]
    (0, ['<string>:1:31: warning: make_window wall0_id=0: no make_wall with id 0 (line skipped)'])
    """
    if language is None:
        language = load_language()
    return language.read(text, filename, lenient=lenient)


#: The documented opt-in: with ``SSLANG_TRUST_PRAGMAS=1`` in the environment, ``# ext:`` comments
#: (and dataset manifests) may run the Python beside the ``.lark`` files they name.
TRUST_ENV = "SSLANG_TRUST_PRAGMAS"


def pragmas_trusted() -> bool:
    """Whether the user opted in to running the code that data files name (:data:`TRUST_ENV`)."""
    return os.environ.get(TRUST_ENV, "").strip().lower() in ("1", "true", "yes")


def scene_language(
    language: Language, text: str, path: str | Path | None = None, *, trust_pragma: bool | None = None
) -> Language:
    """``language`` plus the extensions a scene names in its leading ``# ext: ...`` comment.

    ``.lark`` paths in the comment are relative to the scene's folder. Their declarations load;
    their Python modules are *not* trusted (the compiler and sampler refuse to import them,
    :class:`ExtensionCodeRefused`) unless ``trust_pragma`` (default: :func:`pragmas_trusted`)
    or ``language`` already selected them. A name that cannot be loaded is a
    :class:`~sslang.errors.SceneError` located at the comment (FILE:LINE:COL).

    >>> base = load_language()
    >>> scene_language(base, "# ext: pillar\\nmake_wall").extensions
    ('pillar',)
    >>> scene_language(base, "# ext: pilar\\n", "room.ssl")
    Traceback (most recent call last):
    ...
    sslang.errors.SceneError: room.ssl:1:8: error: unknown extension 'pilar'; did you mean 'pillar'? ...
    """
    entries = pragma_entries(text)
    if not entries:
        return language
    where = Path(path) if path is not None else None
    shown = str(path) if path is not None else "<string>"
    have = set(language.selection) | set(language.extensions)
    extra: list[str] = []
    errors: list[Diagnostic] = []
    for p in entries:
        name = p.name
        if is_path_extension(name) and where is not None and not Path(name).is_absolute():
            name = str(where.parent / name)
        key = _resolved(name) if is_path_extension(name) else name
        if key in have or (is_path_extension(name) and Path(name).stem in language.extensions):
            continue
        try:
            extension_fragment(name)
        except SslangError as e:
            msg = str(e)
            if is_path_extension(p.name) and "not found" in msg:
                msg = f"the '# ext:' comment names {p.name}, which is not there (looked for {name})"
            errors.append(Diagnostic(shown, p.line, p.column, msg, p.source_line))
            continue
        extra.append(name)
        have.add(key)
    if errors:
        raise SceneError(errors)
    if not extra:
        return language
    trusted = [s for s in language.selection if is_path_extension(s) and Path(s).stem not in language.untrusted]
    if trust_pragma is None:
        trust_pragma = pragmas_trusted()
    if trust_pragma:
        trusted += [e for e in extra if is_path_extension(e)]
    try:
        return load_language((*language.selection, *extra), trusted=trusted)
    except SslangError as e:
        first = entries[0]
        raise SceneError([Diagnostic(shown, first.line, first.column, str(e), first.source_line)]) from None


def read_scene_file(
    path: str | Path, language: Language | None = None, *, lenient: bool = False, trust_pragma: bool | None = None
) -> Scene:
    """Read a scene file with ``language`` (base by default) and the extensions its ``# ext:``
    comment names (see :func:`scene_language`). SceneError (bytes that are not UTF-8 included),
    or OSError.

    >>> import tempfile, pathlib
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "s.ssl"
    >>> _ = f.write_text("# ext: pillar\\nmake_pillar, id=4000, shape=round, position_x=0.0, position_y=0.0, "
    ...                  "position_z=0.0, width=0.3, height=2.5\\n")
    >>> read_scene_file(f)[0].command
    'make_pillar'
    """
    lang = language if language is not None else load_language()
    data = read_scene_bytes(path)  # size-capped; a NUL byte (not text) is a located error
    text = data.decode("utf-8", "surrogateescape")  # lines with bytes that are not UTF-8 are reported per line
    try:
        scene = scene_language(lang, text, path, trust_pragma=trust_pragma).reader.read_bytes(
            data, str(path), lenient=lenient
        )
    except SceneError as e:
        raise SceneError(neighbour_hints(e.diagnostics, path)) from None
    if any("unknown command" in getattr(w, "message", "") for w in scene.warnings):
        scene.warnings = tuple(neighbour_hints(scene.warnings, path))
    return scene


_UNKNOWN = re.compile(r"unknown command '(\w+)'")


def neighbour_hints(diagnostics: Sequence[Diagnostic], path: str | Path) -> list[Diagnostic]:
    """The diagnostics of a scene file, where an unknown command that a ``.lark`` file beside the
    scene declares gets the hint to select that file.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "x.lark").write_text('%extend command: make_x\\nmake_x: "make_x" arg{"h", size}\\n')
    >>> bad = Diagnostic(str(d / "s.ssl"), 1, 1, "unknown command 'make_x'", hint="did you mean 'make_door'?")
    >>> neighbour_hints([bad], d / "s.ssl")[0].hint.split(":")[0]
    'x.lark beside this file declares it'
    """
    diagnostics = list(diagnostics)
    path = Path(path)
    wanted = {m.group(1) for d in diagnostics for m in [_UNKNOWN.search(d.message)] if m}
    if not wanted:
        return diagnostics
    found: dict[str, str] = {}
    try:
        larks = sorted(path.parent.glob("*.lark"))[:50]
    except OSError:
        return diagnostics
    for f in larks:
        try:
            text = f.read_text(encoding="utf-8", errors="replace")
        except OSError:
            continue
        for cmd in wanted - found.keys():
            if re.search(rf"^{cmd}\s*:", text, re.M):
                found[cmd] = f.name
    out = []
    for d in diagnostics:
        m = _UNKNOWN.search(d.message)
        if m and m.group(1) in found:
            name = found[m.group(1)]
            hint = f"{name} beside this file declares it: select it with --ext {path.parent / name} or '# ext: {name}'"
            d = dataclasses.replace(d, hint=hint)
        out.append(d)
    return out
