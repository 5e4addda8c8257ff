"""Geometry of make_door with a state: the leaf turned open_degree about its hinge, in or out."""

from __future__ import annotations

from sslang.mesh.architecture import door_with_state
from sslang.mesh.geometry import Part
from sslang.synth.draft import Sampler


def door(e, ctx) -> list[Part]:
    return door_with_state(e, ctx, e["open_degree"], e["hinge_side"], e["open_direction"])


GEOMETRY = {"make_door": door}


# -- sampler: how far each door stands open ------------------------------------------


def choose_states(draft) -> None:
    """Doors on the way between rooms stand open (75-95°, leaving the passage free); doors to
    the outside are shut or ajar. The swing stays inside the space the furnisher kept clear."""
    for o in draft.plan.openings:
        if o.kind != "door":
            continue
        rng = draft.rng
        if o.walls[1] is not None:
            angle = float(rng.uniform(1.3, 1.65))
        else:
            angle = 0.0 if rng.random() < 0.5 else float(rng.uniform(0.3, 1.65))
        o.extra.update(
            open_degree=round(angle, 6),
            hinge_side=str(rng.choice(["left", "right"])),
            open_direction="in" if rng.random() < 0.8 else "out",
        )


def emit_doors(draft) -> None:
    """make_door with its state (the base door sampler's values plus open_degree, hinge_side, open_direction)."""
    from sslang.synth.floorplan import opening_values

    for k, o in enumerate(draft.plan.openings):
        if o.kind == "door":
            draft.add("make_door", k, **opening_values(draft, o), **o.extra)


SAMPLER = {"make_door": Sampler(emit=emit_doors, plan=choose_states)}
