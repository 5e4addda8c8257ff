"""Average precision, for predictions that carry confidences.

The paper reports F1 because SceneScript had no per-entity confidence; sslang's decoder gives
one, so AP becomes possible. Definitions used here:

- Hits: within each scene and class, predictions are taken in decreasing confidence and each is
  matched to the unmatched ground-truth box of highest IoU; it is a hit when that IoU reaches the
  threshold (the PASCAL VOC / ScanNet rule; F1 keeps the paper's Hungarian matching).
- Ranking: all predictions of a class, across scenes, by decreasing confidence (ties keep their
  input order).
- AP: non-interpolated, AP = Σ_k P(k)·ΔR(k), the mean of the precision at every hit over the
  number of ground-truth boxes. ``interpolated=True`` gives all-point interpolated AP (precision
  replaced by its running maximum from the right, as VOC 2010+ and COCO do).

The paper's toy example (reference §4): three ground-truth boxes in each of two scenes, six
detections. Ranked across scenes by confidence the hits are 1,1,1,0,0,0; ranked only within
scenes (scene A, then scene B) they are 1,0,0,1,1,0. F1 is 0.5 either way.

>>> average_precision([6, 5, 4, 3, 2, 1], [1, 1, 1, 0, 0, 0], 6)
0.5
>>> round(average_precision([6, 5, 4, 3, 2, 1], [1, 0, 0, 1, 1, 0], 6), 4)
0.35
>>> round(average_precision([6, 5, 4, 3, 2, 1], [1, 0, 0, 1, 1, 0], 6, interpolated=True), 4)
0.3667
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .matching import TOLERANCE

__all__ = ["average_precision", "greedy_hits", "greedy_hits_sparse"]


def greedy_hits(iou: np.ndarray, confidences: Sequence[float], thresholds: Sequence[float]) -> np.ndarray:
    """Hit flags (N, T) of N predictions against M ground truths at each IoU threshold.

    >>> import numpy as np
    >>> greedy_hits(np.array([[0.6], [0.9]]), [0.2, 0.8], [0.5]).tolist()
    [[False], [True]]
    """
    iou = np.asarray(iou, dtype=float).reshape(len(confidences), -1)
    order = np.argsort(-np.asarray(confidences, dtype=float), kind="stable")
    hits = np.zeros((len(confidences), len(thresholds)), dtype=bool)
    for t, thr in enumerate(thresholds):
        free = np.ones(iou.shape[1], dtype=bool)
        for i in order:
            if not free.any():
                break
            cand = np.where(free, iou[i], -1.0)
            j = int(cand.argmax())
            if cand[j] >= thr - TOLERANCE:
                hits[i, t] = True
                free[j] = False
    return hits


def greedy_hits_sparse(
    rows: np.ndarray,
    cols: np.ndarray,
    ious: np.ndarray,
    confidences: Sequence[float],
    thresholds: Sequence[float],
) -> np.ndarray:
    """:func:`greedy_hits` from the pairs with a positive IoU only (every other pair has IoU 0):
    the same flags, at the cost of the candidate pairs rather than N·M.

    >>> import numpy as np
    >>> greedy_hits_sparse(np.array([0, 1]), np.array([0, 0]), np.array([0.6, 0.9]), [0.2, 0.8], [0.5]).tolist()
    [[False], [True]]
    """
    n = len(confidences)
    order = np.argsort(-np.asarray(confidences, dtype=float), kind="stable")
    by_row: list[list[tuple[float, int]]] = [[] for _ in range(n)]
    for i, j, v in zip(np.asarray(rows).tolist(), np.asarray(cols).tolist(), np.asarray(ious).tolist(), strict=True):
        by_row[i].append((-v, j))  # best IoU first, then the lowest index, as argmax breaks ties
    for cands in by_row:
        cands.sort()
    hits = np.zeros((n, len(thresholds)), dtype=bool)
    for t, thr in enumerate(thresholds):
        taken: set[int] = set()
        for i in order.tolist():
            for neg, j in by_row[i]:
                if j in taken:
                    continue
                if -neg >= thr - TOLERANCE:
                    hits[i, t] = True
                    taken.add(j)
                break
    return hits


def average_precision(
    confidences: Sequence[float], hits: Sequence[bool | int], n_gt: int, *, interpolated: bool = False
) -> float:
    """AP of ranked detections: ``hits[i]`` tells whether detection i is a true positive.

    With no ground truth the AP is undefined: NaN.

    >>> average_precision([0.9, 0.1], [0, 1], 1)
    0.5
    """
    if n_gt <= 0:
        return float("nan")
    conf = np.asarray(confidences, dtype=float)
    h = np.asarray(hits, dtype=bool)
    if len(conf) == 0:
        return 0.0
    order = np.argsort(-conf, kind="stable")
    h = h[order]
    tp = np.cumsum(h)
    precision = tp / np.arange(1, len(h) + 1)
    if interpolated:
        precision = np.maximum.accumulate(precision[::-1])[::-1]
    return float(precision[h].sum() / n_gt)
