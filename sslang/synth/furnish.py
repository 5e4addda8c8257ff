"""Furniture for a floor plan: objects with ASE class names, placed as people place them.

Each room gets a use (living room, bedroom, dining room, office, hall) from
its size, and a program of objects for that use: beds, wardrobes, sofas and
shelves with their backs to a wall, chairs around tables and in front of
desks, pillows on beds, lamps and small things on tables and cabinets,
pictures, mirrors and clocks on walls, rugs and plants on free floor. Nothing
interpenetrates: every object is checked against the room's floor and against
the 3D extent of what is already there, including the space doors need to
swing and the wall under a window. Objects that do not fit are left out.

>>> import numpy as np
>>> from sslang.synth.floorplan import PlanOptions, sample_plan
>>> plan = sample_plan(np.random.default_rng(3), PlanOptions(min_rooms=2, max_rooms=2))
>>> len(plan.items) > 4, {r.kind for r in plan.rooms} <= set(PROGRAMS)
(True, True)
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from shapely.geometry import Point, Polygon

from .plan import Item, Plan

__all__ = ["CATALOG", "PROGRAMS", "furnish"]

#: role -> (ASE class, (width range, depth range, height range)) in metres; width runs along the wall.
CATALOG: dict[str, tuple[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]]] = {
    "bed": ("bed", ((1.4, 1.9), (1.95, 2.15), (0.45, 0.65))),
    "single_bed": ("bed", ((0.9, 1.1), (1.95, 2.1), (0.4, 0.6))),
    "pillow": ("pillow", ((0.45, 0.6), (0.3, 0.4), (0.12, 0.2))),
    "nightstand": ("cabinet", ((0.4, 0.55), (0.35, 0.45), (0.45, 0.6))),
    "wardrobe": ("cabinet", ((1.0, 2.0), (0.55, 0.65), (1.9, 2.2))),
    "dresser": ("dresser", ((0.9, 1.5), (0.42, 0.52), (0.75, 0.95))),
    "sofa": ("sofa", ((1.6, 2.5), (0.85, 1.0), (0.75, 0.9))),
    "armchair": ("chair", ((0.7, 0.85), (0.7, 0.85), (0.8, 0.95))),
    "coffee_table": ("table", ((0.9, 1.3), (0.5, 0.7), (0.38, 0.48))),
    "dining_table": ("table", ((1.1, 1.9), (0.75, 1.0), (0.72, 0.78))),
    "desk": ("table", ((1.0, 1.6), (0.55, 0.75), (0.72, 0.78))),
    "chair": ("chair", ((0.42, 0.5), (0.45, 0.55), (0.82, 1.0))),
    "shelf": ("shelf", ((0.7, 1.6), (0.28, 0.4), (1.5, 2.0))),
    "low_cabinet": ("cabinet", ((0.8, 1.8), (0.4, 0.6), (0.5, 0.9))),
    "tv": ("electronic_device", ((0.8, 1.4), (0.06, 0.1), (0.5, 0.8))),
    "laptop": ("electronic_device", ((0.3, 0.4), (0.22, 0.3), (0.02, 0.04))),
    "floor_lamp": ("lamp", ((0.25, 0.4), (0.25, 0.4), (1.4, 1.8))),
    "table_lamp": ("lamp", ((0.18, 0.3), (0.18, 0.3), (0.3, 0.5))),
    "plant": ("plant_or_flower_pot", ((0.3, 0.5), (0.3, 0.5), (0.4, 1.2))),
    "picture": ("picture_frame_or_painting", ((0.4, 1.2), (0.02, 0.04), (0.3, 0.9))),
    "mirror": ("mirror", ((0.4, 0.8), (0.02, 0.04), (0.6, 1.2))),
    "clock": ("clock", ((0.25, 0.4), (0.04, 0.06), (0.25, 0.4))),
    "rug": ("rug", ((1.2, 2.4), (0.8, 1.7), (0.01, 0.02))),
    "vase": ("vase", ((0.1, 0.2), (0.1, 0.2), (0.2, 0.4))),
    "jar": ("jar", ((0.1, 0.18), (0.1, 0.18), (0.12, 0.25))),
    "basket": ("container_or_basket", ((0.25, 0.45), (0.25, 0.4), (0.2, 0.4))),
    "clothes_rack": ("clothes_rack", ((0.8, 1.4), (0.4, 0.55), (1.5, 1.8))),
}


class _Room:
    """Placement helpers for one room of a plan."""

    def __init__(self, plan: Plan, rng: np.random.Generator, room: int):
        self.plan, self.rng, self.room = plan, rng, room
        walls = [k for k in plan.rooms[room].walls if plan.walls[k].kind == "straight"]
        self.walls = sorted(walls, key=lambda k: -plan.walls[k].length)
        w = plan.walls[self.walls[0]]
        self.axis = math.atan2(w.u[1], w.u[0])

    def size(self, role: str) -> tuple[str, tuple[float, float, float]]:
        cls, ranges = CATALOG[role]
        return cls, tuple(float(self.rng.uniform(*r)) for r in ranges)  # type: ignore[return-value]

    def _place(self, item: Item) -> int | None:
        fp = item.footprint()
        z0, z1 = item.z_range
        if not self.plan.fits(self.room, fp, z0, z1):
            return None
        self.plan.items.append(item)
        self.plan.occupy(self.room, fp, z0, z1)
        return len(self.plan.items) - 1

    def against_wall(
        self,
        role: str,
        priority: float,
        *,
        z0: float = 0.0,
        gap: float = 0.02,
        wall: int | None = None,
        beside: tuple[int, int] | None = None,
        tries: int = 12,
    ) -> int | None:
        """Back to a wall (local +y toward it), standing at ``z0``; ``beside=(item, ±1)``: next to
        an object against the same wall, on its right (+1) or left (-1)."""
        cls, (w, d, h) = self.size(role)
        s = None
        if beside is not None:
            base = self.plan.items[beside[0]]
            if base.wall is None:
                return None
            wall = base.wall
            wl = self.plan.walls[wall]
            along = float(np.dot(np.asarray(base.center[:2]) - wl.a, wl.u))
            # the base's +x runs against the wall's direction (its back is to the wall)
            s = along - beside[1] * (base.size[0] / 2 + w / 2 + 0.03)
        for _ in range(tries if s is None else 1):
            wid = wall if wall is not None else self.walls[int(self.rng.integers(len(self.walls)))]
            wl = self.plan.walls[wid]
            if wl.length < w + 0.1:
                continue
            at = s if s is not None else float(self.rng.uniform(w / 2 + 0.05, wl.length - w / 2 - 0.05))
            n = wl.inward
            c = wl.point(at) + n * (d / 2 + gap)
            yaw = math.atan2(n[0], -n[1])
            got = self._place(Item(cls, (c[0], c[1], z0 + h / 2), yaw, (w, d, h), self.room, priority, wid, role=role))
            if got is not None:
                return got
        return None

    def free(self, role: str, priority: float, *, tries: int = 20) -> int | None:
        """Anywhere on the floor, turned to the room's axes (sometimes a little off)."""
        cls, (w, d, h) = self.size(role)
        poly = self.plan.rooms[self.room].polygon
        x0, y0, x1, y1 = poly.bounds
        for _ in range(tries):
            p = (float(self.rng.uniform(x0, x1)), float(self.rng.uniform(y0, y1)))
            if not poly.contains(Point(p)):
                continue
            yaw = self.axis + int(self.rng.integers(4)) * math.pi / 2
            if self.rng.random() < 0.2:
                yaw += float(self.rng.uniform(-0.4, 0.4))
            got = self._place(Item(cls, (p[0], p[1], h / 2), yaw, (w, d, h), self.room, priority, role=role))
            if got is not None:
                return got
        return None

    def relative(
        self,
        base: int,
        role: str,
        priority: float,
        local: tuple[float, float],
        turn: float = 0.0,
        *,
        gap: float = 0.05,
        along: float | None = None,
    ) -> int | None:
        """On the floor beside ``base``: ``local`` is in units of the two objects' half sizes plus ``gap``.

        (0, -1) is right in front of it, (1, 0) to its right, (0, 1) behind; ``along``
        replaces the x offset by a distance (m) along the base's width.
        """
        b = self.plan.items[base]
        cls, (w, d, h) = self.size(role)
        # this object's extent along the base's axes, once turned
        ex, ey = (w, d) if abs(math.sin(turn)) < 0.5 else (d, w)
        dx = local[0] * (b.size[0] / 2 + ex / 2 + gap) if along is None else along
        dy = local[1] * (b.size[1] / 2 + ey / 2 + gap)
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        p = (b.center[0] + dx * c - dy * s, b.center[1] + dx * s + dy * c)
        return self._place(Item(cls, (p[0], p[1], h / 2), b.yaw + turn, (w, d, h), self.room, priority, role=role))

    def on_top(self, base: int, role: str, priority: float, *, at: tuple[float, float] | None = None) -> int | None:
        """Standing on ``base`` (a table, a cabinet, a bed): inside its top, touching it."""
        b = self.plan.items[base]
        cls, (w, d, h) = self.size(role)
        turn = float(self.rng.uniform(-0.3, 0.3)) if self.rng.random() < 0.5 else 0.0
        rx, ry = b.size[0] / 2 - w / 2 - 0.03, b.size[1] / 2 - d / 2 - 0.03
        if rx < 0 or ry < 0:
            return None
        for _ in range(6):
            lx, ly = at if at is not None else (float(self.rng.uniform(-rx, rx)), float(self.rng.uniform(-ry, ry)))
            c, s = math.cos(b.yaw), math.sin(b.yaw)
            p = (b.center[0] + lx * c - ly * s, b.center[1] + lx * s + ly * c)
            top = b.center[2] + b.size[2] / 2
            item = Item(cls, (p[0], p[1], top + h / 2), b.yaw + turn, (w, d, h), self.room, priority, support=base)
            item.role = role
            if not b.footprint().contains(item.footprint()):
                continue
            got = self._place(item)
            if got is not None:
                return got
        return None

    def wall_hung(self, role: str, priority: float, bottom: tuple[float, float]) -> int | None:
        return self.against_wall(role, priority, z0=float(self.rng.uniform(*bottom)), gap=0.005)

    def chairs_around(self, table: int, count: int, priority: float) -> None:
        """Chairs on the long sides of a table (then at its ends), backs away from it."""
        t = self.plan.items[table]
        per_side = max(1, min(3, int(t.size[0] / 0.6)))
        spots: list[tuple[tuple[float, float], float, float | None]] = []
        for k in range(per_side):
            x = ((k + 0.5) / per_side - 0.5) * t.size[0]
            spots += [((0, -1), math.pi, x), ((0, 1), 0.0, x)]
        spots += [((1, 0), -math.pi / 2, None), ((-1, 0), math.pi / 2, None)]
        for k, (local, turn, along) in enumerate(spots[:count]):
            self.relative(table, "chair", priority - 0.1 * k, local, turn, along=along)


