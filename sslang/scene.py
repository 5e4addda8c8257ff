"""Scenes: typed entities in file order, with their source positions.

A :class:`Scene` is what the reader returns and the writer, the tokenizer and
(later) the compiler take. Entities are immutable; ``Entity.replace`` makes a
changed copy.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from .writer import write_scene

if TYPE_CHECKING:
    from .declarations import CommandDecl
    from .language import Language

__all__ = ["SCENE_SUFFIXES", "Entity", "Scene", "scene_paths"]

#: The suffixes of scene files, when a folder of them is read.
SCENE_SUFFIXES = (".ssl", ".txt")


def scene_paths(folder: Path) -> list[Path]:
    """Scene files under a folder (``*.ssl``, ``*.txt``), sorted for a reproducible order.

    >>> import tempfile
    >>> d = Path(tempfile.mkdtemp())
    >>> for name in ("b.ssl", "a.txt", "c.obj"):
    ...     _ = (d / name).write_text("")
    >>> [p.name for p in scene_paths(d)]
    ['a.txt', 'b.ssl']
    """
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix in SCENE_SUFFIXES)


class Entity:
    """One command of a scene: its declaration, its values in canonical order, where it was read.

    >>> from sslang import load_language
    >>> scene = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, "
    ...                              "b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0")
    >>> wall = scene.entities[0]
    >>> wall.command, wall.id, wall["b_x"], wall.line
    ('make_wall', 0, 4.0, 1)
    >>> wall.position("b_x")
    (1, 49)
    """

    __slots__ = ("comment", "decl", "explicit", "line", "source", "values")

    def __init__(
        self,
        decl: CommandDecl,
        values: Sequence[object],
        line: int = 0,
        source: str = "",
        explicit: frozenset[str] | None = None,
        comment: str = "",
    ):
        self.decl = decl
        self.values = values if type(values) is tuple else tuple(values)
        #: 1-based source line (0 when the entity was not read from text)
        self.line = line
        #: the source line, kept to compute value columns on demand
        self.source = source
        #: keys written in the source; None means every required key (and no optional one)
        self.explicit = explicit
        #: an end-of-line comment, without the leading '#'
        self.comment = comment

    @classmethod
    def make(cls, language: Language, command: str, **values: object) -> Entity:
        """Build an entity from keyword values; optional parameters take their defaults.

        >>> from sslang import load_language
        >>> e = Entity.make(load_language(), "make_window", id=2000, wall0_id=0, wall1_id=-1,
        ...                 position_x=1.0, position_y=0.0, position_z=1.5, width=1.0, height=1.2)
        >>> e["wall1_id"]
        -1
        """
        decl = language.command(command)
        out = []
        for p in decl.params:
            if p.key in values:
                out.append(values.pop(p.key))
            elif p.optional:
                out.append(p.default)
            else:
                raise TypeError(f"{command} needs {p.key}=")
        if values:
            raise TypeError(f"{command} has no parameter {', '.join(values)}")
        return cls(decl, out)

    @property
    def command(self) -> str:
        return self.decl.name

    @property
    def id(self) -> int | None:
        """The entity's own id, or None for commands without one (make_prim)."""
        p = self.decl.ident
        return None if p is None else self.values[self.decl.index(p.key)]  # type: ignore[return-value]

    def __getitem__(self, key: str) -> object:
        return self.values[self.decl.index(key)]

    def get(self, key: str, default: object = None) -> object:
        try:
            return self[key]
        except KeyError:
            return default

    @property
    def params(self) -> dict[str, object]:
        """Values by canonical key, in canonical order."""
        return dict(zip(self.decl.keys, self.values, strict=True))

    def is_written(self, key: str) -> bool:
        """Whether the writer spells out ``key`` (optional keys: when given or not default)."""
        p = self.decl.param(key)
        if p is None:
            return False
        if not p.optional:
            return True
        if self.explicit is not None and key in self.explicit:
            return True
        return self[key] != p.default

    def position(self, key: str | None = None) -> tuple[int, int]:
        """(line, column) of the entity, or of the value of ``key`` (columns are 1-based)."""
        if key is None or not self.source:
            return (self.line, 1 + len(self.source) - len(self.source.lstrip()))
        p = self.decl.param(key)
        names = (p.key, *p.aliases) if p else (key,)
        for name in names:
            m = re.search(rf"(?:^|,)\s*{re.escape(name)}\s*=\s*", self.source)
            if m:
                return (self.line, m.end() + 1)
        return (self.line, len(self.source.rstrip()) + 1)

    def replace(self, **changes: object) -> Entity:
        """A copy with some values changed.

        >>> from sslang import load_language
        >>> w = load_language().read("make_wall, id=3, a_x=0.0, a_y=0.0, a_z=0.0, "
        ...                          "b_x=1.0, b_y=0.0, b_z=0.0, height=2.0, thickness=0.0")[0]
        >>> w.replace(height=3.0)["height"]
        3.0
        """
        values = list(self.values)
        for k, v in changes.items():
            values[self.decl.index(k)] = v
        explicit = self.explicit
        if explicit is not None:
            explicit = explicit | {self.decl.params[self.decl.index(k)].key for k in changes}
        return Entity(self.decl, values, self.line, self.source, explicit, self.comment)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Entity):
            return NotImplemented
        return self.decl.name == other.decl.name and self.values == other.values

    def __hash__(self) -> int:
        return hash((self.decl.name, self.values))

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"Entity({self.decl.name}, {inner})"


