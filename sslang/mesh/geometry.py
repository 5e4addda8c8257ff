"""The CSG vocabulary in which every command declares its geometry.

A command's geometry is a plain function ``fn(entity, ctx) -> Part | list[Part]``
registered in its module's ``GEOMETRY`` mapping (``{"make_pillar": fn}``): the
base commands in :mod:`sslang.mesh.architecture`, an extension's in the ``.py``
beside its ``.lark``. A :class:`Part` is a kernel-independent description of one
solid — a box, an upright cylinder or an extruded polygon, posed by a 3×4
``[R | t]`` transform — and what to do with it:

- ``own`` (the default): a solid of the entity's own node;
- ``part.into(command, id)``: union into a referenced entity's node
  (``replace=True`` stands in for that entity's own solids, as object parts do for their box);
- ``part.cut_from(command, *ids)``: subtract from referenced entities (openings).

The compiler (:mod:`sslang.mesh.compiler`) evaluates parts with manifold3d; the
STEP route evaluates the same parts with build123d, the IFC writer turns them
into extruded area solids, the floor plan draws their footprints.

>>> p = box((0.0, 0.0, 1.0), (2.0, 0.2, 2.0))
>>> p.shape, p.size, p.volume
('box', (2.0, 0.2, 2.0), 0.8)
>>> cyl = cylinder((1.0, 1.0, 0.5), 0.25, 1.0).into("make_wall", 3)
>>> cyl.role, cyl.targets
('into', (('make_wall', 3),))
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..scene import Entity
    from .context import Context

__all__ = [
    "IDENTITY",
    "GeometryFn",
    "Part",
    "as_parts",
    "box",
    "box_faces",
    "cubic_bezier",
    "cylinder",
    "euler_matrix",
    "frame_matrix",
    "prism",
    "yaw_matrix",
]

#: Coordinates are snapped to this grid (m) so that touching solids touch exactly.
SNAP = 1e-6

Matrix = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


class _Clean(tuple):
    """A rotation :func:`_clean_matrix` already made (equal to, and printed as, the plain tuple):
    ``box(c, s, frame_matrix(u))`` then cleans it once, not twice."""

    __slots__ = ()


IDENTITY: Matrix = _Clean(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))  # type: ignore[assignment]


@dataclass(frozen=True)
class Part:
    """One solid of a command's geometry (build with :func:`box`, :func:`cylinder`, :func:`prism`).

    ``size`` is (x, y, z) for a box, (radius, radius, height) for a cylinder and
    (0, 0, height) for a prism whose ``polygon`` (counter-clockwise, in the
    local xy plane) is extruded along local z from 0. A box and a cylinder are
    centred on the local origin. ``rotation`` and ``center`` place the local
    frame in the world.
    """

    shape: str
    size: tuple[float, float, float]
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: Matrix = IDENTITY
    polygon: tuple[tuple[float, float], ...] = ()
    role: str = "own"
    targets: tuple[tuple[str, int], ...] = ()
    replace: bool = False
    #: what the part is, for colours and exports: "" (the body), "leaf", "pane", "cutter", "frame"
    tag: str = ""

    def into(self, command: str, id: int, *, replace: bool = False) -> Part:
        """This solid joins the node of entity ``command`` ``id`` (union)."""
        return _replace(self, role="into", targets=((command, int(id)),), replace=replace)

    def cut_from(self, command: str, *ids: int) -> Part:
        """This solid is subtracted from the entities ``command`` ``ids`` (duplicates ignored)."""
        uniq = tuple(dict.fromkeys((command, int(i)) for i in ids))
        return _replace(self, role="cut", targets=uniq, tag=self.tag or "cutter")

    def tagged(self, tag: str) -> Part:
        """The same part with a tag ("leaf", "pane", ...)."""
        return _replace(self, tag=tag)

    @property
    def volume(self) -> float:
        """The solid's volume in m³ (a cylinder's as the true circle)."""
        sx, sy, sz = self.size
        if self.shape == "box":
            return round(sx * sy * sz, 12)
        if self.shape == "cylinder":
            return round(math.pi * sx * sx * sz, 12)
        return round(abs(_area(self.polygon)) * sz, 12)

    @property
    def matrix(self) -> np.ndarray:
        """The 3×4 ``[R | t]`` placing the local frame."""
        (a, b, c), (d, e, f), (g, h, i) = self.rotation
        x, y, z = self.center
        return np.array(((a, b, c, x), (d, e, f, y), (g, h, i, z)), dtype=float)

    def problem(self) -> str:
        """Why the part cannot be a solid ("" when it can): zero or non-finite sizes, a bad polygon."""
        (a, b, c), (d, e, f), (g, h, i) = self.rotation
        if not all(map(math.isfinite, (*self.size, *self.center, a, b, c, d, e, f, g, h, i))):
            return "a coordinate or size is not a finite number"
        if self.shape == "prism":
            if len(self.polygon) < 3 or abs(_area(self.polygon)) < 1e-9:
                return "its outline has no area"
            if self.size[2] <= SNAP:
                return "its height is zero"
            return ""
        if min(self.size) > SNAP:
            return ""
        small = [a for a, s in zip("xyz", self.size, strict=True) if s <= SNAP]
        if small:
            return f"its size is zero along {', '.join(small)}"
        return ""

    def footprint(self, segments: int = 32) -> np.ndarray:
        """The outline of the part seen from above, as an (N, 2) array of world xy (counter-clockwise)."""
        if self.shape == "box":
            hx, hy, hz = (s / 2 for s in self.size)
            local = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)])
        elif self.shape == "cylinder":
            r, _, h = self.size
            t = np.linspace(0, 2 * math.pi, segments, endpoint=False)
            ring = np.stack([r * np.cos(t), r * np.sin(t)], axis=1)
            local = np.concatenate([np.c_[ring, np.full(segments, -h / 2)], np.c_[ring, np.full(segments, h / 2)]])
        else:
            poly = np.asarray(self.polygon, dtype=float)
            h = self.size[2]
            local = np.concatenate([np.c_[poly, np.zeros(len(poly))], np.c_[poly, np.full(len(poly), h)]])
        world = local @ np.asarray(self.rotation).T + np.asarray(self.center)
        if self.shape == "prism" and np.allclose(np.asarray(self.rotation)[2], (0, 0, 1)):
            return world[: len(self.polygon), :2]  # upright prism: the outline itself (may be concave)
        return _hull(world[:, :2])


def _replace(
    p: Part,
    *,
    role: str | None = None,
    targets: tuple[tuple[str, int], ...] | None = None,
    replace: bool | None = None,
    tag: str | None = None,
) -> Part:
    # Direct construction: dataclasses.replace costs as much again as building the part.
    return Part(
        p.shape,
        p.size,
        p.center,
        p.rotation,
        p.polygon,
        p.role if role is None else role,
        p.targets if targets is None else targets,
        p.replace if replace is None else replace,
        p.tag if tag is None else tag,
    )


#: A command's geometry: the parts of one entity, given the compile context.
GeometryFn = Callable[["Entity", "Context"], "Part | Sequence[Part] | None"]


def as_parts(got: Part | Iterable[Part] | None) -> list[Part]:
    """What a :data:`GeometryFn` returned (a part, parts or None), as a list.

    >>> p = box((0, 0, 0), (1, 1, 1))
    >>> as_parts(p) == [p], as_parts([p, p]) == [p, p], as_parts(None)
    (True, True, [])
    """
    if got is None:
        return []
    return [got] if isinstance(got, Part) else list(got)


#: grid steps per metre
_STEPS = round(1 / SNAP)


def _snapped(x: float) -> float:
    """``x`` on the SNAP grid, as ``round(round(x / SNAP) * SNAP, 9)``: the nearest float to k µm."""
    x = float(x)
    if not math.isfinite(x):
        return round(x, 9)  # a new nan object, as before (tuples holding the same nan compare equal)
    k = round(x / SNAP)
    # k / 10**6 is that float (checked for every |k| < 3e6 and 6e6 random |k| < 1e12), at a
    # third of the cost of round(., 9); beyond 1e6 m keep the slow form.
    return k / _STEPS if -(10**12) < k < 10**12 else round(k * SNAP, 9)


def _snap3(v: Iterable[float]) -> tuple[float, float, float]:
    a, b, c = v
    return (_snapped(a), _snapped(b), _snapped(c))


def _clean(x: float) -> float:
    # Exactly numpy's round(x, 12) (scale, round half to even, unscale), tiny values to 0.
    if -1e-12 < x < 1e-12:
        return 0.0
    y = x * 1e12
    return round(y) / 1e12 if math.isfinite(y) else y / 1e12


def _clean_matrix(r: object) -> Matrix:
    """The 3×3 rotation as nested float tuples, cosines like cos(pi/2) = 6e-17 made exact zeros
    (axis-aligned stays axis-aligned) and the rest rounded to 12 decimals."""
    if type(r) is _Clean:
        return r  # type: ignore[return-value]
    if isinstance(r, np.ndarray):
        r = r.tolist()
    try:
        (a, b, c), (d, e, f), (g, h, i) = r  # type: ignore[misc]
    except (TypeError, ValueError):  # anything else numpy reads as 3×3 (a flat 9, ...)
        (a, b, c), (d, e, f), (g, h, i) = np.asarray(r, dtype=float).reshape(3, 3).tolist()
    a, b, c, d, e, f, g, h, i = map(_clean, map(float, (a, b, c, d, e, f, g, h, i)))
    return _Clean(((a, b, c), (d, e, f), (g, h, i)))  # type: ignore[return-value]


def box(center: Sequence[float], size: Sequence[float], rotation: object = IDENTITY) -> Part:
    """A box of full side lengths ``size`` centred on ``center``, its axes the columns of ``rotation``.

    Its *faces* are snapped to the SNAP grid of its own frame (not its centre and size apart), so
    boxes that touch in one frame touch exactly, wherever they are (see :func:`box_faces`).

    >>> box((0, 0, 0.5), (1, 1, 1), yaw_matrix(math.pi / 2)).rotation[0]
    (0.0, -1.0, 0.0)
    >>> a, b = box((-1.3666665, 0, 0), (0.2666667, 1, 1)), box((-1.1, 0, 0), (0.2666667, 1, 1))
    >>> box_faces(a)[1][0] == box_faces(b)[0][0]   # steps of a flight share their face exactly
    True
    """
    r = _clean_matrix(rotation)
    sx, sy, sz = (float(s) for s in size)
    cx, cy, cz = (float(c) for c in center)
    if r is IDENTITY or r == IDENTITY:
        q = (cx, cy, cz)
    else:
        (a, b, c), (d, e, f), (g, h, i) = r
        q = (a * cx + d * cy + g * cz, b * cx + e * cy + h * cz, c * cx + f * cy + i * cz)  # Rᵀ c
    lo = _snap3((q[0] - sx / 2, q[1] - sy / 2, q[2] - sz / 2))
    hi = _snap3((q[0] + sx / 2, q[1] + sy / 2, q[2] + sz / 2))
    snapped = _snap3((hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]))
    mx, my, mz = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2)
    if r is IDENTITY or r == IDENTITY:
        mid = (mx, my, mz)
    else:
        (a, b, c), (d, e, f), (g, h, i) = r
        mid = (a * mx + b * my + c * mz, d * mx + e * my + f * mz, g * mx + h * my + i * mz)
    return Part("box", snapped, mid, r)


def box_faces(part: Part) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The (low, high) corners of a box in its own frame, on the SNAP grid: what the kernel builds.

    Both corners are recovered from the part's centre and size by snapping, so they are exact
    grid values, and boxes of one frame that touch share them bit for bit.

    >>> box_faces(box((1.0, 0.0, 0.5), (0.2, 1.0, 1.0)))
    ((0.9, -0.5, 0.0), (1.1, 0.5, 1.0))
    """
    (a, b, c), (d, e, f), (g, h, i) = part.rotation
    cx, cy, cz = part.center
    sx, sy, sz = part.size
    q = (a * cx + d * cy + g * cz, b * cx + e * cy + h * cz, c * cx + f * cy + i * cz)
    lo = _snap3((q[0] - sx / 2, q[1] - sy / 2, q[2] - sz / 2))
    hi = _snap3((q[0] + sx / 2, q[1] + sy / 2, q[2] + sz / 2))
    return lo, hi


