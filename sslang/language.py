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

import hashlib
import importlib.util
import re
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
    pragma_extensions,
)
from .declarations import CommandDecl, Fragment, read_declarations
from .errors import DeclarationError, Diagnostic, SslangError, suggest
from .reader import Reader
from .tokenizer import Tokenizer, make_tokenizer
from .values import ValueType

if TYPE_CHECKING:
    from .scene import Scene

# The catalogue's names are re-exported: they were documented here first.
__all__ = [
    "ENTRY_POINT_GROUP",
    "Language",
    "available_extensions",
    "build_language",
    "extension_commands",
    "load_language",
    "pragma_extensions",
    "read_scene",
]

_HASH_VERSION = b"sslang-language-1\n"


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


def _import_module(name: str) -> ModuleType:
    """A dotted module, or a ``.py`` file beside a user's ``.lark`` (under a private, path-unique name)."""
    if name.endswith(".py") or "/" in name or "\\" in name:
        path = Path(name)
        key = f"sslang_user_ext_{path.stem}_{zlib.crc32(str(path.resolve()).encode()):08x}"
        spec = importlib.util.spec_from_file_location(key, path)
        if spec is None or spec.loader is None:
            raise SslangError(f"cannot load extension module {name}")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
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


def load_language(extensions: Iterable[str] = ()) -> Language:
    """The base language plus the named extensions (names, ``.lark`` paths or entry points).

    Languages are cached: the same selection returns the same object.

    >>> load_language(["door_state"]).command("make_door").keys[-3:]
    ('open_degree', 'hinge_side', 'open_direction')
    """
    return _load(tuple(extensions))


@lru_cache(maxsize=64)
def _load(extensions: tuple[str, ...]) -> Language:
    # Each extension once, in the order first named.
    fragments = base_fragments() + [extension_fragment(e) for e in dict.fromkeys(extensions)]
    return build_language(fragments, tuple(f.extension for f in fragments if f.extension))


def build_language(fragments: Sequence[Fragment], extensions: tuple[str, ...] = ()) -> Language:
    """A Language from explicit fragments (tests and tools that assemble their own)."""
    commands, types = read_declarations(fragments)
    h = hashlib.sha256(_HASH_VERSION)
    for f in fragments:
        h.update(f.text.encode("utf-8"))
        h.update(b"\0")
    lang = Language(
        fragments=tuple(fragments),
        extensions=extensions,
        commands=MappingProxyType({c.name: c for c in commands}),
        types=MappingProxyType(dict(types)),
        hash=h.hexdigest(),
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
