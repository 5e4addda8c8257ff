"""Geometry of make_prim: an object part, a cuboid or a cylinder posed by extrinsic x-y-z angles.

The parts of a box stand in for the box itself: they are unioned into its node.
"""

from __future__ import annotations

from sslang.geometry import Part, box, cylinder, euler_matrix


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
