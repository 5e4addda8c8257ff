"""Property: random valid scenes of every command compile to watertight meshes.

Entities come from a strategy derived from the declarations (each Param's type:
Real min/max/resolution, Integer min/max, Enum values, Ref command/none,
Ident first), with the geometry kept sane: walls > 0.3 m long, openings on
their walls, sizes well above zero.
"""

from __future__ import annotations

import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import sslang
from sslang.mesh.compiler import compile_scene
from sslang.values import Enum, Ident, Integer, Label, Real, Ref

LANG = sslang.load_language(["prim", "curved_wall", "wall_prim", "door_state", "pillar"])

#: Sane ranges by key (m or rad); everything else follows its declared type.
SANE = {
    "height": (0.5, 3.5),
    "thickness": (0.0, 0.4),
    "width": (0.3, 1.2),
    "scale": (0.1, 2.0),
    "size": (0.1, 1.0),
    "angle": (-3.14, 3.14),
    "open_degree": (0.0, 3.14),
}


def _value(p, draw, n_walls: int, n_boxes: int):
    t = p.type
    if isinstance(t, Ident):
        return None  # set by the caller
    if isinstance(t, Ref):
        count = n_walls if t.command == "make_wall" else n_boxes
        first = LANG.command(t.command).ident.type.first  # type: ignore[union-attr]
        return first + draw(st.integers(0, count - 1))
    if isinstance(t, Enum):
        return draw(st.sampled_from(t.values))
    if isinstance(t, Label):
        return draw(st.sampled_from(t.vocabulary))
    if isinstance(t, Integer):
        return draw(st.integers(t.min, t.max))
    if isinstance(t, Real):
        lo, hi = next((v for k, v in SANE.items() if p.key.startswith(k)), (max(t.min, -5.0), min(t.max, 5.0)))
        lo, hi = max(lo, t.min), min(hi, t.max)
        steps = int((hi - lo) / t.resolution)
        return round(lo + t.resolution * draw(st.integers(0, steps)), 6)
    raise AssertionError(f"no strategy for {t}")


@st.composite
def scenes(draw):
    n_walls = draw(st.integers(1, 4))
    n_boxes = draw(st.integers(1, 3))
    entities = []
    walls = []
    for i in range(n_walls):
        x, y = draw(st.integers(-40, 40)) / 10, draw(st.integers(-40, 40)) / 10
        length = draw(st.integers(4, 60)) / 10  # > 0.3 m
        axis = draw(st.booleans())
        bx, by = (x + length, y) if axis else (x, y + length)
        walls.append((x, y, bx, by))
        entities.append(
            sslang.Entity.make(
                LANG,
                "make_wall",
                id=i,
                a_x=x,
                a_y=y,
                a_z=0.0,
                b_x=bx,
                b_y=by,
                b_z=0.0,
                height=draw(st.sampled_from([2.4, 2.7, 3.0])),
                thickness=draw(st.sampled_from([0.0, 0.1, 0.25])),
            )
        )
    counters = {}
    for name, decl in LANG.commands.items():
        if name == "make_wall":
            continue
        for _ in range(draw(st.integers(1, 2)) if name != "make_bbox" else n_boxes):
            values = {p.key: _value(p, draw, n_walls, n_boxes) for p in decl.params}
            if decl.ident is not None:
                k = counters.get(name, 0)
                counters[name] = k + 1
                values[decl.ident.key] = decl.ident.type.first + k
            if name in ("make_door", "make_window"):
                w = values["wall0_id"]
                ax, ay, bx, by = walls[w]
                s = draw(st.floats(0.3, 0.7))
                values.update(
                    wall1_id=-1,
                    position_x=ax + s * (bx - ax),
                    position_y=ay + s * (by - ay),
                    width=min(values["width"], 0.5 * max(abs(bx - ax), abs(by - ay))),
                    position_z=1.0,
                    height=1.2,
                )
            entities.append(sslang.Entity(decl, [values[p.key] for p in decl.params]))
    return sslang.Scene(entities, LANG, filename="random.ssl")


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_random_scenes_compile_to_watertight_meshes(scene):
    model = compile_scene(scene)
    assert model.nodes
    walls = [e for e in scene if e.command == "make_wall"]
    assert sum(1 for n in model.nodes if n.startswith("wall_")) >= 1 or len(walls) == 0
    for node in model.nodes.values():
        m = trimesh.Trimesh(node.vertices, node.faces, process=True)
        assert m.is_watertight and m.is_winding_consistent and m.volume > 0, node.name
    union = model.mesh()
    assert union.is_watertight
