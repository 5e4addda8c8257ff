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

__all__ = ["APARTMENT_PLAN", "GAP", "MARGIN", "Item", "Opening", "Plan", "PlanOptions", "Room", "Wall"]

#: Distance (m) between the two walls of a partition, as in ASE.
GAP = 0.15
#: Openings keep this far (m) from wall ends and from each other.
MARGIN = 0.2


@dataclass(frozen=True)
class PlanOptions:
    """What layouts look like: the distributions a style draws plans from.

    The defaults are the ``ase`` style's (:mod:`sslang.synth.styles`), calibrated on ASE's
    ground truth; the ``apartment`` style is today's grid of small rooms. Ranges are uniform;
    ``door_widths`` / ``window_widths`` are mixtures ``((weight, low, high), ...)``.
    """

    min_rooms: int = 1
    max_rooms: int = 5
    #: probability of each room count min_rooms..max_rooms (None, or another number of them: uniform)
    room_weights: tuple[float, ...] | None = (0.3, 0.36, 0.17, 0.1, 0.07)
    min_height: float = 2.8  # m, the scene's single wall height
    max_height: float = 4.0
    cell: tuple[float, float] = (3.0, 6.2)  # m, side lengths of the grid cells rooms are made of
    p_chamfer: float = 0.03  # a plan has diagonally cut corners
    p_rotate: float = 0.02  # a plan is turned by an arbitrary angle
    p_extra_door: float = 0.1  # a second route between rooms that already connect
    gap: tuple[float, float] = (0.114, 0.169)  # m, distance between the two walls of a partition (per scene)
    door_widths: tuple[tuple[float, float, float], ...] = ((0.55, 1.0, 1.45), (0.45, 1.45, 1.95))
    door_height: tuple[float, float] = (1.92, 2.06)  # m, at most the wall height - 0.15
    min_door_width: float = 1.0  # m: narrower doors (where a partition is short) are not placed
    min_exterior_door_width: float = 1.0  # m, the same for doors to the outside
    exterior_doors: tuple[int, ...] = (1, 1, 1, 1, 1, 2, 2, 3)  # drawn from, per scene
    min_exterior_doors: int = 1  # a plan that cannot place this many is redrawn
    window_widths: tuple[tuple[float, float, float], ...] = ((0.9, 1.0, 2.8), (0.1, 2.8, 5.0))
    window_height: tuple[float, float] = (1.2, 2.9)  # m, at most the wall height - 0.4
    window_sill: tuple[float, float] = (0.05, 1.0)  # m above the floor
    #: a window sits high instead, its sill ``high_sill`` above the floor (as far as the wall's
    #: height allows): real ASE sills reach 2.40 m (median 0.50 m); scene 0 has one at 1.64 m
    p_high_sill: float = 0.2
    high_sill: tuple[float, float] = (1.0, 2.4)  # m
    p_window: float = 0.45  # an outside wall has a window
    p_second_window: float = 0.3  # ... and a second one, when more than 5 m of it face outside
    #: an opening is placed against one end of its wall (an outside wall, or a partition's shared
    #: stretch), its near edge ``end_margin`` from it, else anywhere at least MARGIN from both: in
    #: real scene 0, 4 of the 7 doors and windows end 0.12-0.15 m from a wall's end (median 0.14 m)
    p_at_end: float = 0.6
    end_margin: tuple[float, float] = (0.1, 0.2)  # m
    max_wall: float = 16.0  # m: a plan with a longer wall is redrawn
    furnish: bool = True


#: Today's generator: grids of small rooms (the ``apartment`` style's layouts).
APARTMENT_PLAN = PlanOptions(
    min_rooms=1,
    max_rooms=10,
    room_weights=None,
    min_height=2.4,
    max_height=3.5,
    cell=(1.9, 3.9),
    p_chamfer=0.35,
    p_rotate=0.25,
    p_extra_door=0.25,
    gap=(GAP, GAP),
    door_widths=((0.65, 0.8, 1.05), (0.35, 1.05, 1.9)),
    door_height=(1.95, 2.3),
    min_door_width=0.7,
    min_exterior_door_width=0.0,
    exterior_doors=(0, 1, 1, 1, 1, 1, 1, 2, 2, 2),
    min_exterior_doors=0,
    window_widths=((1.0, 0.6, 2.6),),
    window_height=(0.8, 2.3),
    window_sill=(0.1, 1.1),
    p_window=0.6,
    p_second_window=0.5,
    p_at_end=0.0,
    p_high_sill=0.0,
    max_wall=float("inf"),
)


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

    def is_free(self, s0: float, s1: float, margin: float = MARGIN, end_margin: float | None = None) -> bool:
        """Whether [s0, s1] keeps ``margin`` from every opening, and ``end_margin`` (default
        ``margin``) from the ends."""
        ends = margin if end_margin is None else end_margin
        if s0 < ends or s1 > self.length - ends:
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
    #: distance between the two walls of a partition
    gap: float = GAP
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
