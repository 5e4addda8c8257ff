"""Walkthroughs: the path of a person with an Aria device walking through a scene's rooms.

:func:`walkthrough` reads the rooms off any scene (closed loops of walls) and
the doors between them (a door naming two walls joins their rooms), walks a
loop around each room at head height, 0.4-0.9 m in from its walls, and goes
from room to room through the doors, depth first, the way a person explores a
flat. It looks where it walks, turning its head left and right and a little
down, as in ASE's trajectories. Poses are written in ASE's device frame: the
device's z axis looks forward, x points down, y left.

>>> import numpy as np
>>> from sslang import load_language
>>> walls = [(0, 0, 4, 0), (4, 0, 4, 3), (4, 3, 0, 3), (0, 3, 0, 0)]
>>> text = "".join(f"make_wall, id={i}, a_x={a}.0, a_y={b}.0, a_z=0.0, b_x={c}.0, b_y={d}.0, b_z=0.0, "
...                f"height=2.5, thickness=0.0\\n" for i, (a, b, c, d) in enumerate(walls))
>>> t = walkthrough(load_language().read(text), np.random.default_rng(0))
>>> len(t) > 50, bool((np.diff(t.timestamps_us) == 100_000).all()), bool((t.positions[:, 2] > 1.3).all())
(True, True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import nearest_points, unary_union

from ..mesh.compiler import CompileOptions, geometry_table
from ..mesh.context import Context, is_wall_like, loop_polygon, wall_loops
from ..trajectory import Trajectory

if TYPE_CHECKING:
    from ..scene import Scene

__all__ = ["WalkOptions", "rooms_of", "walkthrough"]


@dataclass(frozen=True)
class WalkOptions:
    """How the walker walks."""

    rate_hz: float = 10.0  # poses per second, as ASE
    speed: tuple[float, float] = (0.7, 1.0)  # m/s
    head: tuple[float, float] = (1.45, 1.7)  # m above the floor
    inset: tuple[float, float] = (0.4, 0.9)  # m from the walls, and at most 30 % of the room's width
    max_seconds: float = 300.0
    look_around: float = 0.55  # rad, amplitude of the head turning left and right
    tall: float = 1.3  # m: objects taller than this are walked around


def rooms_of(scene: Scene) -> list[tuple[Polygon, set[int]]]:
    """The rooms of a scene, (floor polygon, ids of their make_wall walls), from closed wall loops.

    Walls of other commands (curved walls) close loops by their chord.
    """
    out = []
    for loop in wall_loops([e for e in scene if is_wall_like(e)]):
        poly = Polygon(loop_polygon(loop))
        if not poly.is_valid:
            poly = poly.buffer(0)
        if isinstance(poly, Polygon) and poly.area > 0.5:
            out.append((poly, {int(w.id) for w, _ in loop if w.command == "make_wall" and w.id is not None}))
    return out


def walkthrough(scene: Scene, rng: np.random.Generator, options: WalkOptions | None = None) -> Trajectory:
    """A walk through every room reachable by the doors of ``scene`` (see the module docstring)."""
    opts = options or WalkOptions()
    rooms = rooms_of(scene)
    if not rooms:
        raise ValueError(f"{scene.filename}: no closed room to walk through")
    room_of = {wid: k for k, (_, ids) in enumerate(rooms) for wid in ids}
    graph: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {k: [] for k in range(len(rooms))}
    start = 0
    for d in scene.of("make_door"):
        w0, w1 = room_of.get(int(d["wall0_id"])), room_of.get(int(d["wall1_id"]))
        c = np.array([d["position_x"], d["position_y"]], dtype=float)
        if w0 is not None and w1 is not None and w0 != w1:
            graph[w0].append((w1, c, _into(rooms[w0][0], c)))
            graph[w1].append((w0, c, _into(rooms[w1][0], c)))
        elif w0 is not None and w1 is None and start == 0:
            start = w0  # come in where the flat's door is
    rings = [_ring(poly, rng, opts) for poly, _ in rooms]
    path: list[np.ndarray] = []
    visited: set[int] = set()

    def visit(k: int, enter: np.ndarray | None) -> None:
        visited.add(k)
        ring = rings[k]
        here = enter if enter is not None else np.asarray(ring.interpolate(0.0).coords[0])
        t0 = ring.project(Point(here)) if not ring.is_empty else 0.0
        if not ring.is_empty:
            path.extend(_along(ring, t0, t0 + ring.length))
        nbrs = list(graph[k])
        order = rng.permutation(len(nbrs)) if nbrs else []
        for i in order:
            n, c, inward = nbrs[int(i)]
            if n in visited:
                continue
            near = c + inward * 0.6
            if not ring.is_empty:
                path.extend(_along(ring, t0, ring.project(Point(near)), shortest=True))
            out = _into(rooms[n][0], c)
            path.extend([near, c, c + out * 0.6])
            visit(n, c + out * 0.6)
            if len(visited) == len(rooms):
                return
            path.extend([c + out * 0.6, c, near])
            if not ring.is_empty:
                t0 = ring.project(Point(near))
                path.extend([np.asarray(ring.interpolate(t0).coords[0])])

    visit(start, None)
    return _timed(np.asarray(path, dtype=float), scene, rng, opts)


def _into(poly: Polygon, c: np.ndarray) -> np.ndarray:
    """The unit direction from door centre ``c`` into the room ``poly`` (perpendicular to its nearest wall)."""
    ring = poly.exterior
    p = np.asarray(nearest_points(ring, Point(c))[0].coords[0])
    n = p - c
    if np.hypot(*n) < 1e-6:  # the centre lies on the wall line (a door in one wall)
        s = ring.project(Point(c))
        a = np.asarray(ring.interpolate(max(0.0, s - 0.01)).coords[0])
        b = np.asarray(ring.interpolate(s + 0.01).coords[0])
        t = (b - a) / max(np.hypot(*(b - a)), 1e-9)
        n = np.array([-t[1], t[0]])
    n = n / np.hypot(*n)
    return n if poly.contains(Point(c + n * 0.3)) else -n


def _ring(poly: Polygon, rng: np.random.Generator, opts: WalkOptions) -> LineString:
    x0, y0, x1, y1 = poly.minimum_rotated_rectangle.bounds
    width = min(x1 - x0, y1 - y0)
    inset = min(float(rng.uniform(*opts.inset)), 0.3 * width)
    inner = poly.buffer(-inset, join_style="mitre")
    if inner.is_empty:
        return LineString()
    if not isinstance(inner, Polygon):
        inner = max(inner.geoms, key=lambda g: g.area)
    return inner.exterior


def _along(ring: LineString, t0: float, t1: float, *, shortest: bool = False, step: float = 0.25) -> list[np.ndarray]:
    L = ring.length
    if shortest:
        fwd = (t1 - t0) % L
        t1 = t0 + fwd if fwd <= L / 2 else t0 - (L - fwd)
    n = max(2, int(abs(t1 - t0) / step) + 1)
    return [np.asarray(ring.interpolate(t % L).coords[0]) for t in np.linspace(t0, t1, n)]


def _timed(path: np.ndarray, scene: Scene, rng: np.random.Generator, opts: WalkOptions) -> Trajectory:
    speed = float(rng.uniform(*opts.speed))
    dt = 1.0 / opts.rate_hz
    xy = _resample(path, speed * dt, opts.max_seconds / dt)
    # walked around tall objects, then evened out again: no jumps where the path was pushed aside
    xy = _resample(_avoid(_smooth(xy, 5), scene, opts), speed * dt, opts.max_seconds / dt)
    n = len(xy)
    t = np.arange(n) * dt
    ph = rng.uniform(0, 2 * math.pi, 6)
    z = float(rng.uniform(*opts.head)) + 0.02 * np.sin(2 * math.pi * 1.8 * t + ph[0]) + 0.03 * np.sin(0.6 * t + ph[1])
    z += _floor(scene)
    v = np.gradient(_smooth(xy, 9), axis=0)
    heading = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    yaw = _smooth(heading[:, None], 15)[:, 0]
    yaw = yaw + opts.look_around * np.sin(2 * math.pi * t / 8.0 + ph[2]) + 0.25 * np.sin(2 * math.pi * t / 3.1 + ph[3])
    pitch = -0.15 + 0.15 * np.sin(2 * math.pi * t / 5.0 + ph[4])
    roll = 0.04 * np.sin(2 * math.pi * t / 4.3 + ph[5])
    quats = _device_quaternions(yaw, pitch, roll)
    return Trajectory((np.arange(n, dtype=np.int64) * round(1e6 * dt)), np.c_[xy, z], quats, "simulated")


def _resample(path: np.ndarray, step: float, most: float) -> np.ndarray:
    """Points every ``step`` metres along a polyline (at least 20, at most ``most``)."""
    seg = np.hypot(*np.diff(path, axis=0).T)
    path = path[np.r_[True, seg > 1e-6]]
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(path, axis=0).T))]
    n = max(20, int(min(s[-1] / step, most)) + 1)
    st = np.minimum(np.arange(n) * step, s[-1])
    return np.c_[np.interp(st, s, path[:, 0]), np.interp(st, s, path[:, 1])]


def _floor(scene: Scene) -> float:
    zs = [min(float(w["a_z"]), float(w["b_z"])) for w in scene if is_wall_like(w)]
    return min(zs) if zs else 0.0


def _smooth(x: np.ndarray, k: int) -> np.ndarray:
    if len(x) < k or k < 2:
        return x
    pad = np.concatenate([np.repeat(x[:1], k // 2, 0), x, np.repeat(x[-1:], k // 2, 0)])
    ker = np.ones(k) / k
    return np.stack([np.convolve(pad[:, j], ker, mode="valid")[: len(x)] for j in range(x.shape[1])], axis=1)


def _avoid(xy: np.ndarray, scene: Scene, opts: WalkOptions) -> np.ndarray:
    """Step around tall objects and columns (the device never passes through a wardrobe)."""
    table = geometry_table(scene.language)
    ctx = Context(scene, CompileOptions(door_leaves=False, window_panes=False))
    shapes = []
    floor = _floor(scene)
    for e in scene:
        if is_wall_like(e) or e.command in ("make_door", "make_window"):
            continue
        fn = table[e.command]
        got = fn(e, ctx) if fn is not None else None
        for p in [got] if got is not None and not isinstance(got, list | tuple) else list(got or []):
            r = np.abs(np.asarray(p.rotation))
            top = p.center[2] + (r @ (np.asarray(p.size) / 2))[2] if p.shape != "prism" else p.center[2] + p.size[2]
            if p.role != "cut" and top > floor + opts.tall and not p.problem():
                shapes.append(Polygon(p.footprint()).buffer(0.3))
    if not shapes:
        return xy
    blocked = unary_union(shapes)
    out = xy.copy()
    import shapely

    inside = shapely.contains_xy(blocked, xy[:, 0], xy[:, 1])
    for i in np.flatnonzero(inside):
        q = nearest_points(blocked.boundary, Point(xy[i]))[0]
        out[i] = q.coords[0]
    return out


def _device_quaternions(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    cp, sp, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    fwd = np.stack([cp * cy, cp * sy, sp], axis=1)
    down = np.stack([sp * cy, sp * sy, -cp], axis=1)
    left = np.cross(fwd, down)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x = cr * down + sr * left
    y = np.cross(fwd, x)
    r = np.stack([x, y, fwd], axis=2)  # columns: device x (down), y (left), z (forward) in world
    return Rotation.from_matrix(r).as_quat()