def _living(r: _Room) -> None:
    sofa = r.against_wall("sofa", 9)
    if sofa is not None:
        ct = r.relative(sofa, "coffee_table", 8, (0, -1), gap=0.4)
        if ct is not None and r.rng.random() < 0.6:
            r.on_top(ct, "vase", 2)
    for _ in range(int(r.rng.integers(0, 3))):
        r.free("armchair", 5)
    cab = r.against_wall("low_cabinet", 5)
    if cab is not None:
        r.on_top(cab, "tv", 4, at=(0.0, 0.1))
    for _ in range(int(r.rng.integers(1, 3))):
        r.against_wall("shelf", 5)
    r.against_wall("floor_lamp", 4)
    r.against_wall("plant", 3)
    for _ in range(int(r.rng.integers(1, 4))):
        r.wall_hung("picture", 3, (1.1, 1.6))
    r.free("rug", 2)
    r.free("basket", 1)


def _bedroom(r: _Room) -> None:
    role = "bed" if r.plan.rooms[r.room].polygon.area > 10 else "single_bed"
    bed = r.against_wall(role, 9)
    if bed is not None:
        b = r.plan.items[bed]
        n = 2 if b.size[0] > 1.2 else 1
        for k in range(n):
            x = 0.0 if n == 1 else (k - 0.5) * b.size[0] / 2
            r.on_top(bed, "pillow", 2, at=(x, b.size[1] / 2 - 0.3))
        for side in (-1, 1):
            ns = r.against_wall("nightstand", 6, beside=(bed, side))
            if ns is not None:
                r.on_top(ns, "table_lamp", 3)
    r.against_wall("wardrobe", 7)
    dr = r.against_wall("dresser", 5)
    if dr is not None:
        r.on_top(dr, "jar" if r.rng.random() < 0.5 else "vase", 1)
    r.wall_hung("mirror", 3, (0.9, 1.3))
    for _ in range(int(r.rng.integers(1, 3))):
        r.wall_hung("picture", 3, (1.1, 1.6))
    r.against_wall("plant", 2)
    r.free("rug", 2)
    if r.rng.random() < 0.4:
        r.against_wall("clothes_rack", 3)
    if r.rng.random() < 0.5:
        r.free("chair", 3)


