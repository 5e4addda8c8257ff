"""Floor plans of synthetic scenes: rooms, walls, doors and windows in ASE conventions.

A :class:`Plan` is the layout a scene is sampled from, as plain data: rooms
(their floor polygons), per-room zero-thickness walls, openings and furniture
(:mod:`sslang.synth.furnish`). The samplers of the commands (``SAMPLER`` here for the
base commands, in the module beside each extension's ``.lark`` for the rest;
dispatch in :mod:`sslang.synth.sampler`) turn it into entities.

Layouts follow ASE's ground truth: rooms are unions of cells of an irregular
grid (rectangles, L and U shapes), some exterior corners are cut diagonally
and some plans are turned by an arbitrary angle (non-Manhattan walls); every
room has its own walls, so a partition is two parallel walls ``GAP`` apart and
a door through it names both; doors and windows in an outside wall name one
wall and ``wall1_id=-1``; all walls share one height. The sizes, counts and
probabilities are :class:`PlanOptions`: its defaults are the ``ase`` style's
(few large rooms), :data:`~sslang.synth.plan.APARTMENT_PLAN` the ``apartment``
style's (:mod:`sslang.synth.styles`).

>>> import numpy as np
>>> plan = sample_plan(np.random.default_rng(7), PlanOptions(min_rooms=3, max_rooms=3))
>>> len(plan.rooms), all(w.length > 0.5 for w in plan.walls), 2.8 <= plan.height <= 4.0
(3, True, True)
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import shapely
import shapely.affinity
from shapely.geometry import LineString, Polygon, box
from shapely.geometry.polygon import orient
from shapely.ops import linemerge, unary_union

from .draft import rounded
from .furnish import furnish
from .plan import GAP, MARGIN, Item, Opening, Plan, PlanOptions, Room, Wall

if TYPE_CHECKING:
    from .draft import Draft

__all__ = ["GAP", "SAMPLER", "Item", "Opening", "Plan", "PlanOptions", "Room", "Wall", "sample_plan"]


def sample_plan(rng: np.random.Generator, options: PlanOptions | None = None) -> Plan:
    """A random layout, furnished unless ``options.furnish`` is False (see the module docstring)."""
    opts = options or PlanOptions()
    span = opts.max_rooms - opts.min_rooms + 1
    if opts.room_weights is None or len(opts.room_weights) != span:
        n = int(rng.integers(opts.min_rooms, opts.max_rooms + 1))
    else:
        w = np.asarray(opts.room_weights, dtype=float)
        n = opts.min_rooms + int(rng.choice(len(w), p=w / w.sum()))
    height = float(rng.uniform(opts.min_height, opts.max_height))
    gap = opts.gap[0] if opts.gap[0] == opts.gap[1] else _uniform(rng, *opts.gap)
    for _attempt in range(50):
        outlines = _room_outlines(rng, n, opts)
        if outlines is None:
            continue
        plan = _walls_and_openings(rng, outlines, height, opts, gap)
        if plan is not None:
            break
    else:  # pragma: no cover - 50 failures in a row would be a bug in the layout rules
        raise RuntimeError("could not sample a floor plan")
    if opts.furnish:
        furnish(plan, rng)
    return plan


# -- rooms ----------------------------------------------------------------------


def _room_outlines(rng: np.random.Generator, n: int, opts: PlanOptions) -> list[Polygon] | None:
    # Cells beyond one per room make rooms of several cells: long rooms, L and U shapes.
    extra = int(rng.integers(n // 2, n + 3))
    m = n + extra
    cols = int(np.clip(round(math.sqrt(m * rng.uniform(0.7, 1.5))), 1, m))
    rows = math.ceil(m / cols) + int(rng.integers(0, 2))
    xs = np.r_[0.0, np.cumsum(rng.uniform(*opts.cell, cols))]
    ys = np.r_[0.0, np.cumsum(rng.uniform(*opts.cell, rows))]
    start = (int(rng.integers(cols)), int(rng.integers(rows)))
    active = [start]
    while len(active) < m:
        have = set(active)
        frontier = sorted(
            {
                (c + dc, r + dr)
                for c, r in active
                for dc, dr in ((1, 0), (-1, 0), (0, 1), (0, -1))
                if 0 <= c + dc < cols and 0 <= r + dr < rows and (c + dc, r + dr) not in have
            }
        )
        if not frontier:
            break
        active.append(frontier[int(rng.integers(len(frontier)))])
    if len(active) < n:
        return None
    active.sort()
    # Rooms grow from n seed cells until every cell belongs to one: connected, often L or U shaped.
    owner = {active[i]: k for k, i in enumerate(rng.choice(len(active), n, replace=False))}
    while len(owner) < len(active):
        options = sorted(
            {
                (owner[cell], nb)
                for cell in owner
                for nb in (
                    (cell[0] + 1, cell[1]),
                    (cell[0] - 1, cell[1]),
                    (cell[0], cell[1] + 1),
                    (cell[0], cell[1] - 1),
                )
                if nb in set(active) and nb not in owner
            }
        )
        k, cell = options[int(rng.integers(len(options)))]
        owner[cell] = k
    rooms = []
    for k in range(n):
        cells = [box(xs[c], ys[r], xs[c + 1], ys[r + 1]) for (c, r), o in sorted(owner.items()) if o == k]
        poly = unary_union(cells)
        if not isinstance(poly, Polygon) or poly.interiors:
            return None
        rooms.append(_simplified(poly))
    if rng.random() < opts.p_chamfer:
        rooms = _chamfer(rng, rooms)
    if rng.random() < opts.p_rotate:
        angle = float(rng.uniform(-math.pi, math.pi))
        rooms = [shapely.affinity.rotate(p, angle, origin=(0, 0), use_radians=True) for p in rooms]
    centre = unary_union(rooms).centroid
    dx, dy = -centre.x + rng.uniform(-2, 2), -centre.y + rng.uniform(-2, 2)
    return [shapely.affinity.translate(p, dx, dy) for p in rooms]


def _simplified(poly: Polygon) -> Polygon:
    return Polygon(_ring(poly))


def _ring(poly: Polygon) -> list[tuple[float, float]]:
    """The exterior ring without the closing point, repeated points or collinear vertices."""
    pts = [tuple(p) for p in np.asarray(poly.exterior.coords)[:-1]]
    changed = True
    while changed and len(pts) > 3:
        changed = False
        for i in range(len(pts)):
            p0, p1, p2 = np.array(pts[i - 1]), np.array(pts[i]), np.array(pts[(i + 1) % len(pts)])
            d1, d2 = p1 - p0, p2 - p1
            if np.hypot(*d1) < 1e-6 or abs(d1[0] * d2[1] - d1[1] * d2[0]) < 1e-9 * max(
                1.0, np.hypot(*d1) * np.hypot(*d2)
            ):
                del pts[i]
                changed = True
                break
    return pts


def _chamfer(rng: np.random.Generator, rooms: list[Polygon]) -> list[Polygon]:
    # Cut convex corners of the building that belong to one room only: a diagonal wall.
    out = list(rooms)
    for _ in range(int(rng.integers(1, 3))):
        cands = []
        for k, poly in enumerate(out):
            others = unary_union([p for j, p in enumerate(out) if j != k])
            pts = _ring(orient(poly, 1.0))
            for i, v in enumerate(pts):
                p0, p1 = np.array(pts[i - 1]), np.array(pts[(i + 1) % len(pts)])
                e1, e2 = p0 - np.array(v), p1 - np.array(v)
                convex = (np.array(v) - p0)[0] * e2[1] - (np.array(v) - p0)[1] * e2[0] > 0
                orthogonal = abs(float(np.dot(e1, e2))) < 1e-6
                if convex and orthogonal and (others.is_empty or others.distance(shapely.Point(v)) > 1e-6):
                    cands.append((k, v, e1, e2))
        if not cands:
            break
        k, v, e1, e2 = cands[int(rng.integers(len(cands)))]
        # (short edges get the shortest cut: U(0.5, 0.4 * length) would be empty)
        l1 = _uniform(rng, 0.5, min(1.6, 0.4 * np.hypot(*e1)))
        l2 = _uniform(rng, 0.5, min(1.6, 0.4 * np.hypot(*e2)))
        v = np.array(v)
        tri = Polygon([v, v + e1 / np.hypot(*e1) * l1, v + e2 / np.hypot(*e2) * l2])
        cut = out[k].difference(tri)
        if isinstance(cut, Polygon) and not cut.interiors:
            out[k] = _simplified(cut)
    return out


# -- walls and openings ------------------------------------------------------------


def _walls_and_openings(
    rng: np.random.Generator, outlines: list[Polygon], height: float, opts: PlanOptions, gap: float = GAP
) -> Plan | None:
    rooms: list[Room] = []
    walls: list[Wall] = []
    for k, outline in enumerate(outlines):
        inner = outline.buffer(-gap / 2, join_style="mitre", mitre_limit=10.0) if len(outlines) > 1 else outline
        if not isinstance(inner, Polygon) or inner.is_empty or inner.interiors:
            return None
        pts = _ring(orient(inner, -1.0))  # clockwise, as ASE writes walls
        first = min(range(len(pts)), key=lambda i: (-round(pts[i][1], 6), round(pts[i][0], 6)))
        pts = pts[first:] + pts[:first]
        ids = []
        for i, p in enumerate(pts):
            a, b = np.array(p, dtype=float), np.array(pts[(i + 1) % len(pts)], dtype=float)
            if np.hypot(*(b - a)) < 0.3:
                return None  # a sliver wall: the inset folded a corner
            if np.hypot(*(b - a)) > opts.max_wall:
                return None
            ids.append(len(walls))
            walls.append(Wall(k, a, b))
        rooms.append(Room(Polygon(pts), ids, outline=outline))
    for w in walls:
        others = unary_union([o for j, o in enumerate(outlines) if j != w.room])
        probe = LineString([w.a - w.inward * (gap / 2 + 0.03), w.b - w.inward * (gap / 2 + 0.03)])
        outside = probe if others.is_empty else probe.difference(others)
        for piece in getattr(outside, "geoms", [outside]):
            if piece.is_empty or piece.length < 1e-3:
                continue
            s = sorted(float(np.dot(np.asarray(c) - (w.a - w.inward * (gap / 2 + 0.03)), w.u)) for c in piece.coords)
            w.exterior.append((max(0.0, s[0]), min(w.length, s[-1])))
    plan = Plan(rooms, walls, [], height, occupied=[[] for _ in rooms], gap=gap)
    if not _interior_doors(rng, plan, outlines, opts):
        return None
    if not _exterior_openings(rng, plan, opts):
        return None
    return plan


def _interior_doors(rng: np.random.Generator, plan: Plan, outlines: list[Polygon], opts: PlanOptions) -> bool:
    n = len(outlines)
    edges = []
    for i in range(n):
        for j in range(i + 1, n):
            shared = outlines[i].boundary.intersection(outlines[j].boundary)
            if shared.is_empty or shared.length < 1.3:
                continue
            lines = [g for g in getattr(shared, "geoms", [shared]) if isinstance(g, LineString)]
            merged = linemerge(lines) if len(lines) > 1 else lines[0]
            pieces = [g for g in getattr(merged, "geoms", [merged]) if isinstance(g, LineString) and g.length >= 1.3]
            if pieces:
                edges.append((i, j, pieces))
    parent = list(range(n))

    def root(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for e in rng.permutation(len(edges)):
        i, j, pieces = edges[int(e)]
        joined = root(i) != root(j)
        if not joined and rng.random() >= opts.p_extra_door:
            continue
        if _door_between(rng, plan, i, j, pieces, opts) and joined:
            parent[root(i)] = root(j)
    return len({root(k) for k in range(n)}) == 1


def _mixture(rng: np.random.Generator, parts: tuple[tuple[float, float, float], ...], most: float) -> float:
    """A draw from a mixture of uniforms ``((weight, low, high), ...)``, at most ``most`` (not below a
    component's low)."""
    _w, lo, hi = parts[0]
    if len(parts) > 1:
        u, acc = float(rng.random()), 0.0
        total = sum(p[0] for p in parts)
        for weight, lo, hi in parts:  # noqa: B007 - the last component takes what rounding leaves
            acc += weight / total
            if u < acc:
                break
    return _uniform(rng, lo, min(hi, max(lo + 0.01, most)))


def _door_size(rng: np.random.Generator, height: float, room: float, opts: PlanOptions) -> tuple[float, float]:
    # Apartment: most doors are single leaves, some wide openings (1.7-1.9 m); ASE: 1.0-1.95 m.
    w = _mixture(rng, opts.door_widths, math.inf)
    h = _uniform(rng, opts.door_height[0], min(opts.door_height[1], height - 0.15))
    return min(w, room), h


def _door_between(
    rng: np.random.Generator, plan: Plan, i: int, j: int, pieces: list[LineString], opts: PlanOptions
) -> bool:
    for _ in range(8):
        piece = pieces[int(rng.integers(len(pieces)))]
        w, h = _door_size(rng, plan.height, piece.length - 2 * MARGIN - 0.2, opts)
        if w < opts.min_door_width:
            continue
        end = _at_end(rng, opts)
        if end is None:
            t, m = _uniform(rng, MARGIN + 0.1 + w / 2, piece.length - MARGIN - 0.1 - w / 2), MARGIN
        else:
            m, first = end
            t = m + w / 2 if first else piece.length - m - w / 2
            m -= 1e-9  # the edge lies at m: rounding must not refuse it
        c = np.asarray(piece.interpolate(t).coords[0])
        hosts = []
        for room in (i, j):
            best = None
            for wid in plan.rooms[room].walls:
                wall = plan.walls[wid]
                s = float(np.dot(c - wall.a, wall.u))
                d = float(np.dot(c - wall.a, wall.inward))
                if abs(d + plan.gap / 2) < 1e-3 and wall.is_free(s - w / 2, s + w / 2, end_margin=min(m, MARGIN)):
                    best = (wid, s)
            if best is None:
                break
            hosts.append(best)
        if len(hosts) != 2:
            continue
        for wid, s in hosts:
            plan.walls[wid].taken.append((s - w / 2, s + w / 2))
        plan.openings.append(Opening("door", (hosts[0][0], hosts[1][0]), c, 0.0, w, h))
        return True
    return False


def _exterior_openings(rng: np.random.Generator, plan: Plan, opts: PlanOptions) -> bool:
    """Doors and windows in outside walls; False when fewer than ``opts.min_exterior_doors`` fit."""
    H = plan.height
    outside = [k for k, w in enumerate(plan.walls) if w.exterior]
    n_doors = int(rng.choice(list(opts.exterior_doors)))
    placed_doors = 0
    for _ in range(n_doors):
        for _try in range(10 if opts.min_exterior_doors == 0 else 30):
            if not outside:
                break
            wid = outside[int(rng.integers(len(outside)))]
            wall = plan.walls[wid]
            w, h = _door_size(rng, H, wall.length - 2 * MARGIN, opts)
            placed = w >= opts.min_exterior_door_width and _on_wall(rng, plan, wid, w, "door", 0.0, h, opts)
            if placed:
                placed_doors += 1
                break
    if placed_doors < min(opts.min_exterior_doors, n_doors):
        return False
    (s_lo, s_hi), (h_lo, h_hi) = opts.window_sill, opts.window_height
    for wid in outside:
        wall = plan.walls[wid]
        ext = sum(e1 - e0 for e0, e1 in wall.exterior)
        count = int(rng.random() < opts.p_window) + int(ext > 5.0 and rng.random() < opts.p_second_window)
        for _ in range(count):
            for _try in range(6):
                w = _mixture(rng, opts.window_widths, ext - 2 * MARGIN)
                h = _uniform(rng, h_lo, min(h_hi, H - 0.4))
                bottom = _uniform(rng, s_lo, max(s_lo + 0.01, min(s_hi, H - 0.1 - h)))
                # Drawn only where high sills are asked for, so that other styles keep their scenes.
                if opts.p_high_sill > 0 and rng.random() < opts.p_high_sill:
                    top = min(opts.high_sill[1], H - 0.1 - h)
                    if top > opts.high_sill[0]:
                        bottom = _uniform(rng, opts.high_sill[0], top)
                if _on_wall(rng, plan, wid, w, "window", bottom, h, opts):
                    break
    return True


def _on_wall(
    rng: np.random.Generator, plan: Plan, wid: int, w: float, kind: str, bottom: float, h: float, opts: PlanOptions
) -> bool:
    wall = plan.walls[wid]
    end = _at_end(rng, opts)
    if end is None:
        if wall.length < w + 2 * MARGIN:
            return False
        s, m = _uniform(rng, MARGIN + w / 2, wall.length - MARGIN - w / 2), MARGIN
    else:
        m, first = end
        s = m + w / 2 if first else wall.length - m - w / 2
        m -= 1e-9  # the edge lies at m: rounding must not refuse it
    if not (wall.is_exterior(s - w / 2, s + w / 2) and wall.is_free(s - w / 2, s + w / 2, end_margin=m)):
        return False
    wall.taken.append((s - w / 2, s + w / 2))
    plan.openings.append(Opening(kind, (wid, None), wall.point(s), bottom, w, h))
    return True


def _at_end(rng: np.random.Generator, opts: PlanOptions) -> tuple[float, bool] | None:
    """None (the opening goes anywhere), or (margin, whether against the stretch's first end):
    ``opts.p_at_end`` of the time. Draws nothing when that is 0, so such styles keep their scenes."""
    if opts.p_at_end <= 0 or rng.random() >= opts.p_at_end:
        return None
    return _uniform(rng, *opts.end_margin), bool(rng.random() < 0.5)


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    """U(lo, hi), or lo when rounding made hi a hair smaller."""
    return lo + max(0.0, hi - lo) * float(rng.random())


# -- the base commands' samplers ------------------------------------------------------


def _xy(p: np.ndarray) -> tuple[float, float]:
    return (rounded(p[0]), rounded(p[1]))


def emit_walls(draft: Draft) -> None:
    """``make_wall``: every straight wall of the plan, room by room."""
    H = rounded(draft.plan.height)
    for k, w in enumerate(draft.plan.walls):
        if w.kind != "straight":
            continue
        (ax, ay), (bx, by) = _xy(w.a), _xy(w.b)
        draft.add("make_wall", k, a_x=ax, a_y=ay, a_z=0.0, b_x=bx, b_y=by, b_z=0.0, height=H, thickness=0.0)


def opening_values(draft: Draft, o: Opening) -> dict[str, object]:
    """The parameter values of an opening (``make_door`` / ``make_window``)."""
    none = draft.language.command(f"make_{o.kind}").param("wall1_id").type.none  # type: ignore[union-attr]
    w0, w1 = o.walls
    x, y = _xy(o.center)
    return {
        "wall0_id": draft.id_of("make_wall", w0),
        "wall1_id": none if w1 is None else draft.id_of("make_wall", w1),
        "position_x": x,
        "position_y": y,
        "position_z": rounded(o.bottom + o.height / 2),
        "width": rounded(o.width),
        "height": rounded(o.height),
    }


def emit_doors(draft: Draft) -> None:
    """``make_door``: interior doors first (both walls named), then doors to the outside."""
    for k, o in enumerate(draft.plan.openings):
        if o.kind == "door":
            draft.add("make_door", k, **opening_values(draft, o))


def emit_windows(draft: Draft) -> None:
    """``make_window``: windows in outside walls."""
    for k, o in enumerate(draft.plan.openings):
        if o.kind == "window":
            draft.add("make_window", k, **opening_values(draft, o))


def emit_bboxes(draft: Draft) -> None:
    """``make_bbox``: the furniture, yaw wrapped to [-π, π)."""
    for k, it in enumerate(draft.plan.items):
        if it.dropped:
            continue
        yaw = (it.yaw + math.pi) % (2 * math.pi) - math.pi
        draft.add(
            "make_bbox",
            k,
            **{"class": it.cls},
            position_x=rounded(it.center[0]),
            position_y=rounded(it.center[1]),
            position_z=rounded(it.center[2]),
            angle_z=yaw,
            scale_x=rounded(it.size[0]),
            scale_y=rounded(it.size[1]),
            scale_z=rounded(it.size[2]),
        )


SAMPLER = {"make_wall": emit_walls, "make_door": emit_doors, "make_window": emit_windows, "make_bbox": emit_bboxes}
