"""What a scan sees of its ground truth: the walls, doors and windows that points land on.

A walk cut short, or a real recording that skips a room, leaves ground truth that no point
supports. A model trained on such a scene learns to write walls it cannot see, and an evaluation
counts them as misses it could never have found. :func:`coverage` tells which entities of a scene
the cloud supports:

- a **wall** (a floor line a→b and a height; a curved wall's Bezier line is followed) is seen when
  at least ``min_points`` points lie within ``near`` of its face, away from its two ends (whose
  points may be the next wall's);
- an **opening** (a command naming its wall ``wall0_id`` with a centre ``position_x/y`` and a
  ``width``: doors, windows, door states) is seen when that many points lie within 15 cm of its
  wall's line and within half its width plus 30 cm of its centre along it: its jambs, its leaf or
  frame, and the wall around it;
- other commands (object boxes, primitives) are not judged: they are left out of both counts.

Real ASE recordings cover their scene (``sslang scan`` of scene 0 along its real trajectory puts
points on all 8 walls, 3 doors and 4 windows); ``sslang stats`` reports the unseen shares, and
``sslang train --min-seen`` leaves out scenes whose scan sees too little of their ground truth.

>>> import numpy as np
>>> from sslang import load_language
>>> s = load_language().read(
...     "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\\n"
...     "make_wall, id=1, a_x=4.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=3.0, b_z=0.0, height=2.5, thickness=0.0\\n")
>>> xyz = np.c_[np.linspace(0.5, 3.5, 50), np.zeros(50), np.full(50, 1.0)]  # points on wall 0 only
>>> c = coverage(s, xyz)
>>> c.seen, c.total, [e.id for e in c.unseen], round(c.share, 2)
(1, 2, [1], 0.5)
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..mesh.context import is_wall_like
from ..mesh.geometry import cubic_bezier

if TYPE_CHECKING:
    from ..scene import Entity, Scene

__all__ = ["Coverage", "coverage"]

_OPENING_KEYS = ("wall0_id", "position_x", "position_y", "width")


@dataclass(frozen=True)
class Coverage:
    """The judged entities of a scene (walls and openings) and those without points on them."""

    seen: int
    total: int
    unseen: tuple[Entity, ...]

    @property
    def share(self) -> float:
        """The share of judged entities that are seen (1.0 when nothing is judged)."""
        return self.seen / self.total if self.total else 1.0


def _floor_line(e: Entity) -> np.ndarray:
    a = np.array([e["a_x"], e["a_y"]], dtype=float)
    b = np.array([e["b_x"], e["b_y"]], dtype=float)
    if e.decl.param("c1_x") is None:
        return np.stack([a, b])
    c1 = np.array([e["c1_x"], e["c1_y"]], dtype=float)
    c2 = np.array([e["c2_x"], e["c2_y"]], dtype=float)
    return cubic_bezier(a, c1, c2, b, np.linspace(0.0, 1.0, 17)[:, None])


def _polyline_coords(line: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(arc length along the line of each point's nearest spot, unclamped; distance to the line)."""
    best_d = np.full(len(xy), np.inf)
    best_s = np.zeros(len(xy))
    start = 0.0
    for a, b in itertools.pairwise(line):
        d = b - a
        length = float(np.hypot(*d))
        if length < 1e-9:
            continue
        u = d / length
        r = xy - a
        t = r @ u
        off = np.abs(r @ np.array([-u[1], u[0]]))
        tc = np.clip(t, 0.0, length)
        dist = np.hypot(off, t - tc)
        closer = dist < best_d
        best_d[closer] = dist[closer]
        best_s[closer] = start + t[closer]
        start += length
    return best_s, best_d


def coverage(scene: Scene, xyz: np.ndarray, *, near: float = 0.1, min_points: int = 20) -> Coverage:
    """Which walls and openings of ``scene`` the points ``xyz`` ([N, 3], world frame) land on.

    See the module docstring for what counts; ``xyz`` should be the filtered cloud the model sees.
    """
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    xy = xyz[:, :2]
    walls = {}
    judged: list[tuple[Entity, bool]] = []
    for e in scene:
        if not is_wall_like(e):
            continue
        line = _floor_line(e)
        s, d = _polyline_coords(line, xy)
        z0 = min(float(e["a_z"]), float(e["b_z"]))
        z = xyz[:, 2] - z0
        dz = np.maximum(0.0, np.maximum(-z, z - float(e["height"])))
        length = float(np.sum(np.hypot(*np.diff(line, axis=0).T)))
        end = min(near, length / 4)  # a corner's points belong to the wall beside it
        on = (np.hypot(d, dz) < near) & (s >= end) & (s <= length - end)
        walls[e.id] = (line, s, d)
        judged.append((e, int(on.sum()) >= min_points))
    for e in scene:
        if any(e.decl.param(k) is None for k in _OPENING_KEYS):
            continue
        host = walls.get(e["wall0_id"])
        if host is None:  # a broken reference is the reader's to report; here it counts as unseen
            judged.append((e, False))
            continue
        line, s, d = host
        centre = np.array([[e["position_x"], e["position_y"]]], dtype=float)
        sc, _ = _polyline_coords(line, centre)
        near_it = (d < 0.15) & (np.abs(s - sc[0]) < float(e["width"]) / 2 + 0.3)
        judged.append((e, int(near_it.sum()) >= min_points))
    unseen = tuple(e for e, ok in judged if not ok)
    return Coverage(len(judged) - len(unseen), len(judged), unseen)
