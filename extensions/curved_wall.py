"""Geometry of make_curved_wall: the cubic Bezier a→b (controls c1, c2), offset ±thickness/2, extruded."""

from __future__ import annotations

import numpy as np

from sslang.mesh.geometry import Part, cubic_bezier, prism
from sslang.synth.draft import Sampler, rounded

#: Samples along the centreline.
SAMPLES = 48


def centreline(e, samples: int = SAMPLES) -> np.ndarray:
    """Points of the Bezier centreline, (samples, 2)."""
    p = np.array([[e["a_x"], e["a_y"]], [e["c1_x"], e["c1_y"]], [e["c2_x"], e["c2_y"]], [e["b_x"], e["b_y"]]])
    return cubic_bezier(*p, np.linspace(0.0, 1.0, samples)[:, None])


def curved_wall(e, ctx) -> Part | None:
    pts = centreline(e)
    seg = np.diff(pts, axis=0)
    if float(np.sum(np.hypot(seg[:, 0], seg[:, 1]))) < 1e-3:
        ctx.warn(e, "zero-length curved wall; skipped", "b_x")
        return None
    tangent = np.gradient(pts, axis=0)
    norm = np.hypot(tangent[:, 0], tangent[:, 1])[:, None]
    normal = np.c_[-tangent[:, 1], tangent[:, 0]] / np.where(norm > 0, norm, 1.0)
    t = ctx.thickness(e)
    if ctx.options.wall_alignment == "inside":
        # The solid lies away from the room (judged at the chord), the curve itself is the room's face.
        mid = len(pts) // 2
        side = 1.0 if float(np.dot(normal[mid], ctx.outward(e))) >= 0 else -1.0
        outline = np.concatenate([pts, (pts + side * normal * t)[::-1]])
    else:
        outline = np.concatenate([pts + normal * t / 2, (pts - normal * t / 2)[::-1]])
    # prism() orients the outline counter-clockwise; the extrusion uses the non-zero rule,
    # so a curve that overlaps itself still gives one solid.
    return prism(outline, min(e["a_z"], e["b_z"]), e["height"])


GEOMETRY = {"make_curved_wall": curved_wall}
COLOR = {"make_curved_wall": (205, 205, 200)}


# -- sampler: some outside walls bulge outward ---------------------------------------------


def curve_walls(draft) -> None:
    """Turn up to two outside walls without doors or large furniture into outward bulges (their
    windows are left out).

    The bulge (its depth 15-40 % of the wall's length) must keep clear of every other room.
    """
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    plan, rng = draft.plan, draft.rng
    if rng.random() < 0.35:
        return
    # Walls with furniture that matters against them stay straight; pictures, plants and
    # lamps against a wall that curves are left out (with what stands on them).
    heavy = {it.wall for it in plan.items if it.wall is not None and it.priority > 4 and not it.dropped}
    cands = [
        k
        for k, w in enumerate(plan.walls)
        if w.kind == "straight"
        and w.length >= 2.0
        and k not in heavy
        and not any(o.kind == "door" and k in o.walls for o in plan.openings)
        and w.is_exterior(0.0, w.length)
    ]
    rng.shuffle(cands)
    done = 0
    for k in cands:
        if done == 2:
            break
        w = plan.walls[k]
        out = -w.inward
        depth = float(rng.uniform(0.1, 0.3)) * w.length
        c1 = w.a + w.u * (w.length / 4) + out * (depth * 4 / 3)
        c2 = w.a + w.u * (3 * w.length / 4) + out * (depth * 4 / 3)
        e = {"a_x": w.a[0], "a_y": w.a[1], "b_x": w.b[0], "b_y": w.b[1], "c1_x": c1[0], "c1_y": c1[1]}
        e.update(c2_x=c2[0], c2_y=c2[1])
        bulge = Polygon(centreline(e))
        others = unary_union([r.outline for j, r in enumerate(plan.rooms) if j != w.room])
        if bulge.is_valid and (others.is_empty or bulge.distance(others) > 0.3):
            w.kind = "curved"
            # its windows go: a window names a make_wall
            plan.openings[:] = [o for o in plan.openings if k not in o.walls]
            w.taken.clear()
            for j, it in enumerate(plan.items):
                if it.wall == k:
                    it.dropped = True
                    for other in plan.items:
                        if other.support == j:
                            other.dropped = True
            w.controls = ((float(c1[0]), float(c1[1])), (float(c2[0]), float(c2[1])))
            plan.rooms[w.room].outline = plan.rooms[w.room].outline.union(bulge.buffer(0.2))
            done += 1


def emit_curved_walls(draft) -> None:
    """make_curved_wall: the walls the plan hook curved, at the scene's wall height."""
    for k, w in enumerate(draft.plan.walls):
        if w.kind != "curved" or w.controls is None:
            continue
        (c1x, c1y), (c2x, c2y) = w.controls
        draft.add(
            "make_curved_wall",
            k,
            a_x=rounded(w.a[0]),
            a_y=rounded(w.a[1]),
            a_z=0.0,
            b_x=rounded(w.b[0]),
            b_y=rounded(w.b[1]),
            b_z=0.0,
            c1_x=rounded(c1x),
            c1_y=rounded(c1y),
            c2_x=rounded(c2x),
            c2_y=rounded(c2y),
            height=rounded(draft.plan.height),
            thickness=0.0,
        )


SAMPLER = {"make_curved_wall": Sampler(emit=emit_curved_walls, plan=curve_walls)}
