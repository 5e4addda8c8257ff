"""The CSG compiler: a scene program → one watertight mesh per entity (manifold3d).

Dispatch derives from the declarations: every command of the Language must have
a geometry function, found in ``GEOMETRY`` of :mod:`sslang.architecture` (the
base commands) or of the Python module beside an extension's ``.lark``
(``Language.modules``); a later extension overrides an earlier one (door_state
re-declares make_door). A command without one is an error naming it.

Evaluation builds the whole CSG expression lazily and forces it once per node:
each node is the union of its own parts and the parts joined ``into`` it, minus
the parts that ``cut_from`` it. Every primitive is made ``as_original`` and its
original id remembered, so each output triangle knows which entity it came from
(door jambs carry the door).

>>> from sslang import load_language
>>> scene = load_language().read(
...     "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.2\\n"
...     "make_window, id=2000, wall0_id=0, wall1_id=-1, position_x=2.0, position_y=0.0, position_z=1.5, "
...     "width=1.0, height=1.0\\n")
>>> model = compile_scene(scene, CompileOptions(window_panes=False))
>>> list(model.nodes), round(model.nodes["wall_0"].volume, 3), model.nodes["wall_0"].genus
(['wall_0'], 1.8, 1)
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from .errors import Diagnostic, SceneError, SslangError
from .geometry import SNAP, GeometryFn, Part, as_parts

if TYPE_CHECKING:
    import trimesh
    from manifold3d import Manifold

    from .language import Language
    from .scene import Entity, Scene

__all__ = [
    "CompileOptions",
    "CompiledScene",
    "Context",
    "Node",
    "WallFrame",
    "check_watertight",
    "compile_scene",
    "geometry_table",
    "is_wall_like",
    "loop_polygon",
    "node_name",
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


# -- dispatch ------------------------------------------------------------------


@lru_cache(maxsize=64)
def _tables(language: Language) -> tuple[dict[str, GeometryFn | None], dict[str, tuple]]:
    from . import architecture

    geometry: dict[str, GeometryFn | None] = dict(architecture.GEOMETRY)
    colors: dict[str, tuple] = dict(architecture.COLOR)
    for _ext, mod in language.extension_modules():
        geometry.update(getattr(mod, "GEOMETRY", {}))
        colors.update(getattr(mod, "COLOR", {}))
    missing = [c for c in language.commands if c not in geometry]
    if missing:
        lines = []
        for name in missing:
            d = language.commands[name]
            where = f"{d.file}:{d.line}"
            home = f"the module beside {d.file}" if d.extension else "sslang/architecture.py"
            lines.append(f"{where}: command '{name}' has no geometry: add GEOMETRY = {{'{name}': fn}} to {home}")
        raise SslangError("\n".join(lines))
    return {c: geometry[c] for c in language.commands}, colors


def geometry_table(language: Language) -> dict[str, GeometryFn | None]:
    """The geometry function of every command of ``language`` (SslangError naming any that lack one).

    A command mapped to ``None`` was declared to have no solid on purpose.

    >>> from sslang import load_language
    >>> sorted(geometry_table(load_language(["pillar"])))
    ['make_bbox', 'make_door', 'make_pillar', 'make_wall', 'make_window']
    """
    return _tables(language)[0]


def node_name(entity: Entity, ordinal: int = 0) -> str:
    """The node name of an entity: ``wall_3``, ``door_1000``; ``prim_<n>`` (n-th of its command) without an id.

    >>> from sslang import load_language
    >>> e = load_language().read("make_wall, id=3, a_x=0.0, a_y=0.0, a_z=0.0, b_x=1.0, b_y=0.0, "
    ...                          "b_z=0.0, height=2.0, thickness=0.0")[0]
    >>> node_name(e)
    'wall_3'
    """
    return _node_name(entity.command, entity.id, ordinal)


def _node_name(command: str, id: object, ordinal: int) -> str:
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
                ccw = _signed_area(loop_polygon(loop)) > 0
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


def _signed_area(poly: Sequence[tuple[float, float]]) -> float:
    p = np.asarray(poly, dtype=float)
    return 0.5 * float(np.dot(p[:, 0], np.roll(p[:, 1], -1)) - np.dot(np.roll(p[:, 0], -1), p[:, 1]))


# -- the result ------------------------------------------------------------------


@dataclass
class Node:
    """One named node: an entity's solid with what joined it and what was cut from it."""

    name: str
    entity: Entity
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int
    face_entity: np.ndarray  # (F,) index into the scene's entities: where each triangle came from
    color: tuple[int, int, int, int]
    members: tuple[int, ...]  # indices of the entities unioned into this node (besides its own)
    volume: float
    genus: int
    #: the parts it is made of, and those cut from it (for the B-rep and IFC routes)
    solids: tuple[Part, ...] = ()
    cutters: tuple[Part, ...] = ()

    @property
    def mesh(self) -> trimesh.Trimesh:
        """The node as a trimesh mesh (not processed: vertex order kept)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


@dataclass
class CompiledScene:
    """The compiled scene: named nodes in file order, with warnings and provenance."""

    source: Scene
    options: CompileOptions
    nodes: dict[str, Node]
    warnings: tuple[Diagnostic, ...]
    parts: tuple[tuple[int, Part], ...]  # (entity index, part) as the geometry functions gave them
    _labels: dict[int, str] = field(default_factory=dict)
    #: each node's manifold3d solid (slabs have none), for unions of the scene
    #: (:func:`~sslang.export.union_mesh`, :func:`~sslang.simulate.simulation_mesh`)
    manifolds: dict[str, Manifold] = field(default_factory=dict, repr=False)
    #: manifold3d original id of every primitive → the index of the entity it came from
    #: (the ``origin_of`` of :func:`mesh_arrays`)
    entity_of_original: dict[int, int] = field(default_factory=dict, repr=False)

    def label(self, index: int) -> str:
        """The label of entity ``index`` (its node name, or the name it would have)."""
        return self._labels[index]

    @property
    def entity_of_face(self) -> dict[str, list[str]]:
        """Per node, the label of the entity each triangle came from."""
        return {n: [self._labels[int(i)] for i in node.face_entity] for n, node in self.nodes.items()}

    def to_trimesh(self) -> trimesh.Scene:
        """A ``trimesh.Scene``: one node per entity, coloured, with command, id and parameters as extras."""
        from .export import to_trimesh_scene

        return to_trimesh_scene(self)

    def mesh(self) -> trimesh.Trimesh:
        """Everything as one watertight mesh (the union of all nodes), ``face_attributes['entity']`` set."""
        from .export import union_mesh

        return union_mesh(self)

    def export(self, path: str | Path, file_type: str | None = None) -> Path:
        """Write the scene (glb, obj, ply, stl, step, ifc, by suffix unless ``file_type``)."""
        from .export import export

        return export(self, path, file_type)


# -- evaluation -------------------------------------------------------------------


@lru_cache(maxsize=1)
def _kernel() -> ModuleType:
    # manifold3d, imported on first use (an import statement per primitive costs a microsecond)
    import manifold3d

    return manifold3d


def _manifold(part: Part, segments: int) -> Manifold:
    mf = _kernel()
    if part.shape == "box":
        m = mf.Manifold.cube(part.size, center=True)
    elif part.shape == "cylinder":
        r, _, h = part.size
        m = mf.Manifold.cylinder(h, r, r, circular_segments=segments, center=True)
    elif part.shape == "prism":
        cs = mf.CrossSection([list(part.polygon)], mf.FillRule.NonZero)
        m = cs.extrude(part.size[2])
    else:
        raise SslangError(f"unknown part shape {part.shape!r}")
    return m.transform(part.matrix)


def compile_scene(scene: Scene, options: CompileOptions | None = None) -> CompiledScene:
    """Compile ``scene`` into one solid per entity (see the module docstring).

    Degenerate entities are skipped with a warning naming them and their line
    (``strict`` makes those warnings a :class:`SceneError`).
    """
    from manifold3d import Error, Manifold, OpType

    opts = options or CompileOptions()
    table, colors = _tables(scene.language)
    ctx = Context(scene, opts)
    entities = scene.entities
    ids = ctx.ids
    labels: dict[int, str] = {}
    ordinals: dict[str, int] = {}
    for i, e in enumerate(entities):
        k = ordinals.get(e.command, 0)
        ordinals[e.command] = k + 1
        labels[i] = _node_name(e.command, ids[i], k)

    # 1. parts, checked one by one against their entity
    parts: list[tuple[int, Part]] = []
    for i, e in enumerate(entities):
        fn = table[e.command]
        if fn is None:
            continue
        for p in as_parts(fn(e, ctx)):
            why = p.problem()
            if why:
                what = {"cut": "opening", "into": "part"}.get(p.role, "solid")
                ctx.warn(e, f"degenerate {what} ({why}); skipped")
                continue
            parts.append((i, p))

    # 2. exact duplicates merge into the first
    alias: dict[tuple[str, int], tuple[str, int]] = {}
    seen: dict[tuple, int] = {}
    by_entity: dict[int, list[Part]] = {}
    for i, p in parts:
        by_entity.setdefault(i, []).append(p)
    dropped: set[int] = set()
    for i, ps in by_entity.items():
        key = (entities[i].command, tuple(ps))
        if key in seen:
            first = entities[seen[key]]
            e = entities[i]
            ctx.warn(e, f"duplicates {labels[seen[key]]} (line {first.line}); merged")
            dropped.add(i)
            if ids[i] is not None and ids[seen[key]] is not None:
                alias[(e.command, int(ids[i]))] = (first.command, int(ids[seen[key]]))  # type: ignore[arg-type]
        else:
            seen[key] = i
    if dropped:
        parts = [(i, p) for i, p in parts if i not in dropped]
    index_of = {
        (e.command, int(ids[i])): i  # type: ignore[arg-type]
        for i, e in enumerate(entities)
        if ids[i] is not None and i not in dropped
    }
    for (c, a), (c2, b) in alias.items():
        index_of[(c, a)] = index_of[(c2, b)]

    # 3. group into nodes
    own: dict[int, list[tuple[int, Part]]] = {}
    joined: dict[int, list[tuple[int, Part]]] = {}
    cuts: dict[int, list[tuple[int, Part]]] = {}
    for i, p in parts:
        if p.role == "own":
            own.setdefault(i, []).append((i, p))
            continue
        for t in p.targets:
            host = index_of.get(t)
            if host is None:
                ctx.warn(entities[i], f"refers to {t[0]} {t[1]}, which is not in the scene; part skipped")
                continue
            (joined if p.role == "into" else cuts).setdefault(host, []).append((i, p))
    node_ids = sorted(set(own) | set(joined))
    for h in list(cuts):
        if h not in own and h not in joined:
            for i, _p in cuts.pop(h):
                ctx.warn(entities[i], f"its host {labels[h]} has no solid; nothing to cut")

    # 4. one lazy CSG expression per node, forced once
    origin_of: dict[int, int] = {}
    no_error = Error.NoError
    segments = opts.segments
    color_of = _Colors(colors)

    def prim(i: int, p: Part) -> Manifold | None:
        m = _manifold(p, segments)
        if m.status() != no_error or m.is_empty():
            ctx.warn(entities[i], f"invalid primitive ({m.status()}); skipped")
            return None
        m = m.as_original()
        origin_of[m.original_id()] = i
        return m

    nodes: dict[str, Node] = {}
    forced: dict[str, Manifold] = {}
    for h in node_ids:
        extra = joined.get(h, [])
        members_parts = extra if any(p.replace for _, p in extra) else own.get(h, []) + extra
        host_cuts = cuts.get(h, [])
        solids = [m for m in (prim(i, p) for i, p in members_parts) if m is not None]
        if not solids:
            continue
        solid = solids[0] if len(solids) == 1 else Manifold.batch_boolean(solids, OpType.Add)
        cutters = [m for m in (prim(i, p) for i, p in host_cuts) if m is not None]
        if cutters:
            solid = Manifold.batch_boolean([solid, *cutters], OpType.Subtract)
        if solid.status() != no_error:
            raise SslangError(f"{labels[h]}: the CSG kernel failed ({solid.status()})")
        if solid.is_empty():
            ctx.warn(entities[h], "its openings remove the whole solid; skipped")
            continue
        verts, faces, face_entity = mesh_arrays(solid, origin_of, h)
        e = entities[h]
        members = tuple(sorted({i for i, _ in extra} - {h})) if extra else ()
        nodes[labels[h]] = Node(
            labels[h],
            e,
            verts,
            faces,
            face_entity,
            color_of(e),
            members,
            float(solid.volume()),
            solid.genus(),
            tuple(p for _, p in members_parts),
            tuple(p for _, p in host_cuts),
        )
        forced[labels[h]] = solid

    if opts.slabs:
        _slabs(ctx, nodes, entities)

    # 5. nothing unchecked is handed out: slivers are repaired, anything else is a bug
    flagged = check_watertight({n: (node.vertices, node.faces) for n, node in nodes.items()})
    for name in flagged:
        node = nodes[name]
        if name not in forced:
            continue
        node.vertices, node.faces, node.face_entity, forced[name] = repair_slivers(
            forced[name], node.vertices, node.faces, node.face_entity
        )
    # Only the flagged meshes changed (or may still be open): check them again.
    bad = check_watertight({n: (nodes[n].vertices, nodes[n].faces) for n in flagged})
    if bad:
        raise SslangError("not watertight after compiling (a bug; please report the scene): " + ", ".join(bad))
    warnings = tuple(ctx.diagnostics)
    if opts.strict and warnings:
        raise SceneError([Diagnostic(d.file, d.line, d.column, d.message, d.source_line) for d in warnings])
    return CompiledScene(scene, opts, nodes, warnings, tuple(parts), labels, forced, origin_of)


def mesh_arrays(solid: Manifold, origin_of: Mapping[int, int], default: int) -> tuple:
    """(vertices, faces, face entity) of a forced solid, each triangle labelled by its run's original id."""
    mesh = solid.to_mesh64()
    verts = np.asarray(mesh.vert_properties, dtype=float)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64).reshape(-1, 3)
    labels = np.full(len(faces), default, dtype=np.int64)
    runs = mesh.run_index
    for r, oid in enumerate(mesh.run_original_id):
        labels[runs[r] // 3 : runs[r + 1] // 3] = origin_of.get(int(oid), default)
    return verts, faces, labels


def repair_slivers(solid: Manifold, verts: np.ndarray, faces: np.ndarray, labels: np.ndarray) -> tuple:
    """Remove sliver triangles that a float32 reader would collapse; returns (vertices, faces, labels, solid).

    Near-coincident input leaves edges down to 1e-9 m. The solid is simplified
    as one original (which forgets its runs), and each surviving triangle takes
    the label of the labelled triangle it came from (the nearest centroid).
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(verts[faces].mean(axis=1))
    for tol in (SNAP, 10 * SNAP, 100 * SNAP):
        s = solid.as_original().simplify(tol)
        m2 = s.to_mesh64()
        v2 = np.asarray(m2.vert_properties, dtype=float)[:, :3]
        f2 = np.asarray(m2.tri_verts, dtype=np.int64).reshape(-1, 3)
        if not check_watertight({"": (v2, f2)}):
            _, nearest = tree.query(v2[f2].mean(axis=1))
            return v2, f2, labels[nearest], s
    return verts, faces, labels, solid


def _slabs(ctx: Context, nodes: dict[str, Node], entities: Sequence[Entity]) -> None:
    from manifold3d import CrossSection, FillRule

    index = {id(e): i for i, e in enumerate(entities)}
    t = ctx.options.slab_thickness
    for k, loop in enumerate(ctx.loops()):
        poly = loop_polygon(loop)
        if _signed_area(poly) < 0:
            poly = poly[::-1]
        walls = [w for w, _ in loop]
        z0 = min(min(w["a_z"], w["b_z"]) for w in walls)
        top = max(min(w["a_z"], w["b_z"]) + w["height"] for w in walls)
        first = index[id(walls[0])]
        for name, z in ((f"floor_{k}", z0 - t), (f"ceiling_{k}", top)):
            m = CrossSection([poly], FillRule.NonZero).extrude(t).translate((0, 0, z))
            if m.is_empty():
                continue
            mesh = m.to_mesh64()
            verts = np.asarray(mesh.vert_properties, dtype=float)[:, :3]
            faces = np.asarray(mesh.tri_verts, dtype=np.int64).reshape(-1, 3)
            color = (190, 180, 160, 255) if name.startswith("floor") else (235, 235, 235, 255)
            nodes[name] = Node(
                name,
                walls[0],
                verts,
                faces,
                np.full(len(faces), first),
                color,
                tuple(index[id(w)] for w in walls),
                float(m.volume()),
                m.genus(),
            )


class _Colors:
    """``_color`` memoised per declaration (and class label): one scan of a command's parameters."""

    def __init__(self, colors: Mapping[str, tuple]):
        self.colors = colors
        self._label_at: dict[int, tuple[object, int | None]] = {}  # id(decl) → (decl, Label index)
        self._memo: dict[tuple, tuple[int, int, int, int]] = {}

    def __call__(self, e: Entity) -> tuple[int, int, int, int]:
        decl = e.decl
        hit = self._label_at.get(id(decl))
        if hit is None or hit[0] is not decl:
            from .values import Label

            at = next((k for k, p in enumerate(decl.params) if isinstance(p.type, Label)), None)
            hit = self._label_at[id(decl)] = (decl, at)
        at = hit[1]
        key = (id(decl), None if at is None else str(e.values[at]))
        c = self._memo.get(key)
        if c is None:
            c = self._memo[key] = _color(e, self.colors)
        return c


def _color(e: Entity, colors: Mapping[str, tuple]) -> tuple[int, int, int, int]:
    from .values import Label

    for p, v in zip(e.decl.params, e.values, strict=True):
        if isinstance(p.type, Label):
            return class_color(str(v))
    c = colors.get(e.command)
    if c is None:
        rgb = _PALETTE[zlib.crc32(e.command.encode()) % len(_PALETTE)]
        return (*rgb, 255)
    return tuple(int(x) for x in (*c, 255)[:4])  # type: ignore[return-value]


_PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
    (174, 199, 232),
    (255, 187, 120),
    (152, 223, 138),
    (255, 152, 150),
    (197, 176, 213),
    (196, 156, 148),
    (247, 182, 210),
    (199, 199, 199),
    (219, 219, 141),
    (158, 218, 229),
]  # matplotlib's tab20


