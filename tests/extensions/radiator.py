"""Geometry, colours and samplers of the test-only extension radiator.lark."""

from __future__ import annotations

import math

from radiator_shapes import leg_offsets  # a helper file beside this one

from sslang.mesh.geometry import Part, box, cylinder, yaw_matrix
from sslang.synth.draft import Sampler, rounded


def radiator(e, ctx) -> list[Part]:
    """A slab standing off its wall's face, ``depth`` deep; columns are split into fins."""
    wall = ctx.entity("make_wall", e["wall_id"])
    yaw = 0.0
    if wall is not None:
        f = ctx.wall_frame(wall)
        yaw = math.atan2(f.u[1], f.u[0])
    c = (e["position_x"], e["position_y"], e["position_z"])
    if e["style"] == "panel":
        return [box(c, (e["width"], e["depth"], e["height"]), yaw_matrix(yaw))]
    n = max(2, int(e["width"] / 0.08))
    fin = e["width"] / n
    u = (math.cos(yaw), math.sin(yaw))
    parts = []
    for k in range(n):
        s = (k + 0.5) * fin - e["width"] / 2
        parts.append(
            box((c[0] + u[0] * s, c[1] + u[1] * s, c[2]), (fin * 0.7, e["depth"], e["height"]), yaw_matrix(yaw))
        )
    return parts


def desk(e, ctx) -> list[Part]:
    """A top on ``legs`` round legs, with a drawer box under the top when ``drawer``."""
    r = yaw_matrix(e["angle_z"])
    x, y, z = e["position_x"], e["position_y"], e["position_z"]
    h, top = e["height"], e["top"]
    ca, sa = math.cos(e["angle_z"]), math.sin(e["angle_z"])
    parts = [box((x, y, z + h - top / 2), (e["width"], e["depth"], top), r)]
    for lx, ly in leg_offsets(e["legs"], e["width"], e["depth"]):
        parts.append(
            cylinder((x + ca * lx - sa * ly, y + sa * lx + ca * ly, z + (h - top) / 2 + 0.001), 0.025, h - top + 0.002)
        )
    if e["drawer"]:
        parts.append(box((x, y, z + h - top - 0.06), (e["width"] * 0.4, e["depth"] * 0.8, 0.12), r))
    return parts


GEOMETRY = {"make_radiator": radiator, "make_desk": desk}
COLOR = {"make_radiator": (200, 40, 40), "make_desk": (120, 80, 40)}


# -- samplers: a radiator under a window, or on the longest wall; a desk in the first room ----


def emit_radiators(draft) -> None:
    """make_radiator: one per room, 0.05 m off the room side of its longest wall, centred."""
    plan = draft.plan
    for room in plan.rooms:
        if not room.walls:
            continue
        k = max(room.walls, key=lambda i: plan.walls[i].length)
        w = plan.walls[k]
        if w.length < 1.2:
            continue
        centre = w.point(w.length / 2) + w.inward * 0.1
        draft.add(
            "make_radiator",
            wall_id=draft.id_of("make_wall", k),
            style="panel" if draft.rng.random() < 0.5 else "column",
            position_x=rounded(centre[0]),
            position_y=rounded(centre[1]),
            position_z=0.45,
            width=0.8,
            height=0.5,
        )


def place_desk(draft) -> None:
    """Reserve a free square in the middle of the first room big enough for a desk."""
    from shapely.geometry import box as rect

    plan = draft.plan
    for k, room in enumerate(plan.rooms):
        x, y = room.polygon.centroid.x, room.polygon.centroid.y
        fp = rect(x - 0.6, y - 0.4, x + 0.6, y + 0.4)
        if plan.fits(k, fp, 0.0, 0.8):
            plan.occupy(k, fp, 0.0, 0.8)
            plan.extras["make_desk"] = [{"x": x, "y": y}]
            return


def emit_desk(draft) -> None:
    """make_desk: the desk the plan hook placed."""
    for v in draft.plan.extras.get("make_desk", []):
        draft.add(
            "make_desk",
            position_x=rounded(v["x"]),
            position_y=rounded(v["y"]),
            position_z=0.0,
            angle_z=0.0,
            width=1.2,
            depth=0.7,
            height=0.75,
            legs=int(draft.rng.integers(3, 7)),
            drawer=bool(draft.rng.random() < 0.5),
        )


SAMPLER = {"make_radiator": emit_radiators, "make_desk": Sampler(emit=emit_desk, plan=place_desk)}
