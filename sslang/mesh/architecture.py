"""Geometry of the base commands: walls, doors, windows and object boxes.

Each function turns one entity into :class:`~sslang.mesh.geometry.Part` objects;
``GEOMETRY`` is the dispatch table the compiler reads (extensions declare theirs
the same way, in the module beside their ``.lark``).

>>> from sslang import load_language
>>> from sslang.mesh.compiler import CompileOptions, Context
>>> scene = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
...                              "b_z=0.0, height=2.5, thickness=0.0")
>>> [p.size for p in wall(scene[0], Context(scene, CompileOptions()))]
[(4.0, 0.1, 2.5)]
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .geometry import Part, box, frame_matrix, yaw_matrix

if TYPE_CHECKING:
    from ..scene import Entity
    from .context import Context

__all__ = ["COLOR", "GEOMETRY", "bbox", "door", "opening", "wall", "window"]

#: Walls shorter than this (m) are degenerate.
MIN_WALL = 1e-3
#: How far (m) an opening's centre may sit off its host wall's faces before a warning.
OFF_WALL = 0.3


def wall(e: Entity, ctx: Context) -> list[Part]:
    """A box on the floor line a→b; ends that meet another wall grow by thickness/2 so corners close."""
    f = ctx.wall_frame(e)
    if not all(map(math.isfinite, (*f.a, *f.b, f.z0, f.height, f.thickness))):
        ctx.warn(e, "a coordinate is not a finite number; skipped")
        return []
    if not f.length > MIN_WALL:
        ctx.warn(e, f"zero-length wall ({f.length:.3g} m); skipped", "b_x")
        return []
    if not f.height > 0:
        ctx.warn(e, "zero-height wall; skipped", "height")
        return []
    # Plain floats, not 2-vectors: the same IEEE operations, without numpy's per-call cost.
    (ax, ay), (bx, by) = f.a.tolist(), f.b.tolist()
    inside = ctx.options.wall_alignment == "inside"
    # Centred walls grow by half their thickness at a joint; inside-aligned ones by all of it,
    # which also closes the outer corner where two of them meet.
    grow = f.thickness if inside else f.thickness / 2
    ext_a = grow if ctx.joint_count(ax, ay) > 1 else 0.0
    ext_b = grow if ctx.joint_count(bx, by) > 1 else 0.0
    # Order the ends so a wall written b→a is the same part (duplicates then merge).
    if (bx, by) < (ax, ay):
        ax, ay, bx, by, ext_a, ext_b = bx, by, ax, ay, ext_b, ext_a
    ux, uy = (bx - ax) / f.length, (by - ay) / f.length
    mx, my = ((ax - ux * ext_a) + (bx + ux * ext_b)) / 2, ((ay - uy * ext_a) + (by + uy * ext_b)) / 2
    if inside:
        out = ctx.outward(e)
        mx, my = mx + float(out[0]) * (f.thickness / 2), my + float(out[1]) * (f.thickness / 2)
    size = (f.length + ext_a + ext_b, f.thickness, f.height)
    return [box((mx, my, f.z0 + f.height / 2), size, frame_matrix((ux, uy)))]


def opening(e: Entity, ctx: Context, kind: str) -> tuple[list[Part], dict | None]:
    """Cutters through every host wall of a door or window, and the frame of its filling.

    Returns the cutters and a dict describing the opening (centre, wall direction
    ``u``, width, z range, first host wall), or None when
    there is nothing to cut.
    """
    w, h = float(e["width"]), float(e["height"])
    if not (w > 0 and h > 0):
        ctx.warn(e, f"zero-size {kind} ({w:g} × {h:g} m); skipped", "width")
        return [], None
    none = e.decl.param("wall1_id").type.none  # type: ignore[union-attr]
    ids = [int(e["wall0_id"])] + ([int(e["wall1_id"])] if e["wall1_id"] != none else [])
    ids = list(dict.fromkeys(ids))  # released models write wall0_id == wall1_id
    p = np.array([e["position_x"], e["position_y"]], dtype=float)
    zc = float(e["position_z"])
    margin = ctx.options.cutter_margin
    # An inside-aligned wall lies on one side of its line: the cutter reaches through either side.
    reach = 2 if ctx.options.wall_alignment == "inside" else 1
    cutters: list[Part] = []
    frame = None
    for wid in ids:
        host = ctx.entity("make_wall", wid)
        key = "wall0_id" if wid == int(e["wall0_id"]) else "wall1_id"
        if host is None:
            ctx.warn(e, f"its host wall {wid} is not in the scene; not cut", key)
            continue
        f = ctx.wall_frame(host)
        if not f.length > MIN_WALL:
            # The wall itself is skipped with its own warning; the opening must be named too.
            ctx.warn(e, f"its host wall {wid} is zero-length ({f.length:.3g} m); nothing to cut", key)
            continue
        pa = p - f.a
        s = float(np.dot(pa, f.u))
        d = float(np.dot(pa, f.n))
        frame = frame or f
        if abs(d) > f.thickness / 2 + OFF_WALL:
            ctx.warn(e, f"is {abs(d):.2f} m off its wall {wid}; not cut", "position_x")
            continue
        if s + w / 2 < 0 or s - w / 2 > f.length:
            ctx.warn(e, f"lies beyond the end of wall {wid}; not cut", "position_x")
            continue
        bot, top = zc - h / 2, zc + h / 2
        if bot >= f.z0 + f.height or top <= f.z0:
            ctx.warn(e, f"is above or below wall {wid}; not cut", "position_z")
            continue
        # An opening reaching the floor or the top of the wall goes right through it:
        # cutter faces are never left coplanar with wall faces.
        if bot <= f.z0 + 0.01:
            bot = f.z0 - margin
        if top >= f.z0 + f.height - 0.01:
            top = f.z0 + f.height + margin
        (ax, ay), (ux, uy) = f.a.tolist(), f.u.tolist()
        centre = (ax + ux * s, ay + uy * s, (bot + top) / 2)
        size = (w, reach * f.thickness + 2 * margin, top - bot)
        cutters.append(box(centre, size, frame_matrix((ux, uy))).cut_from("make_wall", wid))
    if frame is None:
        return cutters, None
    info = {
        "center": p,
        "u": frame.u,
        "n": frame.n,
        "width": w,
        "z0": zc - h / 2,
        "z1": zc + h / 2,
        "wall": ctx.entity("make_wall", ids[0]),
    }
    return cutters, info


def _slab(info: dict, thickness: float, shrink: float) -> Part:
    c, u = info["center"], info["u"]
    w = info["width"] - 2 * shrink
    z0, z1 = info["z0"] + shrink, info["z1"] - shrink
    return box((c[0], c[1], (z0 + z1) / 2), (w, thickness, z1 - z0), frame_matrix(u))


def door_leaf(e: Entity, ctx: Context, info: dict, angle: float, hinge: str, direction: str) -> Part:
    """The leaf of a door, turned ``angle`` radians about its hinge, toward (in) or away from (out) the room.

    ``hinge`` is the side of the hinge as seen from inside the room looking at the door.
    """
    t = ctx.options.leaf_thickness
    gap = 0.005  # m between the leaf and the jambs, so the two never share a face
    # 2-vectors as float pairs: the same IEEE operations as numpy's, without its per-call cost.
    cx, cy = (float(v) for v in info["center"])
    room = ctx.room_side(info["wall"]) if info["wall"] is not None else info["n"]
    rx, ry = float(room[0]), float(room[1])
    ox, oy = -rx, -ry  # outward
    sx, sy = (-oy, ox) if hinge == "left" else (oy, -ox)  # facing outward from inside, left is +90°
    wx, wy = (rx, ry) if direction == "in" else (-rx, -ry)  # the swing
    w = info["width"] - 2 * gap
    hx, hy = cx + sx * (w / 2), cy + sy * (w / 2)  # the hinge
    kx, ky = -sx, -sy  # closed: from the hinge toward the far jamb
    cos, sin = math.cos(angle), math.sin(angle)
    ax, ay = kx * cos + wx * sin, ky * cos + wy * sin  # along the leaf
    z0, z1 = info["z0"] + gap, info["z1"] - gap
    centre = (hx + ax * (w / 2), hy + ay * (w / 2), (z0 + z1) / 2)
    return box(centre, (w, t, z1 - z0), frame_matrix((ax, ay))).tagged("leaf")


def door(e: Entity, ctx: Context) -> list[Part]:
    """Cut through the host wall(s); a closed leaf in the opening (``door_leaves``)."""
    return door_with_state(e, ctx, 0.0, "left", "in")


def door_with_state(e: Entity, ctx: Context, angle: float, hinge: str, direction: str) -> list[Part]:
    """A door whose leaf is open by ``angle`` (used by the door_state extension)."""
    cutters, info = opening(e, ctx, "door")
    parts = list(cutters)
    if info is not None and ctx.options.door_leaves:
        parts.append(door_leaf(e, ctx, info, angle, hinge, direction))
    return parts


def window(e: Entity, ctx: Context) -> list[Part]:
    """Cut through the host wall(s); a pane in the opening (``window_panes``)."""
    cutters, info = opening(e, ctx, "window")
    parts = list(cutters)
    if info is not None and ctx.options.window_panes:
        parts.append(_slab(info, ctx.options.pane_thickness, 0.005).tagged("pane"))
    return parts


def bbox(e: Entity, ctx: Context) -> list[Part]:
    """A solid box centred on its position, turned by angle_z; twelve bars with ``bbox_style="wireframe"``."""
    style = ctx.options.bbox_style
    if style == "none":
        return []
    c = (float(e["position_x"]), float(e["position_y"]), float(e["position_z"]))
    size = (float(e["scale_x"]), float(e["scale_y"]), float(e["scale_z"]))
    r = yaw_matrix(float(e["angle_z"]))
    if min(size) <= 0:
        ctx.warn(e, f"zero-size box ({size[0]:g} × {size[1]:g} × {size[2]:g} m); skipped", "scale_x")
        return []
    if style == "solid":
        return [box(c, size, r)]
    return wire_box(c, size, r, min(ctx.options.wire_width, min(size) / 3))


def wire_box(
    center: tuple[float, float, float], size: tuple[float, float, float], rotation: object, bar: float
) -> list[Part]:
    """The twelve edges of a box as bars of square section ``bar`` (overlapping at the corners)."""
    rm = np.asarray(rotation, dtype=float)
    c = np.asarray(center)
    half = np.asarray(size) / 2
    parts = []
    for axis in range(3):
        others = [k for k in range(3) if k != axis]
        for s1 in (-1, 1):
            for s2 in (-1, 1):
                local = np.zeros(3)
                local[others[0]] = s1 * (half[others[0]] - bar / 2)
                local[others[1]] = s2 * (half[others[1]] - bar / 2)
                dims = [bar, bar, bar]
                dims[axis] = size[axis]
                parts.append(box(c + rm @ local, dims, rotation).tagged("frame"))
    return parts


GEOMETRY = {"make_wall": wall, "make_door": door, "make_window": window, "make_bbox": bbox}

#: Node colours (RGB or RGBA, 0-255) by command; classed objects are coloured by class.
COLOR = {"make_wall": (205, 205, 200), "make_door": (150, 100, 60), "make_window": (120, 180, 230, 140)}