def class_color(label: str) -> tuple[int, int, int, int]:
    """A stable colour per object class (the same in meshes and pictures).

    >>> class_color("bed") == class_color("bed"), class_color("bed") != class_color("chair")
    (True, True)
    """
    return (*_PALETTE[zlib.crc32(label.encode()) % len(_PALETTE)], 255)


def check_watertight(meshes: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> list[str]:
    """Names of meshes that are not closed 2-manifolds once vertices are merged as float32 readers do.

    Checks that every edge joins exactly two consistently oriented triangles and
    that no triangle collapses after merging (what OBJ/PLY/STL readers see).
    All meshes are checked in one vectorised pass.

    >>> import trimesh
    >>> m = trimesh.creation.box()
    >>> check_watertight({"box": (m.vertices, m.faces), "open": (m.vertices, m.faces[:-1])})
    ['open']
    """
    names = list(meshes)
    if not names:
        return []
    vs = [np.asarray(meshes[n][0]).reshape(-1, 3) for n in names]
    fs = [np.asarray(meshes[n][1]).reshape(-1, 3) for n in names]
    nv = np.array([len(v) for v in vs])
    nf = np.array([len(f) for f in fs])
    bad = nf == 0
    if not nf.any():
        return [name for k, name in enumerate(names) if bad[k]]
    # One pass over all meshes: vertices of mesh k are tagged k, so meshes never share one.
    v32 = np.concatenate(vs, dtype=np.float32, casting="unsafe") + np.float32(0.0)  # -0.0 merges with 0.0
    faces = np.concatenate(fs, dtype=np.int64, casting="unsafe")
    faces += np.repeat(np.cumsum(nv) - nv, nf)[:, None]
    own = np.repeat(np.arange(len(names)), nf)
    # Merge vertices as a float32 reader does: equal bits (and mesh) are one vertex. The key
    # is (x, y, z, mesh) packed into two uint64, sorted together.
    bits = v32.view(np.uint32).astype(np.uint64)
    lo = bits[:, 0] | (bits[:, 1] << np.uint64(32))
    hi = bits[:, 2] | (np.repeat(np.arange(len(names), dtype=np.uint64), nv) << np.uint64(32))
    order = np.lexsort((lo, hi))
    lo, hi = lo[order], hi[order]
    step = np.ones(len(order), dtype=bool)
    step[1:] = (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])
    inv = np.empty(len(order), dtype=np.int64)
    inv[order] = np.cumsum(step) - 1
    n = int(inv[order[-1]]) + 1
    ff = inv[faces]
    deg = (ff[:, 0] == ff[:, 1]) | (ff[:, 1] == ff[:, 2]) | (ff[:, 0] == ff[:, 2])
    bad[own[deg]] = True
    # Closed and consistently oriented: every directed edge once, and its reverse once.
    a = ff.ravel()
    b = ff[:, [1, 2, 0]].ravel()
    # Fast path (a good mesh): sorted by undirected edge, with the direction in the low bit,
    # the edges come in pairs (a→b, b→a) of one undirected edge each.
    und = np.sort((np.minimum(a, b) * n + np.maximum(a, b)) * 2 + (a > b))
    if len(und) % 2 == 0:
        first, second = und[0::2], und[1::2]
        if (
            np.array_equal(first >> 1, second >> 1)
            and not (first & 1).any()
            and (second & 1).all()
            and not (second[:-1] >> 1 == first[1:] >> 1).any()
        ):
            return [name for k, name in enumerate(names) if bad[k]]
    edge_owner = np.repeat(own, 3)
    codes = a * n + b
    rank = np.argsort(codes)
    code = codes[rank]
    dup = code[1:] == code[:-1]
    bad[edge_owner[rank[1:][dup]]] = True
    rev = b * n + a
    at = np.minimum(np.searchsorted(code, rev), len(code) - 1)
    bad[edge_owner[code[at] != rev]] = True
    return [name for k, name in enumerate(names) if bad[k]]
