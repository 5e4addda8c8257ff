"""Walkthroughs: the path of a person with an Aria device walking through a scene's rooms.

:func:`walkthrough` reads the rooms off any scene (closed loops of walls) and
the doors between them (a door naming two walls joins their rooms). Two modes
(:class:`WalkOptions`):

- ``"wander"`` (the ``ase`` style, default): like ASE's recordings, 30-60 s at
  1.2-1.5 m/s from the outside door, wandering between random points of the
  room interiors and through doors into neighbouring rooms, cut when the time
  is up rather than exhaustive. The body turns where it walks; the view is
  pitched about -19° down, with glances down to -50°, and the walker
  sometimes crouches to about 1.25 m. It slows down in turns.
- ``"loop"`` (the ``apartment`` style): a loop around each room at head
  height, 0.4-0.9 m in from its walls, from room to room through the doors,
  depth first, turning the head left and right.

Poses are written in ASE's device frame (x down, y left, z forward). The
view axis is ``camera`` in that frame: ASE's RGB camera looks 38° off the
device's z axis (:data:`RGB_AXIS`), so :func:`view_directions` gives what a
trajectory sees, real or simulated.

>>> import numpy as np
>>> from sslang import load_language
>>> walls = [(0, 0, 4, 0), (4, 0, 4, 3), (4, 3, 0, 3), (0, 3, 0, 0)]
>>> text = "".join(f"make_wall, id={i}, a_x={a}.0, a_y={b}.0, a_z=0.0, b_x={c}.0, b_y={d}.0, b_z=0.0, "
...                f"height=2.5, thickness=0.0\\n" for i, (a, b, c, d) in enumerate(walls))
>>> t = walkthrough(load_language().read(text), np.random.default_rng(0))
>>> len(t) > 50, bool((np.diff(t.timestamps_us) == 100_000).all()), bool((t.positions[:, 2] > 1.15).all())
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

__all__ = ["APARTMENT_WALK", "RGB_AXIS", "WalkOptions", "rooms_of", "view_directions", "walkthrough"]


def _axis(yaw_deg: float, down_deg: float) -> tuple[float, float, float]:
    y, d = math.radians(yaw_deg), math.radians(down_deg)
    return (math.sin(d), math.sin(y) * math.cos(d), math.cos(y) * math.cos(d))


#: The view axis of ASE's RGB camera in the device frame (x down, y left, z forward): 38° off z,
#: turned right and a little down (fitted so that the real scene 0 trajectory looks where it walks).
RGB_AXIS: tuple[float, float, float] = _axis(-37.5, 5.0)


@dataclass(frozen=True)
class WalkOptions:
    """How the walker walks (defaults: the ``ase`` style; :data:`APARTMENT_WALK` is the loop walk)."""

    mode: str = "wander"  # "wander" (ASE-like) or "loop" (a loop along the walls of every room)
    rate_hz: float = 10.0  # poses per second, as ASE
    speed: tuple[float, float] = (1.3, 1.55)  # m/s, the walker's pace (slower in turns)
    head: tuple[float, float] = (1.5, 1.65)  # m above the floor, standing
    inset: tuple[float, float] = (0.4, 0.9)  # loop: m from the walls, at most 30 % of the room's width
    max_seconds: float = 300.0
    look_around: float = 0.55  # loop: rad, amplitude of the head turning left and right
    tall: float = 1.3  # m: objects taller than this are walked around
    duration: tuple[float, float] = (30.0, 60.0)  # wander: s
    clearance: float = 0.3  # wander: m from the walls of the points it walks to
    reach: float = 4.0  # wander: m; past its duration, the walk goes on until it came this near every wall
    stride: float = 4.5  # wander: m, at most this far to the next point it walks to
    p_leave: float = 0.2  # wander: after three points in a room, the chance it goes through a door next
    pitch: float = -18.0  # wander: degrees, the view's usual pitch
    glances: float = 0.08  # wander: looks down (to about -50°) per second
    crouches: float = 0.18  # wander: crouches (to about 1.25 m) per second
    camera: tuple[float, float, float] = RGB_AXIS  # the view axis in the device frame

    def __post_init__(self) -> None:
        if self.mode not in ("wander", "loop"):
            raise ValueError(f"walk mode must be wander or loop (got {self.mode!r})")


#: Today's walk (the ``apartment`` style): a slow loop along the walls, the device's z axis as view.
APARTMENT_WALK = WalkOptions(
    mode="loop", speed=(0.7, 1.0), head=(1.45, 1.7), camera=(0.0, 0.0, 1.0), duration=(0.0, 300.0)
)


def view_directions(trajectory: Trajectory, camera: tuple[float, float, float] = RGB_AXIS) -> np.ndarray:
    """(N, 3) unit view directions: ``camera`` (a direction in the device frame) in the world.

    >>> import numpy as np
    >>> t = Trajectory(np.array([0]), np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]))
    >>> view_directions(t, (0.0, 0.0, 1.0)).tolist()
    [[0.0, 0.0, 1.0]]
    """
    a = np.asarray(camera, dtype=float)
    return trajectory.rotations() @ (a / np.linalg.norm(a))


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
    if opts.mode == "wander":
        return _wander(scene, rng, opts)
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
    quats = _device_quaternions(yaw, pitch, roll, opts.camera)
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
    import shapely

    blocked = _blocked(scene, opts)
    if blocked is None:
        return xy
    out = xy.copy()
    inside = shapely.contains_xy(blocked, xy[:, 0], xy[:, 1])
    for i in np.flatnonzero(inside):
        q = nearest_points(blocked.boundary, Point(xy[i]))[0]
        out[i] = q.coords[0]
    return out


def _device_quaternions(
    yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray, camera: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """World-from-device quaternions of a device whose ``camera`` axis looks along (yaw, pitch)."""
    from scipy.spatial.transform import Rotation

    cp, sp, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    fwd = np.stack([cp * cy, cp * sy, sp], axis=1)
    down = np.stack([sp * cy, sp * sy, -cp], axis=1)
    left = np.cross(fwd, down)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x = cr * down + sr * left
    y = np.cross(fwd, x)
    r = np.stack([x, y, fwd], axis=2)  # columns: the camera's x (down), y (left), z (view) in world
    a = np.asarray(camera, dtype=float)
    a = a / np.linalg.norm(a)
    if not np.allclose(a, [0.0, 0.0, 1.0]):
        # the camera's frame in device coordinates: z its axis, x as close to the device's x as can be
        cx = np.array([1.0, 0.0, 0.0]) - a[0] * a
        cx /= np.linalg.norm(cx)
        c = np.stack([cx, np.cross(a, cx), a], axis=1)  # device from camera
        r = r @ c.T  # world from device = world from camera · camera from device
    return Rotation.from_matrix(r).as_quat()


# -- the ASE-like walk --------------------------------------------------------------------


def _blocked(scene: Scene, opts: WalkOptions):
    """What the walker cannot pass: tall objects and columns, 0.3 m around (None if nothing)."""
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
    return unary_union(shapes) if shapes else None


def _wander(scene: Scene, rng: np.random.Generator, opts: WalkOptions) -> Trajectory:
    rooms = rooms_of(scene)
    if not rooms:
        raise ValueError(f"{scene.filename}: no closed room to walk through")
    room_of = {wid: k for k, (_, ids) in enumerate(rooms) for wid in ids}
    graph: dict[int, list[tuple[int, np.ndarray]]] = {k: [] for k in range(len(rooms))}
    entrances = []
    for d in scene.of("make_door"):
        w0, w1 = room_of.get(int(d["wall0_id"])), room_of.get(int(d["wall1_id"]))
        c = np.array([d["position_x"], d["position_y"]], dtype=float)
        if w0 is not None and w1 is not None and w0 != w1:
            graph[w0].append((w1, c))
            graph[w1].append((w0, c))
        elif w0 is not None and w1 is None:
            entrances.append((w0, c))
    blocked = _blocked(scene, opts)
    free = []
    for poly, _ in rooms:
        f = poly.buffer(-opts.clearance, join_style="mitre")
        if blocked is not None:
            f = f.difference(blocked)
        if f.is_empty:
            f = poly.buffer(-0.25, join_style="mitre")
        free.append(f)
    corridor = [poly.buffer(-0.3, join_style="mitre") for poly, _ in rooms]
    duration = float(rng.uniform(*opts.duration))
    pace = float(rng.uniform(*opts.speed))
    budget = duration * pace * 1.15  # metres of path (turns are slower)
    if entrances and rng.random() < 0.3:  # in from the outside door, or anywhere (recordings start mid-scene)
        k, c = entrances[int(rng.integers(len(entrances)))]
        here = c + _into(rooms[k][0], c) * 0.5
    else:
        k = int(rng.integers(len(rooms)))
        q = _inside(free[k], rng)
        here = q if q is not None else np.asarray(rooms[k][0].representative_point().coords[0])
    path = [here]
    length, in_room = 0.0, 0
    # Real recordings cover their scene (scanned along its real walk, scene 0 has points on every
    # wall, door and window): past the drawn duration the walk goes on until it has come within
    # ``reach`` of every stretch of wall of every room it can reach through doors.
    todo = [_wall_marks(poly) for poly, _ in rooms]
    reachable = _component(graph, k)
    most = opts.max_seconds * pace
    extended = False

    def mark(q: np.ndarray) -> None:
        if len(todo[k]):
            todo[k] = todo[k][np.hypot(*(todo[k] - q).T) > opts.reach]

    def needs(r: int) -> bool:  # _towards only walks rooms reachable from here
        return len(todo[r]) > 0

    def door_out() -> tuple[int, np.ndarray]:
        # towards the nearest room with wall not yet come near, else any neighbour
        towards = _towards(graph, k, needs)
        options = [(n, c) for n, c in graph[k] if n == towards] if towards is not None else graph[k]
        return options[int(rng.integers(len(options)))]

    mark(here)
    while length < budget or (any(needs(r) for r in reachable) and length < most):
        nbrs = graph[k]
        extended = extended or length >= budget
        leave = nbrs and in_room >= 3 and rng.random() < opts.p_leave
        if extended:  # covering: leave once this room's walls have all been come near
            leave = bool(nbrs) and not needs(k)
        if leave:
            n, c = door_out()
            steps = [c + _into(rooms[k][0], c) * 0.7, c, c + _into(rooms[n][0], c) * 0.7]
            k, in_room = n, 0
        else:
            target, best = None, np.inf
            for _try in range(25):
                q = _inside(free[k], rng)
                if q is None:
                    break
                if 1.2 < np.hypot(*(q - here)) < opts.stride and corridor[k].contains(LineString([here, q])):
                    if not extended or not len(todo[k]):
                        target = q
                        break
                    gap = float(np.min(np.hypot(*(todo[k] - q).T)))  # covering: towards what is left
                    if gap < best:
                        target, best = q, gap
            if target is None:
                if not nbrs:
                    if len(path) > 1:
                        break
                    target = np.asarray(rooms[k][0].centroid.coords[0])
                    steps = [target]
                else:
                    n, c = door_out()
                    steps = [c + _into(rooms[k][0], c) * 0.7, c, c + _into(rooms[n][0], c) * 0.7]
                    k, in_room = n, 0
            else:
                steps = [target]
                in_room += 1
        for q in steps:
            length += float(np.hypot(*(q - path[-1])))
            path.append(q)
            here = q
        mark(here)
    xy = _chaikin(np.asarray(path, dtype=float), 4)
    if extended:  # walked on to cover the scene: keep the whole path
        duration = opts.max_seconds
    return _timed_wander(xy, scene, rng, opts, duration, pace, blocked)


def _component(graph: dict[int, list[tuple[int, np.ndarray]]], start: int) -> set[int]:
    """The rooms reachable from ``start`` through doors."""
    seen, todo = {start}, [start]
    while todo:
        for n, _ in graph[todo.pop()]:
            if n not in seen:
                seen.add(n)
                todo.append(n)
    return seen


def _towards(graph: dict[int, list[tuple[int, np.ndarray]]], start: int, wanted) -> int | None:
    """The neighbour of ``start`` on a shortest door path to a room ``wanted(room)`` (None: none)."""
    first: dict[int, int] = {}
    frontier = []
    for n, _ in graph[start]:
        if n not in first and n != start:
            first[n] = n
            frontier.append(n)
    while frontier:
        nxt = []
        for r in frontier:
            if wanted(r):
                return first[r]
            for n, _ in graph[r]:
                if n not in first and n != start:
                    first[n] = first[r]
                    nxt.append(n)
        frontier = nxt
    return None


def _wall_marks(poly: Polygon, spacing: float = 2.0) -> np.ndarray:
    """Points along a room's outline, at most ``spacing`` apart: what a covering walk comes near."""
    ring = poly.exterior
    n = max(1, math.ceil(ring.length / spacing))
    return np.array([ring.interpolate(i * ring.length / n).coords[0] for i in range(n)])