def cylinder(center: Sequence[float], radius: float, height: float, rotation: object = IDENTITY) -> Part:
    """A cylinder of ``radius`` and ``height`` along its local z, centred on ``center``.

    >>> round(cylinder((0, 0, 1), 0.5, 2).volume, 4)
    1.5708
    """
    return Part("cylinder", _snap3((radius, radius, height)), _snap3(center), _clean_matrix(rotation))


def prism(polygon: Sequence[Sequence[float]], z0: float, height: float) -> Part:
    """The polygon (world xy) extruded upward from ``z0`` by ``height``; made counter-clockwise here.

    >>> p = prism([(0, 0), (0, 1), (1, 0)], 0.0, 2.0)   # clockwise in, counter-clockwise out
    >>> p.polygon[0], p.volume
    ((1.0, 0.0), 1.0)
    """
    pts = [(_snapped(x), _snapped(y)) for x, y in polygon]
    pts = [p for i, p in enumerate(pts) if p != pts[i - 1]] if len(pts) > 1 else pts
    if _area(pts) < 0:
        pts.reverse()
    return Part("prism", _snap3((0.0, 0.0, height)), _snap3((0.0, 0.0, z0)), IDENTITY, tuple(pts))


def cubic_bezier(a: np.ndarray, c1: np.ndarray, c2: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points of the cubic Bezier a→b with controls c1, c2 at parameters ``t`` ([K, 1] against
    [D] points gives [K, D]): the centreline of a curved wall, for its solid, its metric corners
    and its coverage.

    >>> cubic_bezier(np.zeros(2), np.array([0.0, 1.0]), np.array([1.0, 1.0]), np.array([1.0, 0.0]),
    ...              np.array([[0.0], [0.5], [1.0]])).tolist()
    [[0.0, 0.0], [0.5, 0.75], [1.0, 0.0]]
    """
    return (1 - t) ** 3 * a + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t**2 * c2 + t**3 * b


def yaw_matrix(angle: float) -> Matrix:
    """Rotation about z by ``angle`` radians."""
    return _planar(math.cos(angle), math.sin(angle))


def frame_matrix(direction: Sequence[float]) -> Matrix:
    """Rotation whose local x is the horizontal ``direction`` (need not be unit length).

    Built from the direction itself, not an angle, so axis-aligned walls stay exact.

    >>> frame_matrix((0.0, 2.0))
    ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    """
    dx, dy = float(direction[0]), float(direction[1])
    n = math.hypot(dx, dy)
    ux, uy = (dx / n, dy / n) if n > 0 else (1.0, 0.0)
    return _planar(ux, uy)


def _planar(c: float, s: float) -> Matrix:
    # _clean_matrix of ((c, -s, 0), (s, c, 0), (0, 0, 1)), cleaning only the three distinct entries.
    c, s, ms = _clean(c), _clean(s), _clean(-s)
    return _Clean(((c, ms, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))  # type: ignore[return-value]


def euler_matrix(ax: float, ay: float, az: float) -> Matrix:
    """Extrinsic x, then y, then z rotation (radians), as scipy's ``from_euler("xyz")``.

    >>> euler_matrix(0.0, 0.0, math.pi)[0][0]
    -1.0
    """
    cx, sx, cy, sy, cz, sz = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az), math.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return _clean_matrix(rz @ ry @ rx)


def _area(poly: Sequence[Sequence[float]]) -> float:
    if len(poly) < 3:
        return 0.0
    p = np.asarray(poly, dtype=float)
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _hull(pts: np.ndarray) -> np.ndarray:
    # Andrew's monotone chain: counter-clockwise convex hull.
    p = sorted({(round(float(x), 9), round(float(y), 9)) for x, y in pts})
    if len(p) < 3:
        return np.asarray(p, dtype=float)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for q in p:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    upper: list = []
    for q in reversed(p):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    return np.asarray(lower[:-1] + upper[:-1], dtype=float)
