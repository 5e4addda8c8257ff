"""The catalogue of declarations: the base grammar files, the extensions that can be
selected (bundled, by ``.lark`` path, or through an entry point), and the ``# ext:``
pragma of scene files. It reads declaration files; the Language is built from them
in :mod:`sslang.language`.

>>> [f.name for f in base_fragments()][:2]
['grammar/sslang.lark', 'grammar/types.lark']
>>> extension_commands()["make_prim"]
'prim'
"""

from __future__ import annotations

import importlib.util
import re
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata, resources
from pathlib import Path
from types import MappingProxyType

from .declarations import CommandDecl, Fragment, read_declarations
from .errors import SslangError, suggest

__all__ = [
    "ENTRY_POINT_GROUP",
    "Pragma",
    "available_extensions",
    "base_commands",
    "base_fragments",
    "extension_commands",
    "extension_fragment",
    "is_path_extension",
    "module_source",
    "pragma_entries",
    "pragma_extensions",
]

#: Longest extension name or path accepted (longer ones are an error, not an OS failure).
MAX_NAME = 255

#: Third-party extension packages register here: ``name = "pkg.module"``, with the
#: declaration ``module.lark`` beside ``module.py``.
ENTRY_POINT_GROUP = "sslang.extensions"


def base_fragments() -> list[Fragment]:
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
            text = extension_fragment(name).text
        except SslangError:
            continue
        for m in re.finditer(r"^(%override\s+)?(make_\w+)\s*:(.*)$", text, re.M):
            if not m.group(1):
                out.setdefault(m.group(2), name)
            for key in re.findall(r'(?:arg|opt)\{"(\w+)"', m.group(3)):
                out.setdefault(f"{m.group(2)}.{key}", name)
    return out


_PRAGMA = re.compile(r"#\s*ext:\s*([\w\s./\\-]*)")


@dataclass(frozen=True)
class Pragma:
    """One extension named by a scene's ``# ext:`` comment, and where (1-based line and column)."""

    name: str
    line: int
    column: int
    source_line: str


def pragma_entries(text: str) -> list[Pragma]:
    """The extensions a scene names in its leading ``# ext:`` comment, with their positions.

    >>> [(p.name, p.line, p.column) for p in pragma_entries("# a room\\n# ext: prim  stairs.lark\\nmake_wall")]
    [('prim', 2, 8), ('stairs.lark', 2, 14)]
    """
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        if not s.startswith("#"):
            break
        m = _PRAGMA.match(s)
        if m:
            lead = len(line) - len(line.lstrip())
            return [
                Pragma(w.group(0), n, lead + m.start(1) + w.start() + 1, line) for w in re.finditer(r"\S+", m.group(1))
            ]
    return []


def pragma_extensions(text: str) -> tuple[str, ...]:
    """Extensions a scene file names in a leading comment, ``# ext: prim door_state``.

    Only comment lines before the first command count.

    >>> pragma_extensions("# ext: prim door_state\\nmake_wall, id=0")
    ('prim', 'door_state')
    """
    return tuple(p.name for p in pragma_entries(text))


def is_path_extension(name: str) -> bool:
    """Whether an extension is named by its ``.lark`` file (its Python is then user code from
    that folder, not an installed package).

    >>> is_path_extension("prim"), is_path_extension("examples/stairs/stairs.lark")
    (False, True)
    """
    return name.endswith(".lark") or "/" in name or "\\" in name


def _read_declaration(path: Path, shown: str) -> str:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SslangError(f"{shown}: cannot read the extension ({e.strerror or e})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise SslangError(
            f"{shown}:{line}:{col}: error: the declaration file is not UTF-8 (byte 0x{data[e.start]:02x})"
        ) from None


def extension_fragment(name: str) -> Fragment:
    """The declaration of one extension: a bundled name, an entry point, or a ``.lark`` path
    (with the ``.py`` of the same stem beside it as its module). SslangError when it cannot be
    found or read.

    >>> extension_fragment("pillar").module
    'sslang.extensions.pillar'
    """
    if len(name) > MAX_NAME:
        raise SslangError(f"extension name too long ({len(name)} characters; at most {MAX_NAME}): {name[:40]}…")
    path = Path(name)
    if is_path_extension(name):
        try:
            found = path.is_file()
        except OSError as e:
            raise SslangError(f"extension file {name}: {e.strerror or e}") from None
        if not found:
            raise SslangError(f"extension file not found: {name}")
        module = path.with_suffix(".py")
        return Fragment(str(path), _read_declaration(path, name), path.stem, str(module) if module.is_file() else "")
    if not re.fullmatch(r"[A-Za-z_][\w.-]*", name):
        known = list(available_extensions())
        raise SslangError(f"unknown extension '{name}' (available: {', '.join(known)}, or a .lark path)")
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
            return Fragment(str(lark_file), _read_declaration(lark_file, str(lark_file)), name, ep.value)
    known = list(available_extensions())
    hint = suggest(name, known)
    raise SslangError(
        f"unknown extension '{name}'" + (f"; {hint}" if hint else "") + f" (available: {', '.join(known)})"
    )


def module_source(fragment: Fragment) -> bytes:
    """The Python source behind an extension, as the language hash covers it: for a ``.lark``
    path, every ``*.py`` in its folder (the module and the helpers it may import); for a bundled
    or entry-point module, its file. Empty when the extension has no module. Read, never run.

    >>> b"GEOMETRY" in module_source(extension_fragment("pillar"))
    True
    >>> module_source(base_fragments()[0])
    b''
    """
    if not fragment.module:
        return b""
    if is_path_extension(fragment.module):
        folder = Path(fragment.module).parent
        out = []
        for f in sorted(folder.glob("*.py")):
            try:
                out.append(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
            except OSError:
                continue
        return b"".join(out)
    try:
        spec = importlib.util.find_spec(fragment.module)
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.origin or not Path(spec.origin).is_file():
        return fragment.module.encode()
    return Path(spec.origin).read_bytes()


@lru_cache(maxsize=1)
def base_commands() -> MappingProxyType[str, CommandDecl]:
    """The base language's commands as declared, before any extension (the release's types
    and entity order derive from them).

    >>> list(base_commands())
    ['make_wall', 'make_door', 'make_window', 'make_bbox']
    """
    commands, _types = read_declarations(base_fragments())
    return MappingProxyType({c.name: c for c in commands})
