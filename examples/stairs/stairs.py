"""Geometry of make_stairs (a user extension loaded by path): one box per step, from the floor up."""

from __future__ import annotations

import math

from sslang.mesh.geometry import Part, box, yaw_matrix
from sslang.synth.draft import Sampler, rounded


def stairs(e, ctx) -> list[Part]:
    n, run, rise = e["steps"], e["run"] / e["steps"], e["rise"] / e["steps"]
    a = e["angle_z"]
    u = (math.cos(a), math.sin(a))
    parts = []
    for k in range(n):
        d = (k + 0.5) * run  # centre of step k along the flight
        h = (k + 1) * rise  # each step is a solid block down to the floor
        c = (e["position_x"] + u[0] * d, e["position_y"] + u[1] * d, e["position_z"] + h / 2)
        parts.append(box(c, (run, e["width"], h), yaw_matrix(a)))
    return parts


GEOMETRY = {"make_stairs": stairs}


# -- sampler: one flight along a free stretch of a large room, for synthetic data ----------


def place_stairs(draft) -> None:
    """Reserve a footprint for one flight in the first room that has room for it, climbing along
    +x, +y, -x or -y (a quarter turn drawn per scene: which end is the top must be read off the scan)."""
    from shapely.geometry import box as rect

    plan, rng = draft.plan, draft.rng
    run, width = 3.0, 1.0
    turn = int(rng.integers(4))  # 0: +x, 1: +y, 2: -x, 3: -y
    along_x = turn % 2 == 0
    dx, dy = (run, width) if along_x else (width, run)
    for k in rng.permutation(len(plan.rooms)):
        room = plan.rooms[k]
        x0, y0, x1, y1 = room.polygon.buffer(-0.3).bounds
        if x1 - x0 < dx or y1 - y0 < dy:
            continue
        for _try in range(20):
            x = float(rng.uniform(x0, x1 - dx))
            y = float(rng.uniform(y0, y1 - dy))
            footprint = rect(x, y, x + dx, y + dy)
            if room.polygon.contains(footprint) and plan.fits(int(k), footprint, 0.0, plan.height):
                plan.occupy(int(k), footprint, 0.0, plan.height)
                # The flight starts at the middle of its bottom step's outer edge.
                start = {0: (x, y + dy / 2), 1: (x + dx / 2, y), 2: (x + dx, y + dy / 2), 3: (x + dx / 2, y + dy)}
                sx, sy = start[turn]
                plan.extras["make_stairs"] = {"x": sx, "y": sy, "run": run, "width": width, "angle": turn * math.pi / 2}
                return


def emit_stairs(draft) -> None:
    """make_stairs: the flight the plan hook placed, climbing to the ceiling."""
    v = draft.plan.extras.get("make_stairs")
    if v is None:
        return
    height = rounded(draft.plan.height)
    draft.add(
        "make_stairs",
        position_x=rounded(v["x"]),
        position_y=rounded(v["y"]),
        position_z=0.0,
        angle_z=rounded(v["angle"]),
        width=rounded(v["width"]),
        run=rounded(v["run"]),
        rise=height,
        steps=max(2, min(40, round(height / 0.18))),
    )


SAMPLER = {"make_stairs": Sampler(emit=emit_stairs, plan=place_stairs)}