class Scene:
    """The entities of one scene file, in file order.

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> scene = lang.read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
    ...                   "b_z=0.0, height=2.5, thickness=0.0\\n")
    >>> len(scene), scene.final_newline, [e.command for e in scene]
    (1, True, ['make_wall'])
    """

    __slots__ = ("comments", "entities", "filename", "final_newline", "language", "warnings")

    def __init__(
        self,
        entities: Sequence[Entity],
        language: Language,
        *,
        final_newline: bool = True,
        comments: Sequence[tuple[int, str]] = (),
        filename: str = "<scene>",
        warnings: Sequence[object] = (),
    ):
        self.entities = tuple(entities)
        self.language = language
        self.final_newline = final_newline
        #: full-line comments as (index of the entity they precede, text without '#')
        self.comments = tuple(comments)
        self.filename = filename
        #: diagnostics of severity "warning" found while reading
        self.warnings = tuple(warnings)

    def __iter__(self) -> Iterator[Entity]:
        return iter(self.entities)

    def __len__(self) -> int:
        return len(self.entities)

    def __getitem__(self, i: int) -> Entity:
        return self.entities[i]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scene):
            return NotImplemented
        return self.entities == other.entities

    __hash__ = None  # type: ignore[assignment]

    def of(self, command: str) -> list[Entity]:
        """The entities of one command, in file order.

        >>> from sslang import load_language
        >>> scene = load_language().read("make_wall, id=7, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
        ...                              "b_z=0.0, height=2.5, thickness=0.0")
        >>> [e.id for e in scene.of("make_wall")], scene.of("make_door")
        ([7], [])
        """
        return [e for e in self.entities if e.decl.name == command]

    def find(self, command: str, id: int) -> Entity | None:
        """The entity of ``command`` with that id, or None.

        >>> from sslang import load_language
        >>> scene = load_language().read("make_wall, id=7, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
        ...                              "b_z=0.0, height=2.5, thickness=0.0")
        >>> scene.find("make_wall", 7)["b_x"], scene.find("make_wall", 8)
        (4.0, None)
        """
        return next((e for e in self.entities if e.decl.name == command and e.id == id), None)

    def replace(self, entities: Sequence[Entity]) -> Scene:
        """The same scene (language, newline convention) with other entities."""
        return Scene(entities, self.language, final_newline=self.final_newline, filename=self.filename)

    def canonical(self) -> Scene:
        """The entities in canonical order: the release's order of training targets, derived from the
        declarations (:func:`sslang.transform.canonical_order`).

        >>> from sslang import load_language
        >>> lang = load_language()
        >>> scene = lang.read(
        ...     "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\\n"
        ...     "make_window, id=2001, wall0_id=0, wall1_id=-1, position_x=3.0, position_y=0.0, position_z=1.5, "
        ...     "width=1.0, height=1.0\\n"
        ...     "make_window, id=2000, wall0_id=0, wall1_id=-1, position_x=1.0, position_y=0.0, position_z=1.5, "
        ...     "width=1.0, height=1.0\\n")
        >>> [e.id for e in scene.canonical()]
        [0, 2000, 2001]
        """
        from .transform import canonical_order

        return canonical_order(self)

    def transformed(self, yaw: float = 0.0, translation: Sequence[float] = (0.0, 0.0, 0.0)) -> Scene:
        """The scene rotated by ``yaw`` (radians, about the z axis through the origin), then translated;
        derived from the declarations (see :mod:`sslang.transform`). A command that cannot follow the
        transform is an SslangError naming it.

        >>> from sslang import load_language
        >>> scene = load_language().read("make_bbox, id=3000, class=bed, position_x=1.0, position_y=0.0, "
        ...                              "position_z=0.3, angle_z=0.0, scale_x=2.0, scale_y=1.6, scale_z=0.6")
        >>> box = scene.transformed(yaw=0.5, translation=(0.0, 1.0, 0.0))[0]
        >>> round(box["angle_z"], 6), round(box["position_y"], 6), box["scale_x"]
        (0.5, 1.479426, 2.0)
        """
        from .transform import transform_scene

        return transform_scene(self, yaw, translation)

    def write(self) -> str:
        """The scene as text (see :func:`sslang.writer.write_scene`)."""
        return write_scene(self)

    def __repr__(self) -> str:
        return f"Scene({len(self.entities)} entities, {self.filename})"
