"""Geometry of make_door with a state: the leaf turned open_degree about its hinge, in or out."""

from __future__ import annotations

from sslang.architecture import door_with_state
from sslang.geometry import Part


def door(e, ctx) -> list[Part]:
    return door_with_state(e, ctx, e["open_degree"], e["hinge_side"], e["open_direction"])


GEOMETRY = {"make_door": door}
