"""Geometry of make_curved_wall: the cubic Bezier a→b (controls c1, c2), offset ±thickness/2, extruded."""

from __future__ import annotations

import numpy as np

from sslang.geometry import Part, prism

#: Samples along the centreline.
SAMPLES = 48


def centreline(e, samples: int = SAMPLES) -> np.ndarray:
    """Points of the Bezier centreline, (samples, 2)."""
    p = np.array([[e["a_x"], e["a_y"]], [e["c1_x"], e["c1_y"]], [e["c2_x"], e["c2_y"]], [e["b_x"], e["b_y"]]])
    t = np.linspace(0.0, 1.0, samples)[:, None]
    return (1 - t) ** 3 * p[0] + 3 * (1 - t) ** 2 * t * p[1] + 3 * (1 - t) * t**2 * p[2] + t**3 * p[3]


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
    outline = np.concatenate([pts + normal * t / 2, (pts - normal * t / 2)[::-1]])
    # prism() orients the outline counter-clockwise; the extrusion uses the non-zero rule,
    # so a curve that overlaps itself still gives one solid.
    return prism(outline, min(e["a_z"], e["b_z"]), e["height"])


GEOMETRY = {"make_curved_wall": curved_wall}
COLOR = {"make_curved_wall": (205, 205, 200)}
