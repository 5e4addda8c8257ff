"""Geometry of make_stairs (a user extension loaded by path): one box per step, from the floor up."""

from __future__ import annotations

import math

from sslang.geometry import Part, box, yaw_matrix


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
