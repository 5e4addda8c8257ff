"""Geometry of make_pillar: a round or square column standing on position_z."""

from __future__ import annotations

from sslang.geometry import Part, box, cylinder


def pillar(e, ctx) -> Part:
    w, h = e["width"], e["height"]
    c = (e["position_x"], e["position_y"], e["position_z"] + h / 2)
    return cylinder(c, w / 2, h) if e["shape"] == "round" else box(c, (w, w, h))


GEOMETRY = {"make_pillar": pillar}
COLOR = {"make_pillar": (180, 170, 160)}
