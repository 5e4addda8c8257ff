"""The layout metric: entity distances between corner sets, matched per class.

Entity distance (paper §5): pair the corners of two entities by Hungarian matching (minimum total
corner distance), then take the largest corner distance of that pairing. For quads (walls, doors,
windows) the assignment is solved exactly by enumerating the 24 corner permutations at once with
numpy, which gives the same optimum as ``scipy.optimize.linear_sum_assignment`` (checked in the
tests) for whole distance matrices without a Python loop; exact ties in the total are broken
towards the smaller maximum. Other point sets use ``linear_sum_assignment`` per pair, except curved
walls, whose sampled points keep their curve order (forwards or backwards).

>>> import numpy as np
>>> quad = np.array([[[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]]], dtype=float)
>>> entity_distances(quad + [0.03, 0, 0], quad[:, ::-1]).round(6).tolist()
[[0.03]]
"""

from __future__ import annotations

import itertools
from itertools import permutations
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..scene import Entity, Scene
from .corners import LAYOUT_CLASSES, ORDERED_CLASSES, layout_points
from .matching import DENSE_PAIRS, TOLERANCE, ClassMatch, canonical_order, match, match_sparse

if TYPE_CHECKING:
    from .scoring import DerivedGeometry

__all__ = ["THRESHOLDS_CM", "entity_distance", "entity_distances", "match_layout", "pair_distances"]

#: the paper's thresholds for average F1, in centimetres
THRESHOLDS_CM: tuple[float, ...] = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 15, 25, 30, 50, 75, 100)

_PERMS4 = np.array(list(permutations(range(4))))  # (24, 4)
_CHUNK = 1 << 22  # elements per block of the (n, m, 24, 4) tensor, to bound memory


def entity_distance(a: np.ndarray, b: np.ndarray, *, ordered: bool = False) -> float:
    """Entity distance of two point sets of shape (K, 3), in their units.

    >>> import numpy as np
    >>> a = np.array([[0, 0, 0], [4, 0, 0], [4, 0, 3], [0, 0, 3]], dtype=float)
    >>> entity_distance(a, a[[1, 0, 3, 2]] + [0, 0.05, 0])
    0.05
    """
    return float(entity_distances(a[None], b[None], ordered=ordered)[0, 0])


