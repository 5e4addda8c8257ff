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

from ..ase import PointCloud
from ..mesh.compiler import CompileOptions, compile_scene
from ..mesh.kernel import mesh_arrays
from .raycast import RayCaster
from .walk import rooms_of

if TYPE_CHECKING:
    from ..scene import Scene
    from ..trajectory import Trajectory

__all__ = ["SimOptions", "SimulationMesh", "simulate_points", "simulation_mesh"]

FLOOR, CEILING, OTHER = -1, -2, -3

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
}


@dataclass(frozen=True)
class SimOptions:
    """How the device sees. Densities are candidates before visibility."""

    wall_thickness: float = 0.1  # m, behind each wall's line
    edge_angle: float = 20.0  # degrees between faces that make an edge
    edge_density: float = 160.0  # candidates per metre of edge
    flat_density: float = 18.0  # candidates per m² of any surface
    texture_density: float = 0.9  # texture patches per m² (times the class's TEXTURE weight)
    patch_points: int = 36
    fov: float = 110.0  # degrees, full cone angle of the field of view
    near: float = 0.3  # m
    far: float = 7.0  # m
    keyframes: int = 90  # frames that observe (spread evenly over the trajectory)
    inv_dist_std: tuple[float, float, float] = (2.5e-4, 4e-4, 7e-4)  # median for edge, texture, flat points
    outliers: float = 0.02  # fraction of observed points with a wrong depth
    backend: str = "auto"  # ray casting: auto, embree or numpy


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


def _weights(mesh: SimulationMesh) -> np.ndarray:
    """Texture weight per triangle, from the class or command of the entity it came from."""
    ents = mesh.scene.entities
    per = {}
    for i in np.unique(mesh.face_entity).tolist():
        if i < 0:
            per[i] = TEXTURE.get(i, 1.0)
            continue
        e = ents[i]
        cls = e.get("class")
        per[i] = TEXTURE.get(str(cls), TEXTURE.get(e.command, 1.5)) if cls is not None else TEXTURE.get(e.command, 1.0)
    lut = np.array([per.get(int(i), 1.0) for i in mesh.face_entity])
    return lut


def _candidates(mesh: SimulationMesh, rng: np.random.Generator, opts: SimOptions) -> tuple[np.ndarray, np.ndarray]:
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
        w = area * _weights(mesh)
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
    if not out:
        return np.zeros((0, 3)), np.zeros(0, np.int8)
    return np.concatenate(out), np.concatenate(kind)


def _on_faces(tri: np.ndarray, p: np.ndarray, n: int, rng: np.random.Generator, *, ordered: bool = False) -> np.ndarray:
    f = np.arange(n) if ordered else rng.choice(len(tri), n, p=p)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    t = tri[f]
    return t[:, 0] * w0[:, None] + t[:, 1] * w1[:, None] + t[:, 2] * w2[:, None]


def _by_room(scene: Scene, pts: np.ndarray, cams: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per room: which points lie in it (or on its walls) and which keyframes were taken in it."""
    import shapely

    out = []
    for poly, _ in rooms_of(scene):
        grown = poly.buffer(0.06, join_style="mitre")
        x0, y0, x1, y1 = grown.bounds
        near = (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
        shapely.prepare(grown)
        inside = np.zeros(len(pts), dtype=bool)
        inside[near] = shapely.contains_xy(grown, pts[near, 0], pts[near, 1])
        out.append((inside, shapely.contains_xy(poly, cams[:, 0], cams[:, 1])))
    return out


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
    pts, kind = _candidates(mesh, rng, opts)
    caster = RayCaster(mesh.vertices, mesh.faces, opts.backend)
    key = np.unique(np.linspace(0, len(trajectory) - 1, min(opts.keyframes, len(trajectory))).round().astype(int))
    cams = trajectory.positions[key].astype(np.float32)
    fwd = trajectory.forward[key].astype(np.float32)
    cos_fov = math.cos(math.radians(opts.fov / 2))
    host = np.full(len(pts), -1, dtype=np.int64)
    nobs = np.zeros(len(pts), dtype=np.int64)
    # Points are tested against the keyframes taken in their own room: the cost is the sum over
    # rooms, not all points times all frames, and what lies outside every room (the outer faces
    # of outside walls, the tops of walls) is never seen.
    for room, frames in _by_room(scene, pts, cams):
        sub = np.flatnonzero(room)
        kk = np.flatnonzero(frames)
        if not len(sub) or not len(kk):
            continue
        ck, fk = cams[kk], fwd[kk]
        block = max(1, 2_000_000 // len(kk))
        # one table of random frame preferences per room, shared by its blocks of points
        prefs = rng.random((min(block, len(sub)), len(kk)), dtype=np.float32)
        cc, cf = np.einsum("kc,kc->k", ck, ck), np.einsum("kc,kc->k", ck, fk)
        for s in range(0, len(sub), block):
            idx = sub[s : s + block]
            p = pts[idx].astype(np.float32)
            # squared distances and forward components by matrix products: no (n, k, 3) array
            d2 = np.einsum("nc,nc->n", p, p)[:, None] - 2 * (p @ ck.T) + cc[None]
            along = p @ fk.T - cf[None]
            ok = (d2 > opts.near**2) & (d2 < opts.far**2) & (along > cos_fov * np.sqrt(np.maximum(d2, 0)))
            nobs[idx] = np.maximum(nobs[idx], ok.sum(axis=1) * len(key) // max(1, len(kk)))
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
    sigma = med * np.exp(rng.normal(0.0, 0.6, len(obs))) * np.sqrt(4.0 / np.clip(nobs[obs], 1, 40))
    sigma = np.clip(sigma, 2e-5, 5e-3)
    rho = 1.0 / d + rng.normal(size=len(obs)) * sigma
    bad = rng.random(len(obs)) < opts.outliers
    rho[bad] = 1.0 / (d[bad] * rng.uniform(0.6, 1.6, int(bad.sum())))
    sigma[bad] = rng.uniform(2e-4, 6e-3, int(bad.sum()))
    depth = 1.0 / np.maximum(rho, 1e-3)
    xyz = c + u * depth[:, None]
    return PointCloud(xyz, sigma, sigma * depth**2, np.arange(len(obs), dtype=np.int64), trajectory.graph_uid)
