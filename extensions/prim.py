"""Geometry of make_prim: an object part, a cuboid or a cylinder posed by extrinsic x-y-z angles.

The parts of a box stand in for the box itself: they are unioned into its node.
"""

from __future__ import annotations

from sslang.mesh.geometry import Part, box, cylinder, euler_matrix
from sslang.synth.draft import rounded


def prim(e, ctx) -> Part | None:
    c = (e["center_x"], e["center_y"], e["center_z"])
    r = euler_matrix(e["angle_x"], e["angle_y"], e["angle_z"])
    sx, sy, sz = e["scale_x"], e["scale_y"], e["scale_z"]
    if e["class"] == "cylinder":
        if abs(sx - sy) > 1e-6:
            ctx.warn(e, f"cylinder with scale_x {sx:g} ≠ scale_y {sy:g}: radius from their mean", "scale_y")
        part = cylinder(c, (sx + sy) / 4, sz, r)
    else:
        part = box(c, (sx, sy, sz), r)
    return part.into("make_bbox", e["bbox_id"], replace=True)


GEOMETRY = {"make_prim": prim}


# -- sampler: tables, chairs and sofas as parts, inside their boxes ------------------------

#: Parts of each decomposed class, in the box's frame (x along its width, +y toward its back,
#: z up from its bottom): (shape, centre, size) with the box's full sizes (w, d, h) given.


#: How far (m) the parts of an object reach into each other, and stay inside each other's
#: faces: touching or flush faces of turned boxes leave slivers in the union.
JOIN = 0.005


def _parts(cls: str, w: float, d: float, h: float, rng) -> list[tuple[str, tuple, tuple]]:
    """(shape, centre, size) of each part, in the box's frame: x along its width, +y toward its back,
    z up from its bottom. Together the parts span the box exactly."""
    j = JOIN
    if cls == "table":
        top = min(0.05, 0.1 * h)
        leg = float(rng.uniform(0.04, 0.07))
        inset = float(rng.uniform(j, 0.06))
        shape = "cylinder" if rng.random() < 0.4 else "cuboid"
        x, y = w / 2 - leg / 2 - inset, d / 2 - leg / 2 - inset
        lh = h - top + j
        out = [("cuboid", (0.0, 0.0, h - top / 2), (w, d, top))]
        return out + [(shape, (sx * x, sy * y, lh / 2), (leg, leg, lh)) for sx in (-1, 1) for sy in (-1, 1)]
    if cls == "chair":
        seat_z = min(float(rng.uniform(0.42, 0.48)), 0.6 * h)
        seat_t, back_t, leg = 0.05, min(0.06, 0.2 * d), 0.04
        back0, lh = seat_z - j, seat_z - seat_t + j
        x = w / 2 - j - leg / 2
        y0, y1 = -d / 2 + j + leg / 2, d / 2 - 2 * j - leg / 2
        out = [
            ("cuboid", (0.0, -j / 2, seat_z - seat_t / 2), (w, d - j, seat_t)),
            ("cuboid", (0.0, d / 2 - back_t / 2, (back0 + h) / 2), (w - 2 * j, back_t, h - back0)),
        ]
        return out + [("cuboid", (sx * x, y, lh / 2), (leg, leg, lh)) for sx in (-1, 1) for y in (y0, y1)]
    if cls == "sofa":
        seat_z = min(float(rng.uniform(0.4, 0.46)), 0.6 * h)
        back_d = min(float(rng.uniform(0.15, 0.25)), 0.3 * d)
        arm_w = min(float(rng.uniform(0.12, 0.2)), 0.15 * w)
        arm_z = float(rng.uniform(seat_z + 0.12, max(seat_z + 0.13, min(0.68, h - 0.05))))
        z0 = seat_z - j
        # arms: from 5 mm behind the front to JOIN into the back; 5 mm in from the sides
        ay0, ay1 = -d / 2 + j, d / 2 - back_d + j
        ax = w / 2 - arm_w / 2 - j
        arm = ((ay0 + ay1) / 2, (z0 + arm_z) / 2), (arm_w, ay1 - ay0, arm_z - z0)
        return [
            ("cuboid", (0.0, -j / 2, seat_z / 2), (w, d - j, seat_z)),
            ("cuboid", (0.0, d / 2 - back_d / 2, (z0 + h) / 2), (w - 4 * j, back_d, h - z0)),
            ("cuboid", (-ax, arm[0][0], arm[0][1]), arm[1]),
            ("cuboid", (ax, arm[0][0], arm[0][1]), arm[1]),
        ]
    return []


def emit_prims(draft) -> None:
    """make_prim: tables (top, four legs), chairs (seat, back, legs), sofas (seat, back, arms)."""
    import math

    for k, it in enumerate(draft.plan.items):
        if it.dropped or it.cls not in ("table", "chair", "sofa"):
            continue
        w, d, h = it.size
        c, s = math.cos(it.yaw), math.sin(it.yaw)
        yaw = (it.yaw + math.pi) % (2 * math.pi) - math.pi
        bottom = it.center[2] - h / 2
        for n, (shape, (lx, ly, lz), (sx, sy, sz)) in enumerate(_parts(it.cls, w, d, h, draft.rng)):
            draft.add(
                "make_prim",
                bbox_id=draft.id_of("make_bbox", k),
                prim_num=n,
                **{"class": shape},
                center_x=rounded(it.center[0] + lx * c - ly * s),
                center_y=rounded(it.center[1] + lx * s + ly * c),
                center_z=rounded(bottom + lz),
                angle_x=0.0,
                angle_y=0.0,
                angle_z=yaw,
                scale_x=rounded(sx),
                scale_y=rounded(sy),
                scale_z=rounded(sz),
            )


SAMPLER = {"make_prim": emit_prims}