def entity_distances(pred: np.ndarray, gt: np.ndarray, *, ordered: bool = False) -> np.ndarray:
    """Entity distance of every prediction (N, K, 3) to every ground truth (M, K, 3): (N, M)."""
    pred = np.asarray(pred, dtype=float)
    gt = np.asarray(gt, dtype=float)
    n, m = len(pred), len(gt)
    if n == 0 or m == 0:
        return np.zeros((n, m))
    if ordered:
        fwd = np.linalg.norm(pred[:, None] - gt[None], axis=-1).max(axis=-1)
        # Points are a base row then a top row, each in curve order: reverse each row.
        half = pred.shape[1] // 2
        rev = np.r_[np.arange(half)[::-1], np.arange(half, 2 * half)[::-1]]
        bwd = np.linalg.norm(pred[:, None] - gt[None][:, :, rev], axis=-1).max(axis=-1)
        return np.minimum(fwd, bwd)
    k = pred.shape[1]
    if k == 4:
        rows = max(1, _CHUNK // (m * 96))
        return np.vstack([_quad_distances(pred[i : i + rows], gt) for i in range(0, n, rows)])
    out = np.empty((n, m))
    for i in range(n):
        d = np.linalg.norm(pred[i][None, :, None] - gt[:, None, :, :], axis=-1)  # (M, K, K)
        for j in range(m):
            r, c = linear_sum_assignment(d[j])
            out[i, j] = d[j][r, c].max()
    return out


def _quad_distances(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(pred[:, None, :, None] - gt[None, :, None, :], axis=-1)  # (n, m, 4 pred, 4 gt)
    per = d[..., np.arange(4), _PERMS4]  # (n, m, 24, 4): corner i of pred against corner perm[i]
    total = per.sum(axis=-1)
    worst = per.max(axis=-1)
    best = total.min(axis=-1, keepdims=True)
    # Among permutations tied on the total (up to rounding), take the smallest maximum.
    tied = total <= best + 1e-12 * np.maximum(1.0, best)
    return np.where(tied, worst, np.inf).min(axis=-1)


def match_layout(
    pred: Scene | list[Entity],
    gt: Scene | list[Entity],
    *,
    pred_extra: DerivedGeometry | None = None,
    gt_extra: DerivedGeometry | None = None,
    cutoff: float = THRESHOLDS_CM[-1] / 100,
) -> dict[str, ClassMatch]:
    """Per layout class present in either scene, the Hungarian matching on entity distance (m).

    ``pred_extra`` / ``gt_extra``: the point sets of derived classes (extension commands, see
    :mod:`sslang.metrics.scoring`). A class with more than
    :data:`~sslang.metrics.matching.DENSE_PAIRS` pairs is matched sparsely: only pairs whose
    centroids are within ``cutoff`` (the largest threshold: the centroid distance is a lower
    bound of the entity distance, so no pair that could pass a threshold is left out), exactly
    (:func:`~sslang.metrics.matching.match_sparse`).

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> w = "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x={}, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0"
    >>> m = match_layout(lang.read(w.format(4.03)), lang.read(w.format(4.0)))["wall"]
    >>> round(float(m.values[0]), 4), m.f1(0.05), m.f1(0.02)
    (0.03, 1.0, 0.0)
    """
    p, g = layout_points(pred), layout_points(gt)
    ordered = set(ORDERED_CLASSES)
    for extra, side in ((pred_extra, p), (gt_extra, g)):
        if extra is not None:
            side.update(extra.layout)
            ordered |= extra.ordered
    out: dict[str, ClassMatch] = {}
    for cls in sorted(p.keys() | g.keys(), key=_class_order):
        pp, gg = p.get(cls), g.get(cls)
        n, m = (0 if pp is None else len(pp)), (0 if gg is None else len(gg))
        if n and m:
            if pp.shape[1] != gg.shape[1]:  # type: ignore[union-attr]
                raise ValueError(f"class {cls}: predictions have {pp.shape[1]} points, ground truth {gg.shape[1]}")  # type: ignore[union-attr]
            if n * m <= DENSE_PAIRS:
                d = entity_distances(pp, gg, ordered=cls in ordered)  # type: ignore[arg-type]
                out[cls] = match(d, n, m, pred_order=_order(pp), gt_order=_order(gg))  # type: ignore[arg-type]
            else:
                out[cls] = _sparse(pp, gg, cls in ordered, cutoff)  # type: ignore[arg-type]
        else:
            out[cls] = ClassMatch(n, m)
    return out


def _sparse(pp: np.ndarray, gg: np.ndarray, ordered: bool, cutoff: float) -> ClassMatch:
    from scipy.spatial import cKDTree

    n, m = len(pp), len(gg)
    near = cKDTree(gg.mean(axis=1)).query_ball_point(pp.mean(axis=1), r=cutoff + TOLERANCE)
    counts = np.fromiter((len(x) for x in near), dtype=np.int64, count=n)
    rows = np.repeat(np.arange(n), counts)
    cols = np.fromiter(itertools.chain.from_iterable(near), dtype=np.int64, count=int(counts.sum()))
    d = pair_distances(pp[rows], gg[cols], ordered=ordered)
    keep = d <= cutoff + TOLERANCE
    return match_sparse(rows[keep], cols[keep], d[keep], n, m)


def pair_distances(a: np.ndarray, b: np.ndarray, *, ordered: bool = False) -> np.ndarray:
    """Entity distance of each pair ``a[i]``, ``b[i]`` (both (P, K, 3)): shape (P,).

    >>> import numpy as np
    >>> q = np.array([[[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]]], dtype=float)
    >>> pair_distances(q, q[:, ::-1] + 0.5).tolist() == entity_distances(q, q[:, ::-1] + 0.5)[0].tolist()
    True
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(a) == 0:
        return np.zeros(0)
    if ordered:
        half = a.shape[1] // 2
        rev = np.r_[np.arange(half)[::-1], np.arange(half, 2 * half)[::-1]]
        fwd = np.linalg.norm(a - b, axis=-1).max(axis=-1)
        bwd = np.linalg.norm(a - b[:, rev], axis=-1).max(axis=-1)
        return np.minimum(fwd, bwd)
    if a.shape[1] == 4:
        rows = max(1, _CHUNK // 96)
        out = []
        for i in range(0, len(a), rows):
            d = np.linalg.norm(a[i : i + rows, :, None] - b[i : i + rows, None, :], axis=-1)  # (P, 4, 4)
            per = d[:, np.arange(4), _PERMS4]  # (P, 24, 4)
            total, worst = per.sum(axis=-1), per.max(axis=-1)
            best = total.min(axis=-1, keepdims=True)
            tied = total <= best + 1e-12 * np.maximum(1.0, best)
            out.append(np.where(tied, worst, np.inf).min(axis=-1))
        return np.concatenate(out)
    out = np.empty(len(a))
    for i in range(len(a)):
        d = np.linalg.norm(a[i][:, None] - b[i][None], axis=-1)
        r, c = linear_sum_assignment(d)
        out[i] = d[r, c].max()
    return out


def _order(points: np.ndarray) -> np.ndarray:
    # A key that ignores the order of an entity's own corners: its corners, sorted.
    return canonical_order(np.array([sorted(map(tuple, e)) for e in points.tolist()]))


def _class_order(cls: str) -> tuple[int, str]:
    order = list(LAYOUT_CLASSES.values())
    return (order.index(cls) if cls in order else len(order), cls)
