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
from functools import lru_cache
from importlib import metadata, resources
from pathlib import Path
from types import MappingProxyType

from .declarations import CommandDecl, Fragment, read_declarations
from .errors import SslangError, suggest

__all__ = [
    "ENTRY_POINT_GROUP",
    "available_extensions",
    "base_commands",
    "base_fragments",
    "extension_commands",
    "extension_fragment",
    "pragma_extensions",
]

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


def extension_fragment(name: str) -> Fragment:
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


@lru_cache(maxsize=1)
def base_commands() -> MappingProxyType[str, CommandDecl]:
    """The base language's commands as declared, before any extension (the release's types
    and entity order derive from them).

    >>> list(base_commands())
    ['make_wall', 'make_door', 'make_window', 'make_bbox']
    """
    commands, _types = read_declarations(base_fragments())
    return MappingProxyType({c.name: c for c in commands})
