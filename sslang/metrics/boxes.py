"""Exact IoU of oriented boxes.

Objects (``make_bbox``) are gravity-aligned: a yaw about z, so their intersection is the
intersection of two rotated rectangles (convex polygon clipping, Sutherland–Hodgman) times the
overlap of their z extents. Object parts (``make_prim``) may be tilted; their intersection is a
convex polyhedron found as the intersection of the twelve half-spaces of the two boxes (scipy's
Qhull), and its volume taken from its convex hull. Both are exact up to floating point.

A box here is an array ``[cx, cy, cz, yaw, sx, sy, sz]``: centre, yaw (rad), full side lengths.

>>> import math
>>> cube = [0, 0, 0, 0, 1, 1, 1]
>>> round(box_iou(cube, [0, 0, 0, math.pi / 4, 1, 1, 1]), 6) == round(math.sqrt(2) / 2, 6)
True
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "box_iou",
    "iou_matrix",
    "oriented_box_iou",
    "overlap_candidates",
    "polygon_area",
    "rectangle",
    "rotation_xyz",
]


def rectangle(cx: float, cy: float, yaw: float, sx: float, sy: float) -> list[tuple[float, float]]:
    """The four corners of a rotated rectangle, counter-clockwise.

    >>> [(round(x, 6), round(y, 6)) for x, y in rectangle(0, 0, 0, 2, 1)]
    [(-1.0, -0.5), (1.0, -0.5), (1.0, 0.5), (-1.0, 0.5)]
    """
    c, s = math.cos(yaw), math.sin(yaw)
    hx, hy = sx / 2, sy / 2
    return [(cx + c * x - s * y, cy + s * x + c * y) for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]


def polygon_area(poly: Sequence[tuple[float, float]]) -> float:
    """Area of a simple polygon (shoelace), positive when counter-clockwise.

    >>> polygon_area([(0, 0), (2, 0), (2, 1), (0, 1)])
    2.0
    """
    n = len(poly)
    return 0.5 * sum(poly[i][0] * poly[(i + 1) % n][1] - poly[(i + 1) % n][0] * poly[i][1] for i in range(n))


def _clip(subject: list[tuple[float, float]], clipper: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Sutherland–Hodgman: ``subject`` clipped by the convex counter-clockwise ``clipper``."""
    out = subject
    n = len(clipper)
    for i in range(n):
        if not out:
            break
        (ax, ay), (bx, by) = clipper[i], clipper[(i + 1) % n]
        ex, ey = bx - ax, by - ay
        inp, out = out, []
        prev = inp[-1]
        prev_side = ex * (prev[1] - ay) - ey * (prev[0] - ax)
        for cur in inp:
            side = ex * (cur[1] - ay) - ey * (cur[0] - ax)
            if side >= 0:
                if prev_side < 0:
                    out.append(_cross(prev, cur, prev_side, side))
                out.append(cur)
            elif prev_side >= 0:
                out.append(_cross(prev, cur, prev_side, side))
            prev, prev_side = cur, side
    return out


def _cross(p: tuple[float, float], q: tuple[float, float], sp: float, sq: float) -> tuple[float, float]:
    t = sp / (sp - sq)
    return (p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]))


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """3D IoU of two gravity-aligned boxes ``[cx, cy, cz, yaw, sx, sy, sz]``.

    >>> box_iou([0, 0, 0, 0, 2, 2, 2], [1, 0, 0, 0, 2, 2, 2])
    0.3333333333333333
    """
    ax, ay, az, ayaw, asx, asy, asz = map(float, a)
    bx, by, bz, byaw, bsx, bsy, bsz = map(float, b)
    dz = min(az + asz / 2, bz + bsz / 2) - max(az - asz / 2, bz - bsz / 2)
    va, vb = asx * asy * asz, bsx * bsy * bsz
    if dz <= 0 or va <= 0 or vb <= 0:
        return 0.0
    # Disjoint circumcircles: no overlap, no clipping needed (most pairs of a scene).
    if math.hypot(ax - bx, ay - by) >= (math.hypot(asx, asy) + math.hypot(bsx, bsy)) / 2:
        return 0.0
    inter = _clip(rectangle(ax, ay, ayaw, asx, asy), rectangle(bx, by, byaw, bsx, bsy))
    if len(inter) < 3:
        return 0.0
    vi = max(0.0, polygon_area(inter)) * dz
    return min(1.0, vi / (va + vb - vi))


