"""The object metric: exact 3D IoU of boxes, matched per class (Hungarian on IoU).

Objects are ``make_bbox`` entities, grouped by their ``class`` label. Object parts
(``make_prim``, the paper's §5 extension) are scored the same way as boxes, grouped by their shape
(``cuboid``, ``cylinder``); a cylinder is scored by its box (its ``scale`` sizes), and tilted parts
by the exact IoU of oriented boxes.

>>> from sslang import load_language
>>> lang = load_language()
>>> b = "make_bbox, id=3000, class=chair, position_x={}, position_y=0.0, position_z=0.5, angle_z=0.0, " \\
...     "scale_x=1.0, scale_y=1.0, scale_z=1.0"
>>> m = match_objects(lang.read(b.format(0.5)), lang.read(b.format(0.0)))["chair"]
>>> round(float(m.values[0]), 4), m.f1(0.25), m.f1(0.5)
(0.3333, 1.0, 0.0)
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from ..scene import Entity
from .boxes import box_iou, iou_matrix, oriented_box_iou, overlap_candidates, rotation_xyz
from .matching import DENSE_PAIRS, ClassMatch, canonical_order, match, match_sparse

Box = tuple[np.ndarray, np.ndarray, np.ndarray]

__all__ = [
    "IOU_THRESHOLDS",
    "bbox_array",
    "group_boxes",
    "group_parts",
    "match_boxes",
    "match_objects",
    "match_parts",
    "part_iou_matrix",
]

#: the paper's IoU thresholds for object F1
IOU_THRESHOLDS: tuple[float, ...] = (0.25, 0.5)

_BOX_KEYS = ("position_x", "position_y", "position_z", "angle_z", "scale_x", "scale_y", "scale_z")
_PART_KEYS = ("center_x", "center_y", "center_z", "angle_x", "angle_y", "angle_z", "scale_x", "scale_y", "scale_z")
_TILT = 1e-9  # below this, a part's x/y angles count as zero and the gravity-aligned IoU applies


def bbox_array(entities: Iterable[Entity]) -> np.ndarray:
    """``make_bbox`` entities as an (N, 7) array ``[cx, cy, cz, yaw, sx, sy, sz]``."""
    rows = [[float(e[k]) for k in _BOX_KEYS] for e in entities]  # type: ignore[arg-type]
    return np.array(rows, dtype=float).reshape(-1, 7)


def group_boxes(entities: Iterable[Entity]) -> dict[str, list[int]]:
    """Indices of the ``make_bbox`` entities of each class, in order of first appearance."""
    out: dict[str, list[int]] = {}
    for i, e in enumerate(entities):
        if e.command == "make_bbox":
            out.setdefault(str(e["class"]), []).append(i)
    return out


def group_parts(entities: Iterable[Entity]) -> dict[str, list[int]]:
    """Indices of the ``make_prim`` entities of each shape."""
    out: dict[str, list[int]] = {}
    for i, e in enumerate(entities):
        if e.command == "make_prim":
            out.setdefault(str(e["class"]), []).append(i)
    return out


def _order(entities: list[Entity]) -> np.ndarray:
    # The geometry decides the order, not the file (ids and labels are left out of the key).
    keys = _PART_KEYS if entities[0].command == "make_prim" else _BOX_KEYS
    return canonical_order(np.array([[float(e[k]) for k in keys] for e in entities]))  # type: ignore[arg-type]


def _match_groups(pred: list[Entity], gt: list[Entity], groups, iou, keep_pairs=None) -> dict[str, ClassMatch]:
    gp, gg = groups(pred), groups(gt)
    out: dict[str, ClassMatch] = {}
    for cls in sorted(gp.keys() | gg.keys()):
        ip, ig = gp.get(cls, []), gg.get(cls, [])
        if ip and ig:
            p, g = [pred[i] for i in ip], [gt[i] for i in ig]
            if len(p) * len(g) > DENSE_PAIRS and groups is group_boxes:
                a, b = bbox_array(p), bbox_array(g)
                rows, cols = overlap_candidates(a, b, tree=True)
                v = np.array([box_iou(a[i], b[j]) for i, j in zip(rows.tolist(), cols.tolist(), strict=True)])
                keep = v > 0
                if keep_pairs is not None:
                    keep_pairs[cls] = (rows[keep], cols[keep], v[keep])
                out[cls] = match_sparse(rows[keep], cols[keep], v[keep], len(p), len(g), higher_is_better=True)
                continue
            out[cls] = match(iou(p, g), len(p), len(g), higher_is_better=True, pred_order=_order(p), gt_order=_order(g))
        else:
            out[cls] = ClassMatch(len(ip), len(ig), higher_is_better=True)
    return out


def match_boxes(pred: Sequence[Box], gt: Sequence[Box]) -> ClassMatch:
    """The Hungarian matching on 3D IoU of two lists of oriented boxes ``(centre, rotation, size)``
    (derived classes, :mod:`sslang.metrics.scoring`); pairs whose bounding spheres are apart are
    never computed (their IoU is 0).

    >>> import numpy as np
    >>> unit = (np.zeros(3), np.eye(3), np.ones(3))
    >>> match_boxes([unit], [unit, (np.full(3, 9.0), np.eye(3), np.ones(3))]).values.tolist()
    [1.0]
    """
    from scipy.spatial import cKDTree

    from .scoring import box_iou_any

    n, m = len(pred), len(gt)
    if not n or not m:
        return ClassMatch(n, m, higher_is_better=True)
    cp = np.array([b[0] for b in pred], dtype=float)
    cg = np.array([b[0] for b in gt], dtype=float)
    rp = np.array([np.linalg.norm(b[2]) / 2 for b in pred])
    rg = np.array([np.linalg.norm(b[2]) / 2 for b in gt])
    near = cKDTree(cg).query_ball_point(cp, r=rp + rg.max())
    rows, cols, vals = [], [], []
    for i, js in enumerate(near):
        for j in js:
            if np.linalg.norm(cp[i] - cg[j]) < rp[i] + rg[j]:
                v = box_iou_any(pred[i], gt[j])
                if v > 0:
                    rows.append(i)
                    cols.append(j)
                    vals.append(v)
    return match_sparse(np.array(rows), np.array(cols), np.array(vals), n, m, higher_is_better=True)


def match_objects(
    pred: Iterable[Entity], gt: Iterable[Entity], *, keep_pairs: dict | None = None
) -> dict[str, ClassMatch]:
    """Per object class present in either scene, the Hungarian matching on 3D IoU.

    A class with more than :data:`~sslang.metrics.matching.DENSE_PAIRS` pairs is matched on its
    overlapping pairs only (every other pair has IoU 0; the total IoU is the dense optimum);
    ``keep_pairs`` then receives, per such class, its (rows, cols, IoUs) of overlapping pairs.
    """
    return _match_groups(
        list(pred), list(gt), group_boxes, lambda p, g: iou_matrix(bbox_array(p), bbox_array(g)), keep_pairs
    )


def match_parts(pred: Iterable[Entity], gt: Iterable[Entity]) -> dict[str, ClassMatch]:
    """Per part shape present in either scene, the Hungarian matching on 3D IoU of the parts' boxes."""
    return _match_groups(list(pred), list(gt), group_parts, part_iou_matrix)


def part_iou_matrix(pred: list[Entity], gt: list[Entity]) -> np.ndarray:
    """IoU of every predicted part with every ground-truth part (``make_prim``)."""
    p = [[float(e[k]) for k in _PART_KEYS] for e in pred]  # type: ignore[arg-type]
    g = [[float(e[k]) for k in _PART_KEYS] for e in gt]  # type: ignore[arg-type]
    out = np.zeros((len(p), len(g)))
    for i, a in enumerate(p):
        for j, b in enumerate(g):
            if max(abs(a[3]), abs(a[4]), abs(b[3]), abs(b[4])) < _TILT:
                out[i, j] = box_iou([*a[:3], a[5], *a[6:]], [*b[:3], b[5], *b[6:]])
            else:
                out[i, j] = oriented_box_iou(a[:3], rotation_xyz(*a[3:6]), a[6:], b[:3], rotation_xyz(*b[3:6]), b[6:])
    return out
