"""Geometry of make_wall_prim: an axis-aligned cuboid unioned with its wall (pilaster, beam, ...)."""

from __future__ import annotations

from sslang.mesh.geometry import Part, box
from sslang.synth.draft import Sampler, rounded


def wall_prim(e, ctx) -> Part:
    c = (e["pos_x"], e["pos_y"], e["pos_z"])
    return box(c, (e["size_x"], e["size_y"], e["size_z"])).into("make_wall", e["wall_id"])


GEOMETRY = {"make_wall_prim": wall_prim}


# -- sampler: pilasters and beams on axis-aligned walls -------------------------------------


def place_wall_prims(draft) -> None:
    """Pilasters (floor to ceiling, standing 8-20 cm into the room) and, now and then, a beam
    under the ceiling along a whole wall; both clear of openings and furniture.

    Wall prims are axis-aligned cuboids, so only walls along x or y get them. Niches would
    need a cuboid cut from the wall, which make_wall_prim cannot express (its parts are unions).
    """
    plan, rng = draft.plan, draft.rng
    H = plan.height
    for k, w in enumerate(plan.walls):
        if w.kind != "straight" or min(abs(w.u[0]), abs(w.u[1])) > 1e-9:
            continue
        n = w.inward
        if w.length >= 2.5 and rng.random() < 0.15:
            size, depth = float(rng.uniform(0.25, 0.5)), float(rng.uniform(0.08, 0.2))
            s = float(rng.uniform(size / 2 + 0.3, w.length - size / 2 - 0.3))
            if w.is_free(s - size / 2, s + size / 2, margin=0.15):
                _add(plan, k, w, n, s, size, depth, 0.0, H)
        elif w.length >= 1.5 and rng.random() < 0.04:
            bh, depth = float(rng.uniform(0.2, 0.4)), float(rng.uniform(0.2, 0.35))
            tops = [o.bottom + o.height for o in plan.openings if k in o.walls]
            if all(t < H - bh - 0.05 for t in tops):
                _add(plan, k, w, n, w.length / 2, w.length, depth, H - bh, H)


def _add(plan, k, w, n, s, size, depth, z0, z1) -> None:
    from shapely.geometry import Polygon

    # The box reaches 5 cm behind the wall's line, into the wall's own solid, so the two join.
    a, b = w.point(s - size / 2), w.point(s + size / 2)
    fp = Polygon([a - n * 0.05, b - n * 0.05, b + n * depth, a + n * depth])
    room = plan.rooms[w.room]
    inside = Polygon([a, b, b + n * depth, a + n * depth])
    if not room.polygon.buffer(1e-6).contains(inside):
        return
    if not all(
        min(z1, hi) - max(z0, lo) <= 1e-6 or other.intersection(inside).area <= 1e-6
        for other, lo, hi in plan.occupied[w.room]
    ):
        return
    plan.occupy(w.room, inside, z0, z1)
    (x0, y0, x1, y1) = fp.bounds
    plan.extras.setdefault("make_wall_prim", []).append(
        {"wall": k, "pos": ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2), "size": (x1 - x0, y1 - y0, z1 - z0)}
    )


def emit_wall_prims(draft) -> None:
    """make_wall_prim: the pilasters and beams the plan hook placed, naming their walls."""
    for v in draft.plan.extras.get("make_wall_prim", []):
        (px, py, pz), (sx, sy, sz) = v["pos"], v["size"]
        draft.add(
            "make_wall_prim",
            wall_id=draft.id_of("make_wall", v["wall"]),
            pos_x=rounded(px),
            pos_y=rounded(py),
            pos_z=rounded(pz),
            size_x=rounded(sx),
            size_y=rounded(sy),
            size_z=rounded(sz),
        )


SAMPLER = {"make_wall_prim": Sampler(emit=emit_wall_prims, plan=place_wall_prims)}
