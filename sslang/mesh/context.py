"""What a geometry function sees: the compile options and the scene's context (referenced
entities, wall frames, wall loops and rooms, warnings).

>>> from sslang import load_language
>>> scene = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
...                              "b_z=0.0, height=2.5, thickness=0.0")
>>> ctx = Context(scene, CompileOptions())
>>> f = ctx.wall_frame(scene[0])
>>> f.length, f.u.tolist(), ctx.thickness(scene[0])
(4.0, [1.0, 0.0], 0.1)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import Diagnostic, SslangError

if TYPE_CHECKING:
    from ..scene import Entity, Scene

__all__ = [
    "CompileOptions",
    "Context",
    "WallFrame",
    "is_wall_like",
    "loop_polygon",
    "node_label",
    "node_name",
    "signed_area",
    "wall_loops",
]


@dataclass(frozen=True)
class CompileOptions:
    """How scenes become solids. The defaults suit ASE files."""

    default_thickness: float = 0.1  # m, for walls written with thickness 0 ("unspecified", as ASE does)
    cutter_margin: float = 0.05  # m, how far cutters reach past both faces of a wall
    door_leaves: bool = True  # a leaf in every door opening
    window_panes: bool = True  # a pane in every window opening
    leaf_thickness: float = 0.04  # m
    pane_thickness: float = 0.01  # m
    bbox_style: str = "solid"  # "solid" | "wireframe" | "none"
    wire_width: float = 0.02  # m, the bars of a wireframe box
    slabs: bool = False  # floor and ceiling slabs under/over closed wall loops
    slab_thickness: float = 0.1  # m
    segments: int = 32  # facets of a cylinder
    strict: bool = False  # warnings about degenerate entities become errors
    #: "center": a wall's solid is centred on its written line; "inside": it lies on the side
    #: away from its room, so the face seen from the room is on the line (ASE's zero-thickness
    #: walls, as a point cloud observes them; partitions 0.15 m apart then fill solid)
    wall_alignment: str = "center"

    def __post_init__(self) -> None:
        if self.bbox_style not in ("solid", "wireframe", "none"):
            raise SslangError(f"bbox_style must be solid, wireframe or none (got {self.bbox_style!r})")
        if self.wall_alignment not in ("center", "inside"):
            raise SslangError(f"wall_alignment must be center or inside (got {self.wall_alignment!r})")
        for k in ("default_thickness", "cutter_margin", "leaf_thickness", "pane_thickness", "wire_width"):
            if not getattr(self, k) > 0:
                raise SslangError(f"'{k}' must be > 0 (got {getattr(self, k)})")


def node_name(entity: Entity, ordinal: int = 0) -> str:
    """The node name of an entity: ``wall_3``, ``door_1000``; ``prim_<n>`` (n-th of its command) without an id.

    >>> from sslang import load_language
    >>> e = load_language().read("make_wall, id=3, a_x=0.0, a_y=0.0, a_z=0.0, b_x=1.0, b_y=0.0, "
    ...                          "b_z=0.0, height=2.0, thickness=0.0")[0]
    >>> node_name(e)
    'wall_3'
    """
    return node_label(entity.command, entity.id, ordinal)


def node_label(command: str, id: object, ordinal: int) -> str:
    """:func:`node_name` from the parts of an entity (the compiler's hot path has them at hand)."""
    short = command[5:] if command.startswith("make_") else command
    return f"{short}_{id if id is not None else ordinal}"


# -- the context geometry functions see --------------------------------------------


@dataclass(frozen=True)
class WallFrame:
    """A straight wall as the openings see it: floor line a→b, unit direction u, left normal n."""

    a: np.ndarray
    b: np.ndarray
    u: np.ndarray
    n: np.ndarray
    length: float
    z0: float
    height: float
    thickness: float


def _entity_ids(entities: Sequence[Entity]) -> list[object]:
    # Entity.id searches its declaration's parameters on every call: look up the slot once per command.
    slot: dict[str, int | None] = {}
    out = []
    for e in entities:
        k = slot.get(e.command, -1)
        if k == -1:
            p = e.decl.ident
            k = slot[e.command] = None if p is None else e.decl.index(p.key)
        out.append(None if k is None else e.values[k])
    return out


class Context:
    """What a geometry function may ask: options, referenced entities, wall frames, warnings."""

    def __init__(self, scene: Scene, options: CompileOptions):
        self.scene = scene
        self.options = options
        self.diagnostics: list[Diagnostic] = []
        #: each entity's id (None without one), in scene order
        self.ids = _entity_ids(scene.entities)
        self._by_id: dict[tuple[str, int], Entity] = {}
        for e, i in zip(scene.entities, self.ids, strict=True):
            if i is not None:
                self._by_id.setdefault((e.command, int(i)), e)  # type: ignore[call-overload]
        self._joints: dict[tuple[float, float], int] | None = None
        self._loops: list[list[tuple[Entity, bool]]] | None = None
        # Per-entity memos (walls are asked for by every opening that cuts them), keyed by id()
        # with the entity kept alongside, so that an id can never be reused for another one.
        self._frames: dict[int, tuple[Entity, WallFrame]] = {}
        self._room_sides: dict[int, tuple[Entity, np.ndarray]] = {}
        self._loop_of: dict[int, tuple[bool, bool]] | None = None

    def warn(self, entity: Entity, message: str, key: str | None = None) -> None:
        """Report a problem with ``entity`` (file:line:col, naming it)."""
        line, col = entity.position(key)
        label = node_name(entity)
        self.diagnostics.append(
            Diagnostic(self.scene.filename, line, col, f"{label}: {message}", entity.source, severity="warning")
        )

    def entity(self, command: str, id: int) -> Entity | None:
        """The entity of ``command`` with that id, or None."""
        return self._by_id.get((command, int(id)))

    def thickness(self, wall: Entity) -> float:
        """A wall's thickness; 0 (unspecified, as ASE writes) gives the default."""
        t = float(wall["thickness"])
        return t if t > 0 else self.options.default_thickness

    def wall_frame(self, wall: Entity) -> WallFrame:
        """The frame of a straight wall (``make_wall``-like: a_*, b_*, height, thickness).

        Computed once per wall; its arrays are read-only (shared by every caller).
        """
        hit = self._frames.get(id(wall))
        if hit is not None and hit[0] is wall:
            return hit[1]
        ax, ay, bx, by = float(wall["a_x"]), float(wall["a_y"]), float(wall["b_x"]), float(wall["b_y"])
        dx, dy = bx - ax, by - ay
        length = float(np.hypot(dx, dy))
        ux, uy = (dx / length, dy / length) if length > 0 else (1.0, 0.0)
        a, b, u, n = np.array((ax, ay)), np.array((bx, by)), np.array((ux, uy)), np.array((-uy, ux))
        for v in (a, b, u, n):
            v.flags.writeable = False
        z0 = float(min(wall["a_z"], wall["b_z"]))
        frame = WallFrame(a, b, u, n, length, z0, float(wall["height"]), self.thickness(wall))
        self._frames[id(wall)] = (wall, frame)
        return frame

    def joint_count(self, x: float, y: float) -> int:
        """How many walls (entities with a_x, a_y, b_x, b_y) end at (x, y) (within 1 mm)."""
        if self._joints is None:
            self._joints = {}
            has_ends: dict[str, bool] = {}  # by command
            for w in self.scene:
                ok = has_ends.get(w.command)
                if ok is None:
                    ok = has_ends[w.command] = w.decl.param("b_y") is not None and w.decl.param("a_x") is not None
                if not ok:
                    continue
                for p in (_key(w["a_x"], w["a_y"]), _key(w["b_x"], w["b_y"])):
                    self._joints[p] = self._joints.get(p, 0) + 1
        return self._joints.get(_key(x, y), 0)

    def loops(self) -> list[list[tuple[Entity, bool]]]:
        """Closed loops of walls: each a list of (wall, reversed) in order around the loop.

        A wall is any entity with a floor line a→b and a height (``make_wall``, and
        extension walls such as ``make_curved_wall``, which count by their chord).
        """
        if self._loops is None:
            like: dict[str, bool] = {}  # by command
            for e in self.scene:
                if e.command not in like:
                    like[e.command] = is_wall_like(e)
            self._loops = wall_loops([e for e in self.scene if like[e.command]])
        return self._loops

    def outward(self, wall: Entity) -> np.ndarray:
        """The unit floor normal of ``wall`` pointing away from its room (where an
        ``inside``-aligned wall's solid lies)."""
        return -self.room_side(wall)

    def room_side(self, wall: Entity) -> np.ndarray:
        """The unit floor normal of ``wall`` pointing into its room.

        The room is the closed wall loop the wall belongs to; a wall in no loop
        faces the centre of all walls.
        """
        hit = self._room_sides.get(id(wall))
        if hit is not None and hit[0] is wall:
            return hit[1]
        side = self._room_side(wall)
        side.flags.writeable = False
        self._room_sides[id(wall)] = (wall, side)
        return side

    def _room_side(self, wall: Entity) -> np.ndarray:
        f = self.wall_frame(wall)
        if self._loop_of is None:
            # The first loop a wall appears in: is that loop counter-clockwise, is the wall reversed?
            self._loop_of = {}
            for loop in self.loops():
                ccw = signed_area(loop_polygon(loop)) > 0
                for w, rev in loop:
                    self._loop_of.setdefault(id(w), (ccw, rev))
        found = self._loop_of.get(id(wall))
        if found is not None:
            ccw, rev = found
            # Walking the loop counter-clockwise, the room is on the left.
            left_is_in = ccw != rev
            return f.n.copy() if left_is_in else -f.n
        pts = [(w[f"{k}_x"], w[f"{k}_y"]) for w in self.scene.of("make_wall") for k in ("a", "b")]
        c = np.mean(np.asarray(pts, dtype=float), axis=0) if pts else f.a
        mid = (f.a + f.b) / 2
        return f.n.copy() if float(np.dot(c - mid, f.n)) >= 0 else -f.n


_WALL_KEYS = ("a_x", "a_y", "b_x", "b_y", "height")


def is_wall_like(e: Entity) -> bool:
    """Whether ``e`` is a wall: its command has a floor line a→b and a height (``make_wall``,
    ``make_curved_wall``).

    >>> from sslang import load_language
    >>> s = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=1.0, b_y=0.0, "
    ...                          "b_z=0.0, height=2.0, thickness=0.0")
    >>> is_wall_like(s[0])
    True
    """
    return all(e.decl.param(k) is not None for k in _WALL_KEYS)


def _key(x: object, y: object) -> tuple[float, float]:
    x, y = float(x), float(y)  # type: ignore[arg-type]
    if not (math.isfinite(x) and math.isfinite(y)):
        return (math.inf, math.inf)
    return (round(x * 1000) / 1000, round(y * 1000) / 1000)


def wall_loops(walls: Sequence[Entity]) -> list[list[tuple[Entity, bool]]]:
    """Closed loops of ``walls`` (entities with a_x, a_y, b_x, b_y): each a list of (wall, reversed)
    in order around the loop.

    A loop is a component of the endpoint graph (ends merged within 1 mm) in which every corner
    joins exactly two walls, with at least three walls; zero-length walls join none.

    >>> from sslang import load_language
    >>> rows = ["make_wall, id={}, a_x={}, a_y={}, a_z=0.0, b_x={}, b_y={}, b_z=0.0, height=2.0, thickness=0.0"
    ...         .format(i, *ab) for i, ab in enumerate([(0, 0, 4, 0), (4, 0, 4, 3), (0, 3, 4, 3), (0, 3, 0, 0)])]
    >>> [(w.id, rev) for w, rev in wall_loops(list(load_language().read("\\n".join(rows))))[0]]
    [(0, False), (1, False), (2, True), (3, False)]
    """
    key = {id(w): {k: _key(w[f"{k}_x"], w[f"{k}_y"]) for k in ("a", "b")} for w in walls}
    ends: dict[tuple[float, float], list[tuple[Entity, str]]] = {}
    for w in walls:
        kw = key[id(w)]
        if kw["a"] == kw["b"]:
            continue
        for k in ("a", "b"):
            ends.setdefault(kw[k], []).append((w, k))
    used: set[int] = set()
    loops = []
    for w in walls:
        if id(w) in used or key[id(w)]["a"] == key[id(w)]["b"]:
            continue
        loop: list[tuple[Entity, bool]] = []
        cur, rev = w, False
        ok = True
        while True:
            loop.append((cur, rev))
            used.add(id(cur))
            end = "a" if rev else "b"
            at = ends[key[id(cur)][end]]
            if len(at) != 2:
                ok = False
                break
            nxt, k = at[0] if at[0][0] is not cur else at[1]
            if nxt is w:
                break
            if id(nxt) in used:
                ok = False
                break
            cur, rev = nxt, k == "b"
        if ok and len(loop) >= 3:
            loops.append(loop)
    return loops


def loop_polygon(loop: Sequence[tuple[Entity, bool]]) -> list[tuple[float, float]]:
    """The corners of a :func:`wall_loops` loop, in its order (each wall's start as walked)."""
    return [(float(w["b_x"]), float(w["b_y"])) if rev else (float(w["a_x"]), float(w["a_y"])) for w, rev in loop]


def signed_area(poly: Sequence[tuple[float, float]]) -> float:
    """The signed area of a polygon: positive when its corners run counter-clockwise.

    >>> signed_area([(0, 0), (2, 0), (2, 1), (0, 1)])
    2.0
    """
    p = np.asarray(poly, dtype=float)
    return 0.5 * float(np.dot(p[:, 0], np.roll(p[:, 1], -1)) - np.dot(np.roll(p[:, 0], -1), p[:, 1]))
