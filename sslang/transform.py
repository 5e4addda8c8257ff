"""Rigid transforms of scene programs (a yaw about z, then a translation), derived from the declarations.

What each parameter does under the transform follows from its declared type, so every command,
a user's included, gets it without code:

- ``coord{axis}`` parameters whose keys share a prefix (``a_x, a_y, a_z``; ``c1_x, c1_y``) form a
  point: x and y rotate together, and every coordinate is translated along its axis;
- parameters of the ``angle`` type (a yaw, e.g. ``angle_z``) add the yaw, wrapped into (-π, π]
  when the sum leaves the declared range; ``angle_x`` / ``angle_y`` (tilts, applied before the yaw
  as ``Rz @ Ry @ Rx``) and other angles (relative to a host, e.g. a door's ``open_degree``) stay;
- sizes, lengths, labels, enumerations, integers and references stay.

:func:`canonical_order` sorts a scene's entities the way the release sorts its training targets,
again from the declarations alone: within each command, by the ``coord{axis}`` points in declared
order, each compared as (z, y, x) at its resolution (a wall by its ``a`` then its ``b`` corner,
a door by its centre). A model trained on such targets never has to guess which of N walls the
file happened to list first.

A command that cannot follow a yaw is refused with an :class:`~sslang.errors.SslangError` naming it:
a lone x or y coordinate (no partner to rotate with), or an axis-aligned box (``size_x`` /
``size_y`` without a yaw parameter) under a yaw that is not a multiple of 90° (quarter turns swap
its x and y sizes).

>>> import math
>>> from sslang import load_language
>>> scene = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, "
...                              "height=2.5, thickness=0.0")
>>> w = transform_scene(scene, yaw=math.pi / 2, translation=(1.0, 0.0, 0.5))[0]
>>> [round(w[k], 6) for k in ("a_x", "a_y", "a_z", "b_x", "b_y", "b_z", "height")]
[1.0, 0.0, 0.5, 1.0, 4.0, 0.5, 2.5]
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

from .errors import SslangError
from .values import Real

if TYPE_CHECKING:
    from .declarations import CommandDecl
    from .scene import Entity, Scene

__all__ = [
    "CommandTransform",
    "canonical_order",
    "command_transform",
    "sort_key",
    "transform_entity",
    "transform_scene",
]

#: The type whose parameters are yaws about z.
YAW_TYPE = "angle"
_QUARTER_TOL = 1e-9


@dataclass(frozen=True)
class CommandTransform:
    """How one command's parameters follow a transform (indices into its canonical parameters)."""

    command: str
    points: tuple[tuple[int, int], ...]  # (x index, y index) pairs that rotate together
    shifts: tuple[tuple[int, int], ...]  # (index, axis 0/1/2) of every coordinate
    yaws: tuple[tuple[int, float, float], ...]  # (index, min, max) of every yaw parameter
    swaps: tuple[tuple[int, int], ...]  # (size_x, size_y) of an axis-aligned box: swapped by quarter turns
    lone: tuple[str, ...]  # coordinates without a partner: the command cannot rotate

    def check(self, yaw: float) -> None:
        """SslangError when this command cannot follow ``yaw``."""
        if yaw == 0.0:
            return
        if self.lone:
            raise SslangError(
                f"{self.command} cannot be rotated: {', '.join(self.lone)} has no partner coordinate "
                "to rotate with (declare x and y with the same prefix, e.g. pos_x and pos_y)"
            )
        if self.swaps and _quarters(yaw) is None:
            raise SslangError(
                f"{self.command} is an axis-aligned box (sizes along x and y, no yaw parameter): "
                f"it can only be rotated by multiples of 90 degrees, not {math.degrees(yaw):g}"
            )


def _quarters(yaw: float) -> int | None:
    q = yaw / (math.pi / 2)
    r = round(q)
    return int(r) % 4 if abs(q - r) < _QUARTER_TOL * max(1.0, abs(q)) else None


def _prefix(key: str, axis: str) -> str:
    return key[:-2] if key.endswith(f"_{axis}") else key


def _coordinate_groups(decl: CommandDecl) -> dict[str, dict[str, int]]:
    """The ``coord{axis}`` parameters grouped into points by key prefix: {prefix: {axis: index}}."""
    groups: dict[str, dict[str, int]] = {}
    for i, p in enumerate(decl.params):
        if isinstance(p.type, Real) and p.type.axis:
            groups.setdefault(_prefix(p.key, p.type.axis), {})[p.type.axis] = i
    return groups


