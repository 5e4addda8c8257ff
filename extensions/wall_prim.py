"""Geometry of make_wall_prim: an axis-aligned cuboid unioned with its wall (pilaster, beam, ...)."""

from __future__ import annotations

from sslang.geometry import Part, box


def wall_prim(e, ctx) -> Part:
    c = (e["pos_x"], e["pos_y"], e["pos_z"])
    return box(c, (e["size_x"], e["size_y"], e["size_z"])).into("make_wall", e["wall_id"])


GEOMETRY = {"make_wall_prim": wall_prim}
