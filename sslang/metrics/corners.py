"""Layout entities as point sets: the planar quads (and a few solids) the layout metric compares.

The paper scores walls, doors and windows as planar quads of four corners. This module turns
entities into those corners, one array per layout class, and defines the same kind of point set
for the extensions:

- ``wall``: a, b at their base and a, b raised by ``height`` (the wall's face).
- ``door`` / ``window``: the opening rectangle in its host wall's plane: centre ± width/2 along
  the direction of wall ``wall0_id``, ± height/2 in z. When that wall is not in the scene the
  nearest wall (2D distance from the centre to the wall segment) hosts it, as Meta's released
  code does; with no wall at all the opening is taken along x.
- ``curved_wall``: the Bezier floor line sampled at 5 evenly spaced parameters, at the base and at
  the top (10 points in curve order). Its points are compared in curve order, forwards or
  backwards (see :mod:`sslang.metrics.layout`), not under any permutation.
- ``wall_prim``: the 8 corners of its axis-aligned cuboid.
- ``pillar``: the 8 corners of its axis-aligned bounding cuboid (``width`` across, ``height``
  tall, standing on ``position_z``); round and square pillars form one class.

>>> from sslang import load_language
>>> scene = load_language().read(
...     "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\\n"
...     "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, position_y=0.0, position_z=1.0, "
...     "width=0.8, height=2.0")
>>> pts = layout_points(scene)
>>> pts["door"].tolist()
[[[0.6, 0.0, 0.0], [1.4, 0.0, 0.0], [1.4, 0.0, 2.0], [0.6, 0.0, 2.0]]]
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..mesh.geometry import cubic_bezier
from ..scene import Entity, Scene

__all__ = ["LAYOUT_CLASSES", "ORDERED_CLASSES", "entity_points", "layout_class", "layout_points"]

#: layout class of each command; classes are scored separately, in this order
LAYOUT_CLASSES: dict[str, str] = {
    "make_wall": "wall",
    "make_door": "door",
    "make_window": "window",
    "make_curved_wall": "curved_wall",
    "make_wall_prim": "wall_prim",
    "make_pillar": "pillar",
}
#: classes whose points are compared in order (forwards or reversed) rather than permuted
ORDERED_CLASSES = frozenset({"curved_wall"})

_CURVE_SAMPLES = np.linspace(0.0, 1.0, 5)
_Z = np.array([0.0, 0.0, 1.0])


def layout_class(command: str) -> str | None:
    """The layout class of a command, or None when the layout metric does not score it.

    >>> layout_class("make_window"), layout_class("make_bbox")
    ('window', None)
    """
    return LAYOUT_CLASSES.get(command)


def layout_points(scene: Scene | Sequence[Entity]) -> dict[str, np.ndarray]:
    """The point sets of every layout entity, by class: arrays of shape (N, K, 3), metres.

    Classes without entities are absent. See the module docstring for the definitions.
    """
    entities = list(scene)
    walls = [e for e in entities if e.command == "make_wall"]
    by_id: dict[object, Entity] = {}
    for w in walls:
        by_id.setdefault(w.id, w)  # the first wall of an id hosts its openings, as before
    out: dict[str, list[np.ndarray]] = {}
    for e in entities:
        cls = LAYOUT_CLASSES.get(e.command)
        if cls is not None:
            out.setdefault(cls, []).append(entity_points(e, walls, by_id))
    return {cls: np.stack(v) for cls, v in out.items()}


def entity_points(
    entity: Entity, walls: Sequence[Entity] = (), by_id: dict[object, Entity] | None = None
) -> np.ndarray:
    """The point set of one layout entity, shape (K, 3); ``walls`` host doors and windows.

    >>> from sslang import load_language
    >>> w = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=2.0, b_y=0.0, "
    ...                          "b_z=0.0, height=3.0, thickness=0.0")[0]
    >>> entity_points(w).tolist()
    [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 0.0, 3.0], [0.0, 0.0, 3.0]]
    """
    p = entity.params
    cmd = entity.command
    if cmd == "make_wall":
        a = np.array([p["a_x"], p["a_y"], p["a_z"]], dtype=float)
        b = np.array([p["b_x"], p["b_y"], p["b_z"]], dtype=float)
        up = _Z * float(p["height"])
        return np.stack([a, b, b + up, a + up])
    if cmd in ("make_door", "make_window"):
        c = np.array([p["position_x"], p["position_y"], p["position_z"]], dtype=float)
        u = _host_direction(c, p["wall0_id"], walls, by_id) * (float(p["width"]) / 2)
        v = _Z * (float(p["height"]) / 2)
        return np.stack([c - u - v, c + u - v, c + u + v, c - u + v])
    if cmd == "make_curved_wall":
        t = _CURVE_SAMPLES[:, None]
        a, c1, c2, b = (np.array([p[f"{k}_x"], p[f"{k}_y"]], dtype=float) for k in ("a", "c1", "c2", "b"))
        xy = cubic_bezier(a, c1, c2, b, t)
        z = (1 - t) * float(p["a_z"]) + t * float(p["b_z"])
        base = np.hstack([xy, z])
        return np.vstack([base, base + _Z * float(p["height"])])
    if cmd == "make_wall_prim":
        centre = np.array([p["pos_x"], p["pos_y"], p["pos_z"]], dtype=float)
        return _cuboid(centre, np.array([p["size_x"], p["size_y"], p["size_z"]], dtype=float))
    if cmd == "make_pillar":
        w, h = float(p["width"]), float(p["height"])
        centre = np.array([p["position_x"], p["position_y"], float(p["position_z"]) + h / 2])
        return _cuboid(centre, np.array([w, w, h]))
    raise ValueError(f"{cmd} is not a layout command (layout classes: {', '.join(LAYOUT_CLASSES)})")


def _cuboid(centre: np.ndarray, size: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)], dtype=float)
    return centre + signs * (size / 2)


def _host_direction(
    centre: np.ndarray, wall_id: object, walls: Sequence[Entity], by_id: dict[object, Entity] | None = None
) -> np.ndarray:
    """Unit xy direction of the opening's wall: wall0_id if present, else the nearest wall."""
    host = by_id.get(wall_id) if by_id is not None else next((w for w in walls if w.id == wall_id), None)
    if host is None and walls:
        host = min(walls, key=lambda w: _segment_distance(centre[:2], w))
    if host is None:
        return np.array([1.0, 0.0, 0.0])
    d = np.array([host["b_x"] - host["a_x"], host["b_y"] - host["a_y"], 0.0], dtype=float)  # type: ignore[operator]
    n = float(np.hypot(d[0], d[1]))
    return d / n if n > 0 else np.array([1.0, 0.0, 0.0])


def _segment_distance(q: np.ndarray, wall: Entity) -> float:
    a = np.array([wall["a_x"], wall["a_y"]], dtype=float)
    ab = np.array([wall["b_x"], wall["b_y"]], dtype=float) - a
    denom = float(ab @ ab)
    t = 0.0 if denom == 0 else min(1.0, max(0.0, float((q - a) @ ab) / denom))
    return float(np.hypot(*(q - a - t * ab)))
