"""Simulated semi-dense point clouds: what Aria's SLAM would see walking through a scene.

The surfaces come from the compiler, built the way ASE's ground truth means
them: walls ``inside``-aligned (:class:`~sslang.mesh.compiler.CompileOptions`), so
the face seen from a room lies on the wall's zero-thickness line and a
partition is solid between its two walls; floor and ceiling slabs under and
over every room, the doorway thresholds between partition walls filled; door
leaves when doors carry a state (door_state), no window panes (glass gives
SLAM nothing). Everything is united into one solid, whose sharp edges are
where semi-dense points concentrate.

Candidate points are drawn on that solid — many along its edges and corners,
clusters and strokes where surfaces carry texture (pictures, rugs, shelves,
the floor more than the walls), a few anywhere — and each is kept only if a
keyframe of the trajectory sees it: in the field of view, in range, and the
first thing its ray hits (ray casting). Kept points get depth noise in inverse
depth, so ``dist_std = inv_dist_std * d²`` for the distance ``d`` from the
frame that saw them, smaller for points seen from many frames; a few become
outliers. What no keyframe sees stays empty, as in real captures.

The ``ase`` style's options (the defaults; :data:`APARTMENT_SIM` is the
apartment style's) add what a scanner sees of ASE's openings and density:

- most exterior doors closed: a leaf 1-4 cm behind the wall line; interior
  doorways open, and rooms are seen through them (a point is tested against
  the keyframes of its room and of the rooms its doors lead to);
- window frames (bars and a mullion, dense with edge points) and a pane, a
  few centimetres behind the wall line; the jambs of every opening are its
  recess behind the wall line;
- the view axis is the RGB camera's (38° off the device's z axis);
- per-pixel density: a visible candidate becomes a point with probability
  ``1 - exp(-footprint / footprint_scale)``, where the footprint sums ``1/d²``
  over the keyframes that see it, so density follows the projected size and
  the time observed, and falls with the distance from the walk; texture
  weights of floors, ceilings, walls and furniture change per scene, and each
  scene draws texture patterns whose seams carry points (a floor's planks or
  tiles, a ceiling's grid, a wall's stripes; some surfaces plain);
- the uncertainty grows with depth and falls with parallax (the baseline of
  the keyframes that see a point against its depth), wide enough that a
  share of the points fails the release's filter; outliers that would leave
  the scene's bounds get an uncertainty the filter removes, so the filtered
  cloud's min corner stays at the scene's.

>>> import numpy as np
>>> from sslang import load_language
>>> from sslang.synth.floorplan import PlanOptions
>>> from sslang.synth.sampler import SampleOptions, sample_scene, scene_rng
>>> from sslang.synth.walk import walkthrough
>>> scene = sample_scene(load_language(), 3, 0, SampleOptions(plan=PlanOptions(max_rooms=1)))
>>> cloud = simulate_points(scene, walkthrough(scene, scene_rng(3, 0, 2)), scene_rng(3, 0, 3))
>>> len(cloud) > 10_000
True
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from shapely.geometry import Point

from ..ase import PointCloud
from ..mesh.compiler import CompileOptions, compile_scene
from ..mesh.kernel import mesh_arrays
from .raycast import RayCaster
from .walk import RGB_AXIS, rooms_of, view_directions

if TYPE_CHECKING:
    from ..scene import Scene
    from ..trajectory import Trajectory

__all__ = ["APARTMENT_SIM", "SimOptions", "SimulationMesh", "simulate_points", "simulation_mesh"]

FLOOR, CEILING, OTHER, LEAF, FRAME, PANE = -1, -2, -3, -4, -5, -6

#: How much texture (and so how many semi-dense points) a surface of each class carries.
TEXTURE = {
    "picture_frame_or_painting": 8.0,
    "picture_frame": 8.0,
    "rug": 6.0,
    "shelf": 6.0,
    "electronic_device": 4.0,
    "plant_or_flower_pot": 5.0,
    "pillow": 4.0,
    "bed": 3.0,
    "sofa": 3.0,
    "clock": 5.0,
    "mirror": 2.0,
    "make_door": 2.0,
    "make_wall": 0.6,
    FLOOR: 2.0,
    CEILING: 0.2,
    LEAF: 6.0,
    FRAME: 5.0,
    PANE: 0.6,
}


@dataclass(frozen=True)
class SimOptions:
    """How the device sees. Densities are candidates before visibility."""

    wall_thickness: float = 0.1  # m, behind each wall's line
    edge_angle: float = 20.0  # degrees between faces that make an edge
    edge_density: float = 160.0  # candidates per metre of edge
    flat_density: float = 30.0  # candidates per m² of any surface
    texture_density: float = 1.8  # texture patches per m² (times the class's TEXTURE weight)
    patch_points: int = 36
    fov: float = 110.0  # degrees, full cone angle of the field of view
    near: float = 0.3  # m
    far: float = 7.0  # m
    keyframes: int = 90  # frames that observe (spread evenly over the trajectory)
    inv_dist_std: tuple[float, float, float] = (2.5e-4, 4e-4, 7e-4)  # median for edge, texture, flat points
    outliers: float = 0.02  # fraction of observed points with a wrong depth
    backend: str = "auto"  # ray casting: auto, embree or numpy
    camera: tuple[float, float, float] = RGB_AXIS  # the view axis in the device frame
    closed_doors: float = 0.9  # share of exterior doors closed (a leaf behind the wall line)
    window_frames: bool = True  # frames, a mullion and a pane in every window
    through_doors: bool = True  # rooms are seen through their doors
    #: per-pixel density: a visible candidate is kept with probability 1 - exp(-Σ 1/d² / scale)
    #: (None: every visible candidate is kept, the apartment style's density per m²)
    footprint_scale: float | None = 6.0
    #: per-scene texture factors U(lo, hi) for floors, ceilings, walls and furniture
    texture_variation: tuple[float, float] = (0.5, 2.0)
    floor_texture: float = 0.6  # times the TEXTURE weight of floors (a wood floor)
    ceiling_texture: float = 8.0  # times the TEXTURE weight of ceilings (ASE's are textured)
    #: inverse-depth noise: sigma = inv_dist_std[kind] · (d / 2 m)^depth_power · (parallax_ref / parallax)
    #: (parallax: baseline of the observing keyframes over the depth; None: the apartment style's model)
    parallax_ref: float | None = 0.35
    depth_power: float = 0.5
    #: candidates per m² of floors, ceilings and walls drawn for their texture patterns (0: none),
    #: kept within pattern_width (m) of a line of the pattern
    pattern_density: float = 400.0
    pattern_width: float = 0.008


#: Today's simulated scan (the ``apartment`` style): holes for openings, own-room visibility, the
#: device's z axis as view, density per m² of surface.
APARTMENT_SIM = SimOptions(
    flat_density=18.0,
    texture_density=0.9,
    camera=(0.0, 0.0, 1.0),
    closed_doors=0.0,
    window_frames=False,
    through_doors=False,
    footprint_scale=None,
    texture_variation=(1.0, 1.0),
    floor_texture=1.0,
    ceiling_texture=1.0,
    parallax_ref=None,
    pattern_density=0.0,
)


@dataclass
class SimulationMesh:
    """The solid the device sees: one mesh, each triangle labelled with the entity index it came from
    (``-1`` floor, ``-2`` ceiling, ``-3`` unknown)."""

    vertices: np.ndarray
    faces: np.ndarray
    face_entity: np.ndarray
    scene: Scene


def simulation_mesh(scene: Scene, options: SimOptions | None = None) -> SimulationMesh:
    """Compile ``scene`` into the surfaces a point cloud observes (see the module docstring)."""
    from manifold3d import Manifold, Mesh, OpType

    opts = options or SimOptions()
    door = scene.language.commands.get("make_door")
    leaves = door is not None and door.param("open_degree") is not None
    model = compile_scene(
        scene,
        CompileOptions(
            default_thickness=opts.wall_thickness,
            wall_alignment="inside",
            slabs=True,
            door_leaves=leaves,
            window_panes=False,
        ),
    )
    solids = list(model.manifolds.values())
    origin = dict(model.entity_of_original)
    for name, node in model.nodes.items():
        if name.startswith(("floor_", "ceiling_")):
            m = Manifold(Mesh(vert_properties=node.vertices.astype(np.float32), tri_verts=node.faces.astype(np.uint32)))
            m = m.as_original()
            origin[m.original_id()] = FLOOR if name.startswith("floor_") else CEILING
            solids.append(m)
    for m in _thresholds(scene, opts.wall_thickness):
        m = m.as_original()
        origin[m.original_id()] = FLOOR
        solids.append(m)
    for label, m in _opening_parts(scene, opts, doors=not leaves):
        m = m.as_original()
        origin[m.original_id()] = label
        solids.append(m)
    if not solids:
        raise ValueError(f"{scene.filename}: nothing to observe")
    u = Manifold.batch_boolean(solids, OpType.Add) if len(solids) > 1 else solids[0]
    verts, faces, ent = mesh_arrays(u, origin, OTHER)
    return SimulationMesh(verts, faces, ent, scene)


def _thresholds(scene: Scene, t: float) -> list:
    """Floor between the two walls of a partition under each door through it."""
    from manifold3d import Manifold

    out = []
    walls = {int(w.id): w for w in scene.of("make_wall")}
    for d in scene.of("make_door"):
        a, b = walls.get(int(d["wall0_id"])), walls.get(int(d["wall1_id"]))
        if a is None or b is None:
            continue
        u = np.array([a["b_x"] - a["a_x"], a["b_y"] - a["a_y"]], dtype=float)
        if np.hypot(*u) < 1e-6:
            continue
        u /= np.hypot(*u)
        n = np.array([-u[1], u[0]])
        gap = abs(float(np.dot(np.array([b["a_x"] - a["a_x"], b["a_y"] - a["a_y"]], dtype=float), n)))
        z0 = min(float(a["a_z"]), float(a["b_z"]))
        c = np.array([d["position_x"], d["position_y"]], dtype=float)
        box = Manifold.cube((float(d["width"]), gap + 0.04, t), center=True)
        yaw = math.degrees(math.atan2(u[1], u[0]))
        out.append(box.rotate((0.0, 0.0, yaw)).translate((c[0], c[1], z0 - t / 2)))
    return out


def _opening_parts(scene: Scene, opts: SimOptions, *, doors: bool = True) -> list[tuple[int, object]]:
    """What a scanner sees in openings: closed leaves of exterior doors, window frames and panes.

    Each lies behind the wall line (away from the room); which doors are closed depends only on
    the door's position and size, so a scene always scans the same way. ``doors=False`` when the
    doors carry their own state (door_state: the compiler builds their leaves).
    """
    from manifold3d import Manifold

    if opts.closed_doors <= 0 and not opts.window_frames:
        return []
    walls = {int(w.id): w for w in scene.of("make_wall")}
    rooms = [poly for poly, _ in rooms_of(scene)]
    out: list[tuple[int, object]] = []

    def frame_of(e):
        w = walls.get(int(e["wall0_id"]))
        if w is None:
            return None
        u = np.array([w["b_x"] - w["a_x"], w["b_y"] - w["a_y"]], dtype=float)
        if np.hypot(*u) < 1e-6:
            return None
        u /= np.hypot(*u)
        n = np.array([u[1], -u[0]])
        c = np.array([e["position_x"], e["position_y"]], dtype=float)
        probe = c + n * 0.3
        if not any(p.contains(Point(*probe)) for p in rooms):
            n = -n
        return c, u, n, math.degrees(math.atan2(u[1], u[0]))

    def slab(c, yaw, size, depth, n, z):
        return Manifold.cube(size, center=True).rotate((0.0, 0.0, yaw)).translate((*(c - n * depth), z))

    wall1 = scene.language.command("make_door").param("wall1_id") if "make_door" in scene.language.commands else None
    none = wall1.type.none if wall1 is not None else None  # type: ignore[union-attr]
    for e in scene.of("make_door") if opts.closed_doors > 0 and doors else []:
        if e["wall1_id"] != none:
            continue
        f = frame_of(e)
        if f is None:
            continue
        c, u, n, yaw = f
        key = [round(float(v) * 1000) % 2**32 for v in (c[0], c[1], e["width"], e["height"])]
        r = np.random.default_rng(np.random.SeedSequence(key))
        if r.random() >= opts.closed_doors:
            continue
        t = 0.04
        w, h, z0 = float(e["width"]) - 0.01, float(e["height"]) - 0.01, float(e["position_z"]) - float(e["height"]) / 2
        depth = t / 2 + r.uniform(0.01, 0.04)
        if w > 1.3:  # a double door: two leaves, a slit between them
            for side in (-1, 1):
                cc = c + u * side * (w / 4 + 0.003)
                out.append((LEAF, slab(cc, yaw, (w / 2 - 0.006, t, h), depth, n, z0 + 0.005 + h / 2)))
        else:
            out.append((LEAF, slab(c, yaw, (w, t, h), depth, n, z0 + 0.005 + h / 2)))
    for e in scene.of("make_window") if opts.window_frames else []:
        f = frame_of(e)
        if f is None:
            continue
        c, u, n, yaw = f
        w, h, zc = float(e["width"]), float(e["height"]), float(e["position_z"])
        bar, deep, at = 0.06, 0.07, 0.05
        parts = [
            (w, deep, bar, c, zc - h / 2 + bar / 2),
            (w, deep, bar, c, zc + h / 2 - bar / 2),
            (bar, deep, h, c - u * (w / 2 - bar / 2), zc),
            (bar, deep, h, c + u * (w / 2 - bar / 2), zc),
        ]
        if w > 1.2:
            parts.append((bar * 0.8, deep, h - 2 * bar, c, zc))
        for sx, sy, sz, cc, z in parts:
            out.append((FRAME, slab(cc, yaw, (sx, sy, sz), at, n, z)))
        out.append((PANE, slab(c, yaw, (w - 2 * bar + 0.01, 0.01, h - 2 * bar + 0.01), at, n, zc)))
    return out


def _weights(mesh: SimulationMesh, factors: dict[str, float] | None = None) -> np.ndarray:
    """Texture weight per triangle, from the class or command of the entity it came from, times the
    scene's ``factors`` for "floor", "ceiling", "wall" and "object" surfaces."""
    ents = mesh.scene.entities
    f = factors or {}
    per = {}
    for i in np.unique(mesh.face_entity).tolist():
        if i < 0:
            group = {FLOOR: "floor", CEILING: "ceiling"}.get(i, "wall")
            per[i] = TEXTURE.get(i, 1.0) * f.get(group, 1.0)
            continue
        e = ents[i]
        cls = e.get("class")
        per[i] = TEXTURE.get(str(cls), TEXTURE.get(e.command, 1.5)) if cls is not None else TEXTURE.get(e.command, 1.0)
        per[i] *= f.get("wall" if e.command in ("make_wall", "make_door", "make_window") else "object", 1.0)
    lut = np.array([per.get(int(i), 1.0) for i in mesh.face_entity])
    return lut


