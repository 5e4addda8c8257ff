"""How ``sslang eval`` scores each command of a language, derived from its declaration and geometry.

Every command of the language is scored, or said not to be:

- the paper's classes keep their definitions exactly: walls, doors and windows as planar quads
  (:mod:`sslang.metrics.corners`), objects (``make_bbox``) by 3D IoU per class label; the bundled
  extensions keep theirs (curved walls, wall prims, pillars as layout; ``make_prim`` as parts);
- any other command is **layout-like** when it is a wall or refers to one (a ``ref`` to a
  wall-like command: it hangs on, stands against or is cut into a wall), and is then scored by
  entity distance over the 8 corners of its oriented bounding box; otherwise it is
  **object-like**, scored by the 3D IoU of that oriented box, one class per command;
- by default that box comes from the command's compiled geometry: the parts its ``GEOMETRY``
  gives for the entity, boxed in the frame of its first part (so a yawed desk keeps its yaw);
- the command's module may override this with ``METRIC = {"make_x": ...}`` beside ``GEOMETRY``:
  a :class:`Metric`, the string ``"layout"`` or ``"object"`` (the default box, that kind), or
  ``None``: deliberately not scored (eval says so). A command whose ``GEOMETRY`` is ``None``
  has no solid and is not scored either.

Derived classes are named by the command without ``make_`` (``make_radiator`` → ``radiator``),
or by the whole command name where that would clash with an object label or another class.

>>> from sslang import load_language
>>> sc = scoring(load_language(["pillar", "prim"]))
>>> sc.kind("make_pillar"), sc.kind("make_bbox"), sc.kind("make_prim")
('layout', 'object', 'parts')
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Literal

import numpy as np

from ..errors import SceneError, SslangError
from ..language import user_code_failure
from ..scene import Entity, Scene
from ..values import Label, Ref
from .corners import LAYOUT_CLASSES

if TYPE_CHECKING:
    from ..language import Language
    from ..mesh.context import Context

__all__ = [
    "PAPER_COMMANDS",
    "DerivedGeometry",
    "Metric",
    "Scoring",
    "box_corners",
    "box_iou_any",
    "derived_geometry",
    "oriented_box",
    "scoring",
]

Kind = Literal["layout", "object"]
#: An oriented box: centre (3,), rotation (3, 3) whose columns are the box's axes, full sizes (3,).
Box = tuple[np.ndarray, np.ndarray, np.ndarray]

#: Commands whose metric is the paper's (or a bundled extension's) and that METRIC cannot change.
PAPER_COMMANDS = ("make_wall", "make_door", "make_window", "make_bbox")
_BUILTIN_PARTS = "make_prim"


@dataclass(frozen=True)
class Metric:
    """How one command is scored (an entry of an extension module's ``METRIC``).

    ``kind`` "layout": entity distance over the point set ``points(entity, ctx)`` gives, an (K, 3)
    array in metres (K the same for every entity of the command); "object": 3D IoU of the box
    ``box(entity, ctx)`` gives, ``(centre, rotation, size)``. Leave the function out for the
    default (the oriented bounding box of the entity's geometry). ``ordered``: compare points in
    their order (forwards or reversed, two rows of K/2), not under the best pairing. ``name``:
    the class name in eval's tables.

    >>> Metric("layout").kind
    'layout'
    """

    kind: Kind
    points: Callable[[Entity, Context], np.ndarray] | None = None
    box: Callable[[Entity, Context], Box] | None = None
    ordered: bool = False
    name: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("layout", "object"):
            raise SslangError(f"Metric kind must be 'layout' or 'object' (got {self.kind!r})")


@dataclass(frozen=True)
class Scoring:
    """The scoring of every command of a language: built in, derived, or not scored (and why)."""

    builtin: dict[str, str]  # command -> "layout" | "object" | "parts" (the paper's and bundled)
    derived: dict[str, Metric]  # command -> how it is scored
    class_name: dict[str, str]  # derived command -> its class name
    not_scored: dict[str, str]  # command -> why not
    geometry: dict[str, Callable] = field(default_factory=dict, repr=False)

    def kind(self, command: str) -> str | None:
        """ "layout", "object", "parts", or None (not scored)."""
        if command in self.builtin:
            return self.builtin[command]
        m = self.derived.get(command)
        return None if m is None else m.kind


@lru_cache(maxsize=64)
def scoring(language: Language) -> Scoring:
    """How every command of ``language`` is scored (see the module docstring).

    Imports the extensions' modules when a command needs its ``METRIC`` or its geometry: a
    path-named extension that only a ``# ext:`` comment selected is refused
    (:class:`~sslang.language.ExtensionCodeRefused`).
    """
    builtin: dict[str, str] = {}
    for c in language.commands:
        if c in LAYOUT_CLASSES:
            builtin[c] = "layout"
        elif c == "make_bbox":
            builtin[c] = "object"
        elif c == _BUILTIN_PARTS:
            builtin[c] = "parts"
    others = [c for c in language.commands if c not in builtin]
    overrides: dict[str, object] = {}
    if others or language.modules:
        for _ext, mod in language.extension_modules():
            overrides.update(getattr(mod, "METRIC", {}) or {})
    derived: dict[str, Metric] = {}
    not_scored: dict[str, str] = {}
    geometry: dict[str, Callable] = {}
    table = None
    for c in language.commands:
        if c in PAPER_COMMANDS or (c not in overrides and c in builtin):
            continue
        decl = language.commands[c]
        where = f"{decl.file}:{decl.line}"
        if c in overrides:
            v = overrides[c]
            if v is None:
                builtin.pop(c, None)
                not_scored[c] = "its module's METRIC maps it to None"
                continue
            if isinstance(v, str):
                v = Metric(v)  # type: ignore[arg-type]
            if not isinstance(v, Metric):
                raise SslangError(
                    f"{where}: METRIC['{c}'] is {type(v).__name__}; expected a Metric, 'layout', 'object' or None"
                )
            builtin.pop(c, None)
            metric = v
        else:
            metric = Metric("layout" if _layout_like(language, c) else "object")
        needs_geometry = (metric.kind == "layout" and metric.points is None) or (
            metric.kind == "object" and metric.box is None
        )
        if needs_geometry:
            if table is None:
                from ..mesh.compiler import geometry_table

                table = geometry_table(language)
            fn = table.get(c)
            if fn is None:
                not_scored[c] = "it has no geometry (GEOMETRY maps it to None) and no METRIC"
                continue
            geometry[c] = fn
        derived[c] = metric
    names = _class_names(language, derived)
    return Scoring(builtin, derived, names, not_scored, geometry)


def _layout_like(language: Language, command: str) -> bool:
    """A wall (a floor line a→b and a height, as the compiler's ``is_wall_like``), or a command
    that refers to one."""
    walls = {c for c, d in language.commands.items() if set(_WALL_KEYS) <= set(d.keys)}
    if command in walls:
        return True
    return any(isinstance(p.type, Ref) and p.type.command in walls for p in language.commands[command].params)


_WALL_KEYS = ("a_x", "a_y", "b_x", "b_y", "height")


def _class_names(language: Language, derived: dict[str, Metric]) -> dict[str, str]:
    taken = set(LAYOUT_CLASSES.values()) | {"cuboid", "cylinder"}
    for d in language.commands.values():
        for p in d.params:
            if isinstance(p.type, Label):
                taken |= set(p.type.vocabulary)
    out = {}
    for c, m in derived.items():
        name = m.name or (c[5:] if c.startswith("make_") else c)
        if name in taken or name in out.values():
            name = c
        out[c] = name
    return out


# -- the default: the oriented bounding box of an entity's geometry ------------------------------


def _part_points(p) -> np.ndarray:
    """World points bounding one Part (its box corners, or its prism's outline top and bottom)."""
    if p.shape == "prism":
        poly = np.asarray(p.polygon, dtype=float)
        h = p.size[2]
        local = np.concatenate([np.c_[poly, np.zeros(len(poly))], np.c_[poly, np.full(len(poly), h)]])
    else:
        sx, sy, sz = p.size
        hx, hy = (sx / 2, sy / 2) if p.shape == "box" else (sx, sy)  # a cylinder's size is (r, r, h)
        hz = sz / 2
        local = np.array([[x, y, z] for z in (-hz, hz) for y in (-hy, hy) for x in (-hx, hx)])
    return local @ np.asarray(p.rotation, dtype=float).T + np.asarray(p.center, dtype=float)


def oriented_box(parts: Sequence) -> Box:
    """The box around ``parts`` (Parts of :mod:`sslang.mesh.geometry`), in the frame of the first.

    >>> from sslang.mesh.geometry import box, yaw_matrix
    >>> c, r, s = oriented_box([box((1.0, 0.0, 0.5), (2.0, 1.0, 1.0), yaw_matrix(0.3))])
    >>> c.round(3).tolist(), s.round(3).tolist()
    ([1.0, 0.0, 0.5], [2.0, 1.0, 1.0])
    """
    r = np.asarray(parts[0].rotation, dtype=float)
    pts = np.concatenate([_part_points(p) for p in parts])
    local = pts @ r  # coordinates along the frame's axes (the columns of r)
    lo, hi = local.min(axis=0), local.max(axis=0)
    return r @ ((lo + hi) / 2), r, hi - lo


def box_corners(b: Box) -> np.ndarray:
    """The 8 corners of an oriented box, bottom four then top four, shape (8, 3)."""
    c, r, s = b
    signs = np.array([[sx, sy, sz] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)], dtype=float)
    return c + (signs * (np.asarray(s) / 2)) @ r.T


@dataclass
class DerivedGeometry:
    """The derived classes of one scene: layout point sets and object boxes, by class name."""

    layout: dict[str, np.ndarray] = field(default_factory=dict)  # (N, K, 3)
    ordered: set[str] = field(default_factory=set)
    objects: dict[str, list[Box]] = field(default_factory=dict)
    #: commands of the scene that are not scored: command -> (why, how many entities)
    not_scored: dict[str, tuple[str, int]] = field(default_factory=dict)


def derived_geometry(scene: Scene | Sequence[Entity], language: Language | None = None) -> DerivedGeometry:
    """The point sets and boxes of every entity of a derived (non-paper) class of ``scene``.

    What goes wrong in an extension's GEOMETRY or METRIC is a SceneError located at the entity.
    """
    entities = list(scene)
    out = DerivedGeometry()
    if not entities:
        return out
    lang = language or (scene.language if isinstance(scene, Scene) else None)
    if lang is None:
        lang = _language_of(entities)
    sc = scoring(lang)
    if sc.not_scored:
        for e in entities:
            why = sc.not_scored.get(e.command)
            if why:
                out.not_scored[e.command] = (why, out.not_scored.get(e.command, ("", 0))[1] + 1)
    mine = [e for e in entities if e.command in sc.derived]
    if not mine:
        return out
    from ..mesh.compiler import geometry_parts
    from ..mesh.context import CompileOptions, Context

    s = scene if isinstance(scene, Scene) else Scene(entities, lang)
    ctx = Context(s, CompileOptions())
    layout: dict[str, list[np.ndarray]] = {}
    for e in mine:
        m = sc.derived[e.command]
        name = sc.class_name[e.command]
        if m.kind == "layout":
            if m.points is not None:
                pts = np.asarray(_call(m.points, e, ctx, s.filename, "points"), dtype=float).reshape(-1, 3)
            else:
                parts = geometry_parts(sc.geometry[e.command], e, ctx)
                if not parts:
                    continue
                pts = box_corners(oriented_box(parts))
            layout.setdefault(name, []).append(pts)
            if m.ordered:
                out.ordered.add(name)
        else:
            if m.box is not None:
                c, r, size = _call(m.box, e, ctx, s.filename, "box")
                b = (np.asarray(c, dtype=float), np.asarray(r, dtype=float), np.asarray(size, dtype=float))
            else:
                parts = geometry_parts(sc.geometry[e.command], e, ctx)
                if not parts:
                    continue
                b = oriented_box(parts)
            out.objects.setdefault(name, []).append(b)
    for name, v in layout.items():
        if len({len(x) for x in v}) != 1:
            raise SslangError(f"METRIC of class '{name}': every entity needs the same number of points")
        out.layout[name] = np.stack(v)
    return out


def _language_of(entities: Sequence[Entity]) -> Language:
    """The language of a plain list of entities, from their declarations: bundled extensions by
    name, others by their ``.lark`` file, whose Python is then *not* trusted (pass a Scene, which
    knows its language, to score a path-named extension's commands)."""
    from ..language import load_language

    exts: dict[str, str] = {}
    for e in entities:
        d = e.decl
        if d.extension and d.extension not in exts:
            bundled = d.file.startswith("extensions/") or not d.file.endswith(".lark")
            exts[d.extension] = d.extension if bundled else d.file
    return load_language(tuple(exts.values()), trusted=())


def _call(fn: Callable, e: Entity, ctx: Context, filename: str, what: str):
    from ..errors import Diagnostic

    try:
        return fn(e, ctx)
    except Exception as exc:
        line, col = e.position(None)
        name = e.command if e.id is None else f"{e.command} {e.id}"
        raise SceneError(
            [Diagnostic(filename, line, col, f"{name}: METRIC {what} raised {user_code_failure(exc)}", e.source)]
        ) from exc


def box_iou_any(a: Box, b: Box) -> float:
    """3D IoU of two oriented boxes: the exact polygon route when both are upright, else Qhull.

    >>> import numpy as np
    >>> unit = (np.zeros(3), np.eye(3), np.ones(3))
    >>> round(box_iou_any(unit, (np.array([0.5, 0, 0]), np.eye(3), np.ones(3))), 6)
    0.333333
    """
    from .boxes import box_iou, oriented_box_iou

    (ca, ra, sa), (cb, rb, sb) = a, b
    if abs(ra[2, 2] - 1) < 1e-12 and abs(rb[2, 2] - 1) < 1e-12:
        ya, yb = math.atan2(ra[1, 0], ra[0, 0]), math.atan2(rb[1, 0], rb[0, 0])
        return box_iou([*ca, ya, *sa], [*cb, yb, *sb])
    return oriented_box_iou(ca, ra, sa, cb, rb, sb)
