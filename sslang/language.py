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
from importlib import metadata, resources
from pathlib import Path
from types import MappingProxyType, ModuleType
from typing import TYPE_CHECKING

from lark import Lark
from lark.exceptions import GrammarError

from .declarations import CommandDecl, Fragment, read_declarations
from .errors import DeclarationError, Diagnostic, SslangError, suggest
from .values import ValueType

if TYPE_CHECKING:
    from .reader import Reader
    from .scene import Scene

__all__ = ["ENTRY_POINT_GROUP", "Language", "available_extensions", "load_language"]

#: Third-party extension packages register here: ``name = "pkg.module"``, with the
#: declaration ``module.lark`` beside ``module.py``.
ENTRY_POINT_GROUP = "sslang.extensions"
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
        from .reader import Reader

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

    def tokenizer(self, profile: str = "native", **options: object):
        """The tokenizer of a profile ("native" or "ase"), built once per option set."""
        from .tokenizer import make_tokenizer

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


def _base_fragments() -> list[Fragment]:
    root = resources.files("sslang.grammar")
    names = sorted(p.name for p in root.iterdir() if p.name.endswith(".lark"))
    first = ["sslang.lark", "types.lark"]
    ordered = first + [n for n in names if n not in first]
    return [Fragment(f"grammar/{n}", root.joinpath(n).read_text(encoding="utf-8")) for n in ordered]


def available_extensions() -> dict[str, str]:
    """Extension names usable with ``--ext``, and where each is declared.

    >>> available_extensions()["prim"]
    'extensions/prim.lark'
    """
    out = {}
    root = resources.files("sslang.extensions")
    for p in sorted(root.iterdir(), key=lambda p: p.name):
        if p.name.endswith(".lark"):
            out[p.name[:-5]] = f"extensions/{p.name}"
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        out.setdefault(ep.name, f"entry point {ep.value}")
    return out


@lru_cache(maxsize=1)
def extension_commands() -> dict[str, str]:
    """Commands (``make_x``) and parameters (``make_x.key``) declared by the known extensions,
    and the extension that declares each: for "select it with --ext prim" hints when a file
    uses a command or a key of an extension that is not selected."""
    out: dict[str, str] = {}
    for name in available_extensions():
        try:
            text = _extension_fragment(name).text
        except SslangError:
            continue
        for m in re.finditer(r"^(%override\s+)?(make_\w+)\s*:(.*)$", text, re.M):
            if not m.group(1):
                out.setdefault(m.group(2), name)
            for key in re.findall(r'(?:arg|opt)\{"(\w+)"', m.group(3)):
                out.setdefault(f"{m.group(2)}.{key}", name)
    return out


_PRAGMA = re.compile(r"#\s*ext:\s*([\w\s./\\-]*)")


def pragma_extensions(text: str) -> tuple[str, ...]:
    """Extensions a scene file names in a leading comment, ``# ext: prim door_state``.

    Only comment lines before the first command count.

    >>> pragma_extensions("# ext: prim door_state\\nmake_wall, id=0")
    ('prim', 'door_state')
    """
    for line in text.splitlines():
        s = line.strip()
        if not s:
            continue
        if not s.startswith("#"):
            break
        m = _PRAGMA.match(s)
        if m:
            return tuple(m.group(1).split())
    return ()


def _extension_fragment(name: str) -> Fragment:
    path = Path(name)
    if name.endswith(".lark") or "/" in name or "\\" in name:
        if not path.is_file():
            raise SslangError(f"extension file not found: {name}")
        module = path.with_suffix(".py")
        return Fragment(str(path), path.read_text(encoding="utf-8"), path.stem, str(module) if module.is_file() else "")
    root = resources.files("sslang.extensions")
    res = root.joinpath(f"{name}.lark")
    if res.is_file():
        has_module = root.joinpath(f"{name}.py").is_file()
        return Fragment(
            f"extensions/{name}.lark",
            res.read_text(encoding="utf-8"),
            name,
            f"sslang.extensions.{name}" if has_module else "",
        )
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == name:
            spec = importlib.util.find_spec(ep.value)
            if spec is None or spec.origin is None:
                raise SslangError(f"extension '{name}': module {ep.value} not found")
            lark_file = Path(spec.origin).with_suffix(".lark")
            if not lark_file.is_file():
                raise SslangError(f"extension '{name}': no declaration {lark_file}")
            return Fragment(str(lark_file), lark_file.read_text(encoding="utf-8"), name, ep.value)
    known = list(available_extensions())
    hint = suggest(name, known)
    raise SslangError(
        f"unknown extension '{name}'" + (f"; {hint}" if hint else "") + f" (available: {', '.join(known)})"
    )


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
    fragments = _base_fragments() + [_extension_fragment(e) for e in dict.fromkeys(extensions)]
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