def iou_matrix(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """IoU of every predicted box (N, 7) with every ground-truth box (M, 7): (N, M).

    >>> iou_matrix(np.array([[0, 0, 0, 0, 1, 1, 1.0]]), np.array([[0, 0, 0, 0, 1, 1, 1.0], [5, 0, 0, 0, 1, 1, 1]]))
    array([[1., 0.]])
    """
    p, g = np.asarray(pred, dtype=float).reshape(-1, 7), np.asarray(gt, dtype=float).reshape(-1, 7)
    out = np.zeros((len(p), len(g)))
    if not len(p) or not len(g):
        return out
    if len(p) * len(g) <= 64:  # a few boxes: box_iou's own early exits beat the vectorized prefilter
        for i, a in enumerate(p.tolist()):
            for j, b in enumerate(g.tolist()):
                out[i, j] = box_iou(a, b)
        return out
    rows, cols = overlap_candidates(p, g)
    pl, gl = p.tolist(), g.tolist()
    for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
        out[i, j] = box_iou(pl[i], gl[j])
    return out


def overlap_candidates(pred: np.ndarray, gt: np.ndarray, *, tree: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs of boxes (N, 7) and (M, 7) whose circumcircles and z extents overlap: every
    other pair has IoU 0 (:func:`box_iou`'s own early exits). ``tree``: find them with a k-d tree
    (for large N·M) instead of a dense test.

    >>> a = np.array([[0, 0, 0, 0, 1, 1, 1.0]])
    >>> overlap_candidates(a, np.array([[5, 0, 0, 0, 1, 1, 1.0], [0.5, 0, 0, 0, 1, 1, 1]]))
    (array([0]), array([1]))
    """
    rp, rg = np.hypot(pred[:, 4], pred[:, 5]) / 2, np.hypot(gt[:, 4], gt[:, 5]) / 2
    if tree:
        import itertools

        from scipy.spatial import cKDTree

        near = cKDTree(gt[:, :2]).query_ball_point(pred[:, :2], r=rp + (rg.max() if len(rg) else 0.0))
        counts = np.fromiter((len(x) for x in near), dtype=np.int64, count=len(pred))
        rows = np.repeat(np.arange(len(pred)), counts)
        cols = np.fromiter(itertools.chain.from_iterable(near), dtype=np.int64, count=int(counts.sum()))
        d = np.hypot(pred[rows, 0] - gt[cols, 0], pred[rows, 1] - gt[cols, 1])
        ok = d < rp[rows] + rg[cols]
        dz = np.minimum(pred[rows, 2] + pred[rows, 6] / 2, gt[cols, 2] + gt[cols, 6] / 2) - np.maximum(
            pred[rows, 2] - pred[rows, 6] / 2, gt[cols, 2] - gt[cols, 6] / 2
        )
        ok &= dz > 0
        return rows[ok], cols[ok]
    d = np.hypot(pred[:, None, 0] - gt[None, :, 0], pred[:, None, 1] - gt[None, :, 1])
    dz = np.minimum(pred[:, None, 2] + pred[:, None, 6] / 2, gt[None, :, 2] + gt[None, :, 6] / 2) - np.maximum(
        pred[:, None, 2] - pred[:, None, 6] / 2, gt[None, :, 2] - gt[None, :, 6] / 2
    )
    return np.nonzero((d < rp[:, None] + rg[None, :]) & (dz > 0))


def rotation_xyz(ax: float, ay: float, az: float) -> np.ndarray:
    """Rotation matrix of extrinsic rotations about x, then y, then z (``Rz @ Ry @ Rx``).

    >>> rotation_xyz(0, 0, math.pi / 2).round(6).tolist()
    [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    """
    cx, sx, cy, sy, cz, sz = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az), math.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def oriented_box_iou(
    centre_a: Sequence[float],
    rot_a: np.ndarray,
    size_a: Sequence[float],
    centre_b: Sequence[float],
    rot_b: np.ndarray,
    size_b: Sequence[float],
) -> float:
    """3D IoU of two arbitrarily rotated boxes (centre, 3×3 rotation, full sizes).

    >>> r = rotation_xyz(math.pi / 4, 0, 0)
    >>> round(oriented_box_iou([0, 0, 0], np.eye(3), [1, 1, 1], [0, 0, 0], r, [1, 1, 1]), 6)
    0.707107
    """
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

    ca, cb = np.asarray(centre_a, dtype=float), np.asarray(centre_b, dtype=float)
    sa, sb = np.asarray(size_a, dtype=float), np.asarray(size_b, dtype=float)
    va, vb = float(np.prod(sa)), float(np.prod(sb))
    if va <= 0 or vb <= 0 or np.linalg.norm(ca - cb) >= (np.linalg.norm(sa) + np.linalg.norm(sb)) / 2:
        return 0.0
    # Half-spaces n·x + d ≤ 0: for each box axis r, r·(x - c) ≤ s/2 and -r·(x - c) ≤ s/2.
    normals, offsets = [], []
    for c, rot, s in ((ca, np.asarray(rot_a, dtype=float), sa), (cb, np.asarray(rot_b, dtype=float), sb)):
        for k in range(3):
            r = rot[:, k]
            normals += [r, -r]
            offsets += [-(r @ c) - s[k] / 2, (r @ c) - s[k] / 2]
    A, d = np.array(normals), np.array(offsets)
    # An interior point: the centre of the largest ball inside both boxes (a small LP).
    res = linprog(
        np.r_[np.zeros(3), -1.0],
        A_ub=np.c_[A, np.ones(len(A))],
        b_ub=-d,
        bounds=[(None, None)] * 3 + [(0, None)],
        method="highs",
    )
    if not res.success or res.x[3] <= 1e-9:
        return 0.0
    try:
        pts = HalfspaceIntersection(np.c_[A, d], res.x[:3]).intersections
        vi = ConvexHull(pts).volume
    except QhullError:
        return 0.0
    return float(min(1.0, vi / (va + vb - vi)))