def _candidates(
    mesh: SimulationMesh, rng: np.random.Generator, opts: SimOptions, factors: dict[str, float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Points on the surfaces and their kind (0 edge, 1 texture, 2 flat)."""
    import trimesh

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    tri = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    out, kind = [], []
    # edges and corners
    ang = tm.face_adjacency_angles
    e = tm.face_adjacency_edges[ang > math.radians(opts.edge_angle)]
    if len(e):
        a, b = mesh.vertices[e[:, 0]], mesh.vertices[e[:, 1]]
        length = np.linalg.norm(b - a, axis=1)
        n = rng.poisson(float(length.sum()) * opts.edge_density)
        k = rng.choice(len(e), n, p=length / length.sum())
        t = rng.random(n)[:, None]
        out.append(a[k] + (b[k] - a[k]) * t)
        kind.append(np.zeros(n, np.int8))
    # flat surfaces, sparsely
    if area.sum() > 0:
        n = rng.poisson(float(area.sum()) * opts.flat_density)
        out.append(_on_faces(tri, area / area.sum(), n, rng))
        kind.append(np.full(n, 2, np.int8))
        # texture: clusters and strokes on the surface's plane
        w = area * _weights(mesh, factors)
        n_p = rng.poisson(float(w.sum()) * opts.texture_density)
        if n_p:
            f = rng.choice(len(tri), n_p, p=w / w.sum())
            centres = _on_faces(tri[f], np.full(n_p, 1.0 / n_p), n_p, rng, ordered=True)
            nrm = normals[f]
            t1 = np.cross(nrm, np.where(np.abs(nrm[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]]))
            t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
            t2 = np.cross(nrm, t1)
            m = opts.patch_points
            sigma = rng.uniform(0.02, 0.1, n_p)[:, None, None]
            blob = rng.normal(size=(n_p, m, 2)) * sigma
            stroke = rng.random(n_p) < 0.5
            theta = rng.uniform(0, math.pi, n_p)
            along = (rng.random((n_p, m)) - 0.5) * rng.uniform(0.1, 0.5, n_p)[:, None]
            line = np.stack([np.cos(theta)[:, None] * along, np.sin(theta)[:, None] * along], axis=2)
            line += rng.normal(size=(n_p, m, 2)) * 0.004
            off = np.where(stroke[:, None, None], line, blob)
            pts = centres[:, None, :] + off[..., :1] * t1[:, None, :] + off[..., 1:] * t2[:, None, :]
            out.append(pts.reshape(-1, 3))
            kind.append(np.ones(n_p * m, np.int8))
    if opts.pattern_density > 0 and area.sum() > 0:
        got = _patterns(mesh, tri, area, normals, rng, opts)
        out.append(got)
        kind.append(np.ones(len(got), np.int8))
    if not out:
        return np.zeros((0, 3)), np.zeros(0, np.int8)
    return np.concatenate(out), np.concatenate(kind)


def _patterns(
    mesh: SimulationMesh,
    tri: np.ndarray,
    area: np.ndarray,
    normals: np.ndarray,
    rng: np.random.Generator,
    opts: SimOptions,
) -> np.ndarray:
    """Where the scene's surface textures have gradient: the seams of a floor's planks or tiles, a
    ceiling's grid, a wall's stripes (chosen per scene, some surfaces plain). Candidates drawn
    uniformly on those surfaces are kept within ``pattern_width`` of a line of the pattern."""
    ents = mesh.scene.entities
    walls = np.array([i >= 0 and ents[i].command == "make_wall" for i in mesh.face_entity.tolist()], dtype=bool)
    groups = {"floor": mesh.face_entity == FLOOR, "ceiling": mesh.face_entity == CEILING, "wall": walls}
    out = []
    for group, faces in groups.items():
        pattern = str(rng.choice(_PATTERNS[group]))
        spacing = float(rng.uniform(*_SPACING[pattern])) if pattern != "plain" else 0.0
        turn = int(rng.integers(2))
        if pattern == "plain" or not faces.any():
            continue
        idx = np.flatnonzero(faces)
        n = rng.poisson(float(area[idx].sum()) * opts.pattern_density)
        if not n:
            continue
        f = idx[rng.choice(len(idx), n, p=area[idx] / area[idx].sum())]
        r1, r2 = rng.random(n), rng.random(n)
        sq = np.sqrt(r1)
        p = tri[f, 0] * (1 - sq)[:, None] + tri[f, 1] * (sq * (1 - r2))[:, None] + tri[f, 2] * (sq * r2)[:, None]
        if group == "wall":  # along the wall (horizontal) and up
            nrm = normals[f]
            u = np.c_[-nrm[:, 1], nrm[:, 0]] / np.maximum(np.hypot(nrm[:, 0], nrm[:, 1]), 1e-9)[:, None]
            a, b = np.einsum("ij,ij->i", p[:, :2], u), p[:, 2]
        else:
            a, b = (p[:, 0], p[:, 1]) if turn == 0 else (p[:, 1], p[:, 0])
        width = opts.pattern_width
        if pattern in ("planks", "stripes"):
            keep = _near_line(a, spacing, width)
            if pattern == "planks":  # the planks' ends, staggered
                row = np.floor(a / spacing)
                keep |= _near_line(b + row * 0.37 * spacing * 7, spacing * 7, width)
        else:  # tiles and grids
            keep = _near_line(a, spacing, width) | _near_line(b, spacing, width)
        out.append(p[keep])
    return np.concatenate(out) if out else np.zeros((0, 3))


def _near_line(x: np.ndarray, step: float, width: float) -> np.ndarray:
    """Whether coordinates ``x`` lie within ``width`` of a multiple of ``step``."""
    q = x / step
    return np.abs(q - np.round(q)) < width / step


#: Texture patterns per surface group, drawn per scene ("plain": no pattern).
_PATTERNS = {
    "floor": ("planks", "planks", "tiles", "plain"),
    "ceiling": ("grid", "grid", "plain"),
    "wall": ("stripes", "plain", "plain", "plain"),
}
#: Spacing (m) of each pattern's lines.
_SPACING = {"planks": (0.12, 0.25), "tiles": (0.3, 0.6), "grid": (0.25, 0.6), "stripes": (0.15, 0.5)}


def _on_faces(tri: np.ndarray, p: np.ndarray, n: int, rng: np.random.Generator, *, ordered: bool = False) -> np.ndarray:
    f = np.arange(n) if ordered else rng.choice(len(tri), n, p=p)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    t = tri[f]
    return t[:, 0] * w0[:, None] + t[:, 1] * w1[:, None] + t[:, 2] * w2[:, None]


def _by_room(
    scene: Scene, pts: np.ndarray, cams: np.ndarray, *, through_doors: bool = False, grow: float = 0.06
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per room: which points lie in it (or on its walls) and which keyframes can see them: those
    taken in it, and with ``through_doors`` those taken in the rooms its doors lead to."""
    import shapely

    rooms = rooms_of(scene)
    in_room = [shapely.contains_xy(poly, cams[:, 0], cams[:, 1]) for poly, _ in rooms]
    frames = [f.copy() for f in in_room]
    if through_doors:
        of = {wid: k for k, (_, ids) in enumerate(rooms) for wid in ids}
        for d in scene.of("make_door"):
            a, b = of.get(int(d["wall0_id"])), of.get(int(d["wall1_id"]))
            if a is not None and b is not None and a != b:
                frames[a] |= in_room[b]
                frames[b] |= in_room[a]
    out = []
    for (poly, _), seen_from in zip(rooms, frames, strict=True):
        grown = poly.buffer(grow, join_style="mitre")
        x0, y0, x1, y1 = grown.bounds
        near = (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
        shapely.prepare(grown)
        inside = np.zeros(len(pts), dtype=bool)
        inside[near] = shapely.contains_xy(grown, pts[near, 0], pts[near, 1])
        out.append((inside, seen_from))
    return out


def _bounds(scene: Scene, mesh: SimulationMesh) -> tuple[np.ndarray, np.ndarray]:
    """The box points may fill and pass the filter: the walls' extent, 10 cm around (what is seen
    behind the outside walls' lines), 3 cm below the floor and above the ceiling."""
    walls = scene.of("make_wall")
    if not walls:
        return mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    xy = np.array([[w["a_x"], w["a_y"]] for w in walls] + [[w["b_x"], w["b_y"]] for w in walls], dtype=float)
    z0 = min(min(float(w["a_z"]), float(w["b_z"])) for w in walls)
    z1 = max(max(float(w["a_z"]), float(w["b_z"])) + float(w["height"]) for w in walls)
    return np.r_[xy.min(axis=0) - 0.1, z0 - 0.03], np.r_[xy.max(axis=0) + 0.1, z1 + 0.03]


def simulate_points(
    scene: Scene,
    trajectory: Trajectory,
    rng: np.random.Generator,
    options: SimOptions | None = None,
    *,
    mesh: SimulationMesh | None = None,
    timings: dict[str, float] | None = None,
) -> PointCloud:
    """The semi-dense point cloud the device records along ``trajectory`` (see the module docstring).

    ``timings`` (if given) receives seconds spent compiling and ray casting.
    """

    opts = options or SimOptions()
    clock = time.perf_counter()
    mesh = mesh or simulation_mesh(scene, opts)
    if timings is not None:
        timings["compile"] = timings.get("compile", 0.0) + time.perf_counter() - clock
    clock = time.perf_counter()
    lo, hi = opts.texture_variation
    factors = None
    if lo != hi or opts.floor_texture != 1.0 or opts.ceiling_texture != 1.0:
        factors = {g: float(rng.uniform(lo, hi)) for g in ("floor", "ceiling", "wall", "object")}
        factors["floor"] *= opts.floor_texture
        factors["ceiling"] *= opts.ceiling_texture
    pts, kind = _candidates(mesh, rng, opts, factors)
    caster = RayCaster(mesh.vertices, mesh.faces, opts.backend)
    key = np.unique(np.linspace(0, len(trajectory) - 1, min(opts.keyframes, len(trajectory))).round().astype(int))
    cams = trajectory.positions[key].astype(np.float32)
    fwd = view_directions(trajectory, opts.camera)[key].astype(np.float32)
    cos_fov = math.cos(math.radians(opts.fov / 2))
    host = np.full(len(pts), -1, dtype=np.int64)
    nobs = np.zeros(len(pts), dtype=np.int64)
    pixel = opts.footprint_scale is not None
    baseline = np.zeros(len(pts), dtype=np.float32)  # m between the first and last keyframe that see a point
    # Points are tested against the keyframes taken in their own room: the cost is the sum over
    # rooms, not all points times all frames, and what lies outside every room (the outer faces
    # of outside walls, the tops of walls) is never seen.
    grow = 0.09 if opts.window_frames else 0.06
    for room, frames in _by_room(scene, pts, cams, through_doors=opts.through_doors, grow=grow):
        sub = np.flatnonzero(room)
        kk = np.flatnonzero(frames)
        if not len(sub) or not len(kk):
            continue
        ck, fk = cams[kk], fwd[kk]
        block = max(1, 2_000_000 // len(kk))
        # one table of random frame preferences per room, shared by its blocks of points
        prefs = rng.random((min(block, len(sub)), len(kk)), dtype=np.float32)
        cc, cf = np.einsum("kc,kc->k", ck, ck), np.einsum("kc,kc->k", ck, fk)
        if pixel:
            # per-pixel density: a candidate is kept in proportion to the pixels it covers over the
            # walk (Σ 1/d² over the keyframes that see it), estimated on every 4th keyframe first
            # (each standing for 4), so the full visibility test runs on the kept candidates only
            every = 4 if len(kk) > 8 else 1
            cs, fs = ck[::every], fk[::every]
            ccs, cfs = cc[::every], cf[::every]
            keep_all = np.zeros(len(sub), dtype=bool)
            sblock = max(1, 4_000_000 // len(cs))
            for s0 in range(0, len(sub), sblock):
                p = pts[sub[s0 : s0 + sblock]].astype(np.float32)
                d2 = np.einsum("nc,nc->n", p, p)[:, None] - 2 * (p @ cs.T) + ccs[None]
                along = p @ fs.T - cfs[None]
                ok = (d2 > opts.near**2) & (d2 < opts.far**2) & (along > cos_fov * np.sqrt(np.maximum(d2, 0)))
                foot = np.where(ok, 1.0 / np.maximum(d2, opts.near**2), 0.0).sum(axis=1) * (90.0 * every / len(key))
                keep_all[s0 : s0 + sblock] = rng.random(len(p)) < -np.expm1(-foot / opts.footprint_scale)
            sub = sub[keep_all]
            if not len(sub):
                continue
        for s in range(0, len(sub), block):
            idx = sub[s : s + block]
            p = pts[idx].astype(np.float32)
            # squared distances and forward components by matrix products: no (n, k, 3) array
            d2 = np.einsum("nc,nc->n", p, p)[:, None] - 2 * (p @ ck.T) + cc[None]
            along = p @ fk.T - cf[None]
            ok = (d2 > opts.near**2) & (d2 < opts.far**2) & (along > cos_fov * np.sqrt(np.maximum(d2, 0)))
            nobs[idx] = np.maximum(nobs[idx], ok.sum(axis=1) * len(key) // max(1, len(kk)))
            if pixel:
                any_ok = ok.any(axis=1)
                first = np.argmax(ok, axis=1)
                last = ok.shape[1] - 1 - np.argmax(ok[:, ::-1], axis=1)
                b = np.linalg.norm(ck[last] - ck[first], axis=1)
                baseline[idx] = np.where(any_ok, np.maximum(baseline[idx], b), baseline[idx])
            score = prefs[: len(p)] * ok
            rows = np.arange(len(p))
            for _round in range(2):  # a second frame for points the first one saw occluded
                k = np.argmax(score, axis=1)
                score[rows, k] = 0
                todo = ok[rows, k] & (host[idx] < 0)
                if not todo.any():
                    continue
                r = rows[todo]
                o = ck[k[r]].astype(np.float64)
                d = p[r].astype(np.float64) - o
                dd = np.linalg.norm(d, axis=1)
                t, _ = caster.first_hit(o, d / dd[:, None])
                seen = t >= dd - (0.015 + 0.002 * dd)
                host[idx[r[seen]]] = key[kk[k[r[seen]]]]
    if timings is not None:
        timings["raycast"] = timings.get("raycast", 0.0) + time.perf_counter() - clock
    obs = np.flatnonzero(host >= 0)
    obs = obs[np.argsort(host[obs], kind="stable")]  # in the order the device saw them
    p, kd, frame = pts[obs], kind[obs], host[obs]
    c = trajectory.positions[frame]
    ray = p - c
    d = np.linalg.norm(ray, axis=1)
    u = ray / d[:, None]
    med = np.asarray(opts.inv_dist_std)[kd]
    if opts.parallax_ref is None:
        sigma = med * np.exp(rng.normal(0.0, 0.6, len(obs))) * np.sqrt(4.0 / np.clip(nobs[obs], 1, 40))
    else:
        # grows with depth, falls with parallax (the observing keyframes' baseline over the depth)
        parallax = np.maximum(baseline[obs] / np.maximum(d, 0.1), 0.02)
        sigma = med * (d / 2.0) ** opts.depth_power * np.clip(opts.parallax_ref / parallax, 0.3, 8.0)
        sigma = sigma * np.exp(rng.normal(0.0, 0.5, len(obs)))
    sigma = np.clip(sigma, 2e-5, 5e-3)
    rho = 1.0 / d + rng.normal(size=len(obs)) * sigma
    bad = rng.random(len(obs)) < opts.outliers
    rho[bad] = 1.0 / (d[bad] * rng.uniform(0.6, 1.6, int(bad.sum())))
    sigma[bad] = rng.uniform(2e-4, 6e-3, int(bad.sum()))
    depth = 1.0 / np.maximum(rho, 1e-3)
    xyz = c + u * depth[:, None]
    if opts.parallax_ref is not None and len(xyz):
        # what would leave the scene's bounds fails the filter: the release shifts by the min corner
        lo3, hi3 = _bounds(scene, mesh)
        out = np.any((xyz < lo3) | (xyz > hi3), axis=1)
        sigma[out] = np.maximum(sigma[out], rng.uniform(1.2e-3, 6e-3, int(out.sum())))
    return PointCloud(xyz, sigma, sigma * depth**2, np.arange(len(obs), dtype=np.int64), trajectory.graph_uid)