def _dining(r: _Room) -> None:
    table = r.free("dining_table", 9, tries=40)
    if table is not None:
        r.chairs_around(table, int(r.rng.integers(2, 7)), 7)
        if r.rng.random() < 0.7:
            r.on_top(table, "vase", 2)
        if r.rng.random() < 0.5:
            r.on_top(table, "jar", 1)
    for _ in range(int(r.rng.integers(1, 3))):
        cab = r.against_wall("low_cabinet", 5)
        if cab is not None and r.rng.random() < 0.5:
            r.on_top(cab, "basket", 1)
    r.against_wall("shelf", 4)
    r.wall_hung("picture", 3, (1.1, 1.6))
    r.wall_hung("clock", 2, (1.7, 2.0))
    r.against_wall("plant", 2)
    r.against_wall("floor_lamp", 3)


def _office(r: _Room) -> None:
    desk = r.against_wall("desk", 9)
    if desk is not None:
        r.relative(desk, "chair", 7, (0, -1), math.pi, gap=0.05)
        r.on_top(desk, "laptop", 3)
        r.on_top(desk, "table_lamp", 3)
    for _ in range(int(r.rng.integers(1, 3))):
        r.against_wall("shelf", 5)
    r.against_wall("low_cabinet", 5)
    r.against_wall("plant", 2)
    r.wall_hung("picture", 3, (1.1, 1.6))
    r.wall_hung("clock", 2, (1.7, 2.0))


