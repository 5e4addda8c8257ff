"""Geometry of make_pillar: a round or square column standing on position_z."""

from __future__ import annotations

from sslang.mesh.geometry import Part, box, cylinder
from sslang.synth.draft import Sampler, rounded


def pillar(e, ctx) -> Part:
    w, h = e["width"], e["height"]
    c = (e["position_x"], e["position_y"], e["position_z"] + h / 2)
    return cylinder(c, w / 2, h) if e["shape"] == "round" else box(c, (w, w, h))


GEOMETRY = {"make_pillar": pillar}
COLOR = {"make_pillar": (180, 170, 160)}


# -- sampler: columns standing free in large rooms ----------------------------------------


def place_pillars(draft) -> None:
    """One or two columns in rooms wide enough to walk around them, clear of all furniture."""
    from shapely.geometry import Point
    from shapely.geometry import box as rect

    plan, rng = draft.plan, draft.rng
    for k, room in enumerate(plan.rooms):
        core = room.polygon.buffer(-1.4)
        if core.is_empty or rng.random() > 0.4:
            continue
        x0, y0, x1, y1 = core.bounds
        for _ in range(int(rng.integers(1, 3))):
            for _try in range(10):
                p = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
                if not core.contains(Point(p)):
                    continue
                w = float(rng.uniform(0.25, 0.5))
                shape = "round" if rng.random() < 0.5 else "square"
                fp = (
                    Point(p).buffer(w / 2)
                    if shape == "round"
                    else rect(p[0] - w / 2, p[1] - w / 2, p[0] + w / 2, p[1] + w / 2)
                )
                if plan.fits(k, fp.buffer(0.05), 0.0, plan.height):
                    plan.occupy(k, fp, 0.0, plan.height)
                    plan.extras.setdefault("make_pillar", []).append(
                        {"shape": shape, "position_x": p[0], "position_y": p[1], "width": w}
                    )
                    break


def emit_pillars(draft) -> None:
    """make_pillar: the columns the plan hook placed, floor to ceiling."""
    for v in draft.plan.extras.get("make_pillar", []):
        draft.add(
            "make_pillar",
            shape=v["shape"],
            position_x=rounded(v["position_x"]),
            position_y=rounded(v["position_y"]),
            position_z=0.0,
            width=rounded(v["width"]),
            height=rounded(draft.plan.height),
        )


SAMPLER = {"make_pillar": Sampler(emit=emit_pillars, plan=place_pillars)}
