"""The CSG compiler: a scene program → one watertight mesh per entity (manifold3d).

Dispatch derives from the declarations: every command of the Language must have
a geometry function, found in ``GEOMETRY`` of :mod:`sslang.mesh.architecture` (the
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

import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import Diagnostic, SceneError, SslangError
from ..language import user_code_failure
from ..values import Label
from . import architecture
from .context import CompileOptions, Context, loop_polygon, node_label, node_name, signed_area
from .export import export, to_trimesh_scene, union_mesh
from .geometry import SNAP, GeometryFn, Part, as_parts
from .kernel import check_watertight, manifold, mesh_arrays, repair_slivers

if TYPE_CHECKING:
    import trimesh
    from manifold3d import Manifold

    from ..language import Language
    from ..scene import Entity, Scene

__all__ = [
    "CompileOptions",
    "CompiledScene",
    "Node",
    "class_color",
    "command_color",
    "compile_scene",
    "geometry_parts",
    "geometry_table",
    "node_name",
]


# -- dispatch ------------------------------------------------------------------


@lru_cache(maxsize=64)
def _tables(language: Language) -> tuple[dict[str, GeometryFn | None], dict[str, tuple]]:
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
            home = f"the module beside {d.file}" if d.extension else "sslang/mesh/architecture.py"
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


def command_color(language: Language, command: str) -> tuple[int, int, int, int]:
    """The RGBA colour of a command's solids: its module's ``COLOR`` entry, else a stable
    colour from the command's name (the same in meshes, plans and legends).

    >>> from sslang import load_language
    >>> command_color(load_language(["pillar"]), "make_pillar")
    (180, 170, 160, 255)
    """
    c = _tables(language)[1].get(command)
    if c is None:
        return (*_PALETTE[zlib.crc32(command.encode()) % len(_PALETTE)], 255)
    return tuple(int(x) for x in (*c, 255)[:4])  # type: ignore[return-value]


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
    #: (:func:`~sslang.mesh.export.union_mesh`, :func:`~sslang.synth.simulate.simulation_mesh`)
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
        return to_trimesh_scene(self)

    def mesh(self) -> trimesh.Trimesh:
        """Everything as one watertight mesh (the union of all nodes), ``face_attributes['entity']`` set."""
        return union_mesh(self)

    def export(self, path: str | Path, file_type: str | None = None) -> Path:
        """Write the scene (glb, obj, ply, stl, step, ifc, by suffix unless ``file_type``)."""
        return export(self, path, file_type)


# -- evaluation -------------------------------------------------------------------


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
        labels[i] = node_label(e.command, ids[i], k)

    # 1. parts, checked one by one against their entity
    parts: list[tuple[int, Part]] = []
    for i, e in enumerate(entities):
        fn = table[e.command]
        if fn is None:
            continue
        for p in geometry_parts(fn, e, ctx):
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
        m = manifold(p, segments)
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
            raise SceneError(
                [_located(scene.filename, entities[h], f"{labels[h]}: the CSG kernel failed ({solid.status()})")]
            )
        if solid.is_empty():
            ctx.warn(entities[h], "its openings remove the whole solid; skipped")
            continue
        if cutters and _thinness(solid) < MIN_THICKNESS:
            # A door as wide as its wall leaves a sliver that a float32 reader cannot resolve (or
            # can at one place and not at another): that is no solid, wherever it lies.
            ctx.warn(entities[h], f"what its openings leave of it is thinner than {MIN_THICKNESS * 1000:g} mm; skipped")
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
    for n in list(bad):
        # What openings leave of a solid can be thinner than a float32 reader resolves (a wall cut
        # all but a micrometre): that is no solid, and is skipped with a warning naming it.
        if n in forced and _thinness(forced[n]) < MIN_THICKNESS:
            ctx.warn(nodes[n].entity, f"it is thinner than {MIN_THICKNESS * 1000:g} mm; skipped")
            del nodes[n], forced[n]
            bad.remove(n)
    if bad:
        raise SceneError(
            [
                _located(
                    scene.filename,
                    nodes[n].entity,
                    f"{n}: not watertight after compiling (a bug; please report the scene)",
                )
                for n in bad
            ]
        )
    warnings = tuple(ctx.diagnostics)
    if opts.strict and warnings:
        raise SceneError([Diagnostic(d.file, d.line, d.column, d.message, d.source_line) for d in warnings])
    return CompiledScene(scene, opts, nodes, warnings, tuple(parts), labels, forced, origin_of)


def geometry_parts(fn: GeometryFn, e: Entity, ctx: Context) -> list[Part]:
    """The parts a command's GEOMETRY gives for ``e``; what goes wrong in that (user) code is a
    SceneError located at the entity, naming the function's file and line (``--debug`` shows the
    traceback, chained as the cause)."""
    try:
        got = as_parts(fn(e, ctx))
    except Exception as exc:
        raise SceneError([_user_code_error(e, ctx, f"GEOMETRY raised {user_code_failure(exc)}")]) from exc
    bad = next((p for p in got if not isinstance(p, Part)), None)
    if bad is not None:
        where = _where_defined(fn)
        raise SceneError(
            [
                _user_code_error(
                    e,
                    ctx,
                    f"GEOMETRY{where} returned {type(bad).__name__} {_short(bad)}, not Parts "
                    "(build them with box, cylinder or prism from sslang.mesh.geometry)",
                )
            ]
        )
    return got


def _user_code_error(e: Entity, ctx: Context, message: str) -> Diagnostic:
    line, col = e.position(None)
    name = e.command if e.id is None else f"{e.command} {e.id}"
    return Diagnostic(ctx.scene.filename, line, col, f"{name}: {message}", e.source)


def _where_defined(fn: object) -> str:
    code = getattr(fn, "__code__", None)
    return f" ({Path(code.co_filename).name}:{code.co_firstlineno})" if code is not None else ""


def _short(v: object) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


#: Solids thinner than this (m) once openings are cut are skipped with a warning.
MIN_THICKNESS = 100 * SNAP


def _thinness(solid: Manifold) -> float:
    """Twice the volume over the surface area: about the thickness of a slab-like solid (m)."""
    area = solid.surface_area()
    return 2 * solid.volume() / area if area > 0 else 0.0


def _located(filename: str, e: Entity, message: str) -> Diagnostic:
    """An error about entity ``e`` in the reader's form: FILE:LINE:COL, its line and a caret."""
    line, col = e.position()
    return Diagnostic(filename, line, col, message, e.source)


def _slabs(ctx: Context, nodes: dict[str, Node], entities: Sequence[Entity]) -> None:
    from manifold3d import CrossSection, FillRule

    index = {id(e): i for i, e in enumerate(entities)}
    t = ctx.options.slab_thickness
    for k, loop in enumerate(ctx.loops()):
        poly = loop_polygon(loop)
        if signed_area(poly) < 0:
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
            at = next((k for k, p in enumerate(decl.params) if isinstance(p.type, Label)), None)
            hit = self._label_at[id(decl)] = (decl, at)
        at = hit[1]
        key = (id(decl), None if at is None else str(e.values[at]))
        c = self._memo.get(key)
        if c is None:
            c = self._memo[key] = _color(e, self.colors)
        return c


def _color(e: Entity, colors: Mapping[str, tuple]) -> tuple[int, int, int, int]:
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