def _hall(r: _Room) -> None:
    r.against_wall("low_cabinet" if r.rng.random() < 0.5 else "shelf", 5)
    r.wall_hung("mirror", 3, (0.9, 1.3))
    r.wall_hung("picture", 3, (1.1, 1.6))
    r.against_wall("plant", 2)
    r.against_wall("basket", 2)
    if r.rng.random() < 0.4:
        r.against_wall("clothes_rack", 3)


#: room use -> its furnishing program
PROGRAMS: dict[str, Callable[[_Room], None]] = {
    "living": _living,
    "bedroom": _bedroom,
    "dining": _dining,
    "office": _office,
    "hall": _hall,
}


def _reserve_openings(plan: Plan) -> None:
    """Keep the swing of every door and the wall under every window clear."""
    for o in plan.openings:
        for wid in o.walls:
            if wid is None:
                continue
            w = plan.walls[wid]
            s = float(np.dot(o.center - w.a, w.u))
            depth = o.width + 0.15 if o.kind == "door" else 0.3
            a, b = w.point(s - o.width / 2 - 0.1), w.point(s + o.width / 2 + 0.1)
            n = w.inward
            zone = Polygon([a, b, b + n * depth, a + n * depth])
            top = o.bottom + o.height + (0.1 if o.kind == "door" else 0.0)
            plan.occupy(w.room, zone, o.bottom, top)


def _uses(plan: Plan, rng: np.random.Generator) -> list[str]:
    areas = [r.polygon.area for r in plan.rooms]
    if len(areas) == 1:
        return [str(rng.choice(["living", "bedroom", "office", "dining"]))]
    order = sorted(range(len(areas)), key=lambda k: -areas[k])
    uses = [""] * len(areas)
    cycle = ["bedroom", "dining", "bedroom", "office"]
    for rank, k in enumerate(order):
        if rank == 0:
            uses[k] = "living"
        elif areas[k] < 6.0:
            uses[k] = "hall"
        else:
            uses[k] = cycle[(rank - 1 + int(rng.integers(0, 2))) % len(cycle)]
    return uses


def furnish(plan: Plan, rng: np.random.Generator) -> None:
    """Give every room of ``plan`` a use and its objects (appended to ``plan.items``)."""
    _reserve_openings(plan)
    for k, use in enumerate(_uses(plan, rng)):
        plan.rooms[k].kind = use
        PROGRAMS[use](_Room(plan, rng, k))