@lru_cache(maxsize=256)
def command_transform(decl: CommandDecl) -> CommandTransform:
    """The transform rules of a command, derived from its declaration.

    >>> from sslang import load_language
    >>> t = command_transform(load_language().command("make_bbox"))
    >>> t.points, t.yaws[0][0], t.swaps
    (((2, 3),), 5, ())
    """
    groups = _coordinate_groups(decl)
    shifts = []
    yaws = []
    sizes: dict[str, int] = {}
    for i, p in enumerate(decl.params):
        t = p.type
        if not isinstance(t, Real):
            continue
        if t.axis:
            shifts.append((i, "xyz".index(t.axis)))
        elif t.unit == "rad":
            if t.name == YAW_TYPE and not p.key.endswith(("_x", "_y")):
                yaws.append((i, t.min, t.max))
        elif t.unit == "m" and p.key.endswith(("_x", "_y")):
            sizes[p.key[-1]] = i
    points = []
    lone = []
    for axes in groups.values():
        if "x" in axes and "y" in axes:
            points.append((axes["x"], axes["y"]))
        elif "x" in axes or "y" in axes:
            lone.append(decl.params[axes.get("x", axes.get("y", 0))].key)
    swaps = ((sizes["x"], sizes["y"]),) if not yaws and "x" in sizes and "y" in sizes else ()
    return CommandTransform(decl.name, tuple(points), tuple(shifts), tuple(yaws), swaps, tuple(lone))


def transform_entity(entity: Entity, yaw: float = 0.0, translation: Sequence[float] = (0.0, 0.0, 0.0)) -> Entity:
    """The entity rotated by ``yaw`` (radians, about the z axis through the origin), then translated."""
    rules = command_transform(entity.decl)
    rules.check(yaw)
    values = list(entity.values)
    c, s = math.cos(yaw), math.sin(yaw)
    for ix, iy in rules.points:
        x, y = float(values[ix]), float(values[iy])  # type: ignore[arg-type]
        values[ix], values[iy] = c * x - s * y, s * x + c * y
    for i, axis in rules.shifts:
        values[i] = float(values[i]) + float(translation[axis])  # type: ignore[arg-type]
    for i, lo, hi in rules.yaws:
        a = float(values[i]) + yaw  # type: ignore[arg-type]
        if not lo <= a <= hi:
            a = math.pi - (math.pi - a) % (2 * math.pi)  # into (-pi, pi]
        values[i] = a
    if rules.swaps and yaw != 0.0 and _quarters(yaw) in (1, 3):
        for ix, iy in rules.swaps:
            values[ix], values[iy] = values[iy], values[ix]
    return type(entity)(entity.decl, values, entity.line, "", entity.explicit, entity.comment)


def transform_scene(scene: Scene, yaw: float = 0.0, translation: Sequence[float] = (0.0, 0.0, 0.0)) -> Scene:
    """Every entity of ``scene`` through :func:`transform_entity` (what ``Scene.transformed`` does).

    Every command is checked before any is changed, so a refusal names the first command that
    cannot follow the transform.
    """
    if len(translation) != 3:
        raise ValueError(f"translation needs 3 components, got {len(translation)}")
    for decl in {e.decl.name: e.decl for e in scene}.values():
        command_transform(decl).check(yaw)
    return scene.replace([transform_entity(e, yaw, translation) for e in scene])


@lru_cache(maxsize=256)
def _sort_fields(decl: CommandDecl) -> tuple[tuple[int, float], ...]:
    """(index, resolution) of the coordinates a command's entities sort by: each point's z, y, x."""
    out = []
    for axes in _coordinate_groups(decl).values():
        for axis in "zyx":
            if axis in axes:
                i = axes[axis]
                out.append((i, float(decl.params[i].type.resolution) or 1e-6))  # type: ignore[attr-defined]
    return tuple(out)


def sort_key(entity: Entity) -> tuple[int, ...]:
    """The key :func:`canonical_order` sorts ``entity`` by within its command: its points as (z, y, x),
    in steps of each coordinate's resolution (so that values within a step tie, as their tokens do).

    >>> from sslang import load_language
    >>> w = load_language().read("make_wall, id=0, a_x=1.0, a_y=2.0, a_z=0.0, b_x=1.0, b_y=0.0, b_z=0.0, "
    ...                          "height=2.5, thickness=0.0")[0]
    >>> sort_key(w)
    (0, 40, 20, 0, 0, 20)
    """
    return tuple(round(float(entity.values[i]) / res) for i, res in _sort_fields(entity.decl))  # type: ignore[arg-type]


def canonical_order(scene: Scene) -> Scene:
    """``scene`` with each command's entities sorted by :func:`sort_key` (ties keep file order), and
    the commands in file order of their first entity. Ids and references are unchanged; the
    native tokenizer renumbers references by emission order, so a door still names its wall.

    >>> from sslang import load_language
    >>> scene = load_language().read(
    ...     "make_wall, id=0, a_x=4.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=3.0, b_z=0.0, height=2.5, thickness=0.0\\n"
    ...     "make_wall, id=1, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\\n")
    >>> [e.id for e in canonical_order(scene)]
    [1, 0]
    """
    first: dict[str, int] = {}
    for k, e in enumerate(scene.entities):
        first.setdefault(e.decl.name, k)
    order = sorted(
        range(len(scene.entities)), key=lambda k: (first[scene.entities[k].decl.name], sort_key(scene.entities[k]), k)
    )
    return scene.replace([scene.entities[k] for k in order])
