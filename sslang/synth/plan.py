"""The floor plan of a synthetic scene as plain data: rooms (floor polygons), per-room walls,
openings and furniture. :mod:`sslang.synth.floorplan` samples plans; the commands'
samplers (:mod:`sslang.synth.sampler`) turn a plan into entities.

>>> import numpy as np
>>> w = Wall(0, np.array([0.0, 0.0]), np.array([4.0, 0.0]))
>>> w.length, w.point(2.0).tolist()
(4.0, [2.0, 0.0])
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Polygon

__all__ = ["GAP", "MARGIN", "Item", "Opening", "Plan", "PlanOptions", "Room", "Wall"]

#: Distance (m) between the two walls of a partition, as in ASE.
GAP = 0.15
#: Openings keep this far (m) from wall ends and from each other.
MARGIN = 0.2


@dataclass(frozen=True)
class PlanOptions:
    """What layouts look like (defaults: ASE-like apartments)."""

    min_rooms: int = 1
    max_rooms: int = 10
    min_height: float = 2.4  # m, the scene's single wall height
    max_height: float = 3.5
    cell: tuple[float, float] = (1.9, 3.9)  # m, side lengths of the grid cells rooms are made of
    p_chamfer: float = 0.35  # a plan has diagonally cut corners
    p_rotate: float = 0.25  # a plan is turned by an arbitrary angle
    p_extra_door: float = 0.25  # a second route between rooms that already connect
    furnish: bool = True


@dataclass
class Wall:
    """One straight wall of one room, ``a → b`` clockwise around it (as ASE writes them)."""

    room: int
    a: np.ndarray
    b: np.ndarray
    #: intervals (s0, s1), metres from ``a``, where the wall faces the outside
    exterior: list[tuple[float, float]] = field(default_factory=list)
    #: intervals taken by openings (with their margins)
    taken: list[tuple[float, float]] = field(default_factory=list)
    #: "straight", or what an extension made of it (e.g. "curved", with ``controls``)
    kind: str = "straight"
    controls: tuple[tuple[float, float], tuple[float, float]] | None = None

    @property
    def length(self) -> float:
        return float(np.hypot(*(self.b - self.a)))

    @property
    def u(self) -> np.ndarray:
        """Unit direction a → b."""
        return (self.b - self.a) / self.length

    @property
    def inward(self) -> np.ndarray:
        """Unit floor normal toward the room (walls run clockwise: the room is on the right)."""
        u = self.u
        return np.array([u[1], -u[0]])

    def point(self, s: float) -> np.ndarray:
        return self.a + self.u * s

    def is_free(self, s0: float, s1: float, margin: float = MARGIN) -> bool:
        """Whether [s0, s1] keeps ``margin`` from the ends and from every opening."""
        if s0 < margin or s1 > self.length - margin:
            return False
        return all(s1 + margin <= t0 or s0 - margin >= t1 for t0, t1 in self.taken)

    def is_exterior(self, s0: float, s1: float) -> bool:
        return any(e0 <= s0 and s1 <= e1 for e0, e1 in self.exterior)


@dataclass
class Opening:
    """A door or window: centre on the floor plan (between both walls of a partition)."""

    kind: str  # "door" | "window"
    walls: tuple[int, int | None]
    center: np.ndarray
    bottom: float
    width: float
    height: float
    #: extra parameter values an extension adds (door states)
    extra: dict[str, object] = field(default_factory=dict)


@dataclass
class Item:
    """An object: centre, yaw and full sizes (local x along its width, +y toward its back)."""

    cls: str
    center: tuple[float, float, float]
    yaw: float
    size: tuple[float, float, float]
    room: int
    priority: float  # the lowest go first when a scene needs fewer tokens
    wall: int | None = None  # the wall it stands against
    support: int | None = None  # the item it stands on
    role: str = ""  # what the furnisher placed it as ("desk", "wardrobe", ...)
    dropped: bool = False

    def footprint(self) -> Polygon:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hx, hy = self.size[0] / 2, self.size[1] / 2
        pts = [(x * c - y * s + self.center[0], x * s + y * c + self.center[1]) for x, y in _corners(hx, hy)]
        return Polygon(pts)

    @property
    def z_range(self) -> tuple[float, float]:
        return (self.center[2] - self.size[2] / 2, self.center[2] + self.size[2] / 2)


def _corners(hx: float, hy: float) -> list[tuple[float, float]]:
    return [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]


@dataclass
class Room:
    """A room: its floor (inside its walls), its walls' indices and what it is used as."""

    polygon: Polygon
    walls: list[int]
    kind: str = ""
    outline: Polygon | None = None  # before the partition inset (the grid cells it covers)


@dataclass
class Plan:
    """A whole layout; extensions add their entities' values to ``extras`` by command."""

    rooms: list[Room]
    walls: list[Wall]
    openings: list[Opening]
    height: float
    items: list[Item] = field(default_factory=list)
    extras: dict[str, list[dict[str, object]]] = field(default_factory=dict)
    #: per room: (footprint, z0, z1) of everything placed, and of the space doors and windows need
    occupied: list[list[tuple[Polygon, float, float]]] = field(default_factory=list)

    def fits(self, room: int, shape: Polygon, z0: float, z1: float, *, inside: float = 0.005) -> bool:
        """Whether ``shape`` (z0..z1) lies in the room and clear of everything placed there."""
        if not self.rooms[room].polygon.buffer(-inside, join_style="mitre").contains(shape):
            return False
        for other, a, b in self.occupied[room]:
            if min(z1, b) - max(z0, a) > 1e-6 and other.intersection(shape).area > 1e-6:
                return False
        return True

    def occupy(self, room: int, shape: Polygon, z0: float, z1: float) -> None:
        self.occupied[room].append((shape, z0, z1))