def _inside(poly, rng: np.random.Generator) -> np.ndarray | None:
    """A uniform random point of ``poly`` (None if empty)."""
    if poly.is_empty:
        return None
    x0, y0, x1, y1 = poly.bounds
    for _ in range(50):
        p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        if poly.contains(Point(p)):
            return p
    return np.asarray(poly.representative_point().coords[0])


def _chaikin(path: np.ndarray, rounds: int) -> np.ndarray:
    """Corners cut ``rounds`` times: a path that curves instead of turning on the spot."""
    for _ in range(rounds):
        if len(path) < 3:
            return path
        a, b = path[:-1], path[1:]
        mid = np.stack([0.75 * a + 0.25 * b, 0.25 * a + 0.75 * b], axis=1).reshape(-1, 2)
        path = np.concatenate([path[:1], mid, path[-1:]])
    return path


def _timed_wander(
    path: np.ndarray,
    scene: Scene,
    rng: np.random.Generator,
    opts: WalkOptions,
    duration: float,
    pace: float,
    blocked,
) -> Trajectory:
    import shapely

    dt = 1.0 / opts.rate_hz
    fine = _resample(path, 0.02, 1e7)
    # a person's path meanders: a slow sideways wobble (0.12 m, every 3-6 m)
    d = np.gradient(_smooth(fine, 25), axis=0)
    side = np.c_[-d[:, 1], d[:, 0]] / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    s_along = np.arange(len(fine)) * 0.02
    fine = fine + side * (0.12 * np.sin(2 * math.pi * s_along / rng.uniform(3.0, 6.0) + rng.uniform(0, 6.3)))[:, None]
    if blocked is not None:
        inside = shapely.contains_xy(blocked, fine[:, 0], fine[:, 1])
        for i in np.flatnonzero(inside):
            fine[i] = nearest_points(blocked.boundary, Point(fine[i]))[0].coords[0]
        fine = _resample(_smooth(fine, 25), 0.02, 1e7)
    # slower in turns: speed falls with the heading's change per metre, down to about 0.3 m/s
    d = np.diff(fine, axis=0, prepend=fine[:1])
    head = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    turn = np.abs(np.gradient(_smooth(head[:, None], 25)[:, 0])) / 0.02  # rad per metre
    turn = _smooth(turn[:, None], 50)[:, 0]
    v = pace * (1.0 - 0.75 * np.clip((turn - 0.9) / 2.5, 0.0, 1.0))
    v = np.clip(v * (1.0 + 0.06 * np.sin(np.arange(len(v)) * 0.02 / 3.0 + rng.uniform(0, 6.3))), 0.3, 1.6)
    seg = np.r_[0.0, np.hypot(*np.diff(fine, axis=0).T)]
    t_at = np.cumsum(seg / v)
    n = max(20, int(min(duration, t_at[-1]) / dt) + 1)
    t = np.arange(n) * dt
    xy = np.c_[np.interp(t, t_at, fine[:, 0]), np.interp(t, t_at, fine[:, 1])]
    vel = np.gradient(_smooth(xy, 9), axis=0)
    heading = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    ph = rng.uniform(0, 2 * math.pi, 6)
    yaw = _smooth(heading[:, None], 9)[:, 0] + 0.04 * np.sin(2 * math.pi * t / 2.7 + ph[0])
    pitch = np.radians(opts.pitch) + np.radians(5.0) * np.sin(2 * math.pi * t / 6.0 + ph[1])
    pitch = pitch + np.radians(3.0) * np.sin(2 * math.pi * t / 2.3 + ph[2])
    z = float(rng.uniform(*opts.head)) + 0.02 * np.sin(2 * math.pi * 1.8 * t + ph[3])
    for _ in range(int(rng.poisson(opts.glances * t[-1]))):  # a look at the floor
        pitch -= np.radians(rng.uniform(18, 32)) * _bump(t, rng.uniform(0, t[-1]), rng.uniform(0.8, 2.5))
    for _ in range(int(rng.poisson(opts.crouches * t[-1]))):  # a crouch
        z -= (z.max() - rng.uniform(1.22, 1.32)) * _bump(t, rng.uniform(0, t[-1]), rng.uniform(2.0, 5.0))
    z = np.maximum(z, 1.2) + _floor(scene)
    roll = 0.03 * np.sin(2 * math.pi * t / 4.3 + ph[4])
    quats = _device_quaternions(yaw, np.clip(pitch, math.radians(-55.0), 0.6), roll, opts.camera)
    return Trajectory(np.arange(n, dtype=np.int64) * round(1e6 * dt), np.c_[xy, z], quats, "simulated")


def _bump(t: np.ndarray, centre: float, width: float) -> np.ndarray:
    """A smooth 0 → 1 → 0 over ``width`` seconds around ``centre``."""
    x = np.clip((t - centre) / (width / 2), -1.0, 1.0)
    return 0.5 * (1.0 + np.cos(math.pi * x))
