"""Writing scenes back to text.

The writer emits the canonical form: ", " and "=" separators, keys in declared
order, floats as Python's repr, `\\n` line ends, no blank lines. Real ASE files
are already canonical, so reading and writing one gives back the same bytes
(including whether the file ends with a newline). Comments are kept.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .scene import Entity, Scene

__all__ = ["write_entity", "write_scene"]


def write_entity(entity: Entity) -> str:
    """One entity as a canonical line (without the line end).

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> line = ("make_bbox, id=3000, class=lamp, position_x=-1.5, position_y=1.8, position_z=0.5, "
    ...         "angle_z=0.0, scale_x=0.3, scale_y=0.3, scale_z=1.0")
    >>> write_entity(lang.read(line)[0]) == line
    True
    """
    decl = entity.decl
    parts = [decl.name]
    explicit = entity.explicit
    for p, v in zip(decl.params, entity.values, strict=True):
        if p.optional and v == p.default and (explicit is None or p.key not in explicit):
            continue
        parts.append(f"{p.key}={p.type.format(v)}")
    line = ", ".join(parts)
    if entity.comment:
        line += "  #" + entity.comment
    return line


def write_scene(scene: Scene, *, final_newline: bool | None = None) -> str:
    """The whole scene as text; ``final_newline`` defaults to what the source had.

    >>> from sslang import load_language
    >>> text = ("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=1e-05, b_y=0.0, b_z=0.0, "
    ...         "height=2.5, thickness=0.0")
    >>> write_scene(load_language().read(text)) == text
    True
    """
    comments: dict[int, list[str]] = {}
    for index, text in scene.comments:
        comments.setdefault(index, []).append(text)
    lines: list[str] = []
    for i, e in enumerate(scene.entities):
        lines.extend("#" + c for c in comments.pop(i, ()))
        lines.append(write_entity(e))
    for rest in sorted(comments):
        lines.extend("#" + c for c in comments[rest])
    out = "\n".join(lines)
    newline = scene.final_newline if final_newline is None else final_newline
    if newline and lines:
        out += "\n"
    return out
