"""One-to-one matching of predictions to ground truth, and F1 from the matched pairs.

Both metric families follow the paper: one Hungarian matching per class and scene (minimum total
distance, or maximum total IoU), then a matched pair is a true positive when its score passes the
threshold. Matching once and thresholding after makes F1 a monotone curve in the threshold and
gives the matched distances that the appendix's median / p90 figures summarise.

>>> import numpy as np
>>> m = match(np.array([[0.01, 2.0], [3.0, 0.04]]), n_pred=2, n_gt=2)
>>> m.values.tolist(), m.f1(0.02), m.f1(0.05)
([0.01, 0.04], 0.5, 1.0)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

#: slack on thresholds so that float noise does not decide (3 cm off passes at 3 cm: 1 nm, or 1e-9 IoU)
TOLERANCE = 1e-9

__all__ = ["TOLERANCE", "ClassMatch", "canonical_order", "f1_score", "match"]


def f1_score(tp: int, n_pred: int, n_gt: int) -> float:
    """F1 = 2·TP / (predictions + ground truth); 0 when exactly one side is empty, 1 when both are.

    >>> f1_score(3, 6, 6), f1_score(0, 0, 4), f1_score(0, 0, 0)
    (0.5, 0.0, 1.0)
    """
    total = n_pred + n_gt
    return 1.0 if total == 0 else 2.0 * tp / total


@dataclass(frozen=True)
class ClassMatch:
    """The matching of one class in one scene.

    ``values`` holds the score of every matched pair (a distance in metres, or an IoU), ``pairs``
    the (prediction index, ground-truth index) of each. ``higher_is_better`` tells IoUs from
    distances.
    """

    n_pred: int
    n_gt: int
    values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pairs: tuple[tuple[int, int], ...] = ()
    higher_is_better: bool = False

    def tp(self, threshold: float) -> int:
        """Matched pairs within ``threshold`` (distance ≤ t, or IoU ≥ t, up to :data:`TOLERANCE`)."""
        if self.higher_is_better:
            return int(np.count_nonzero(self.values >= threshold - TOLERANCE))
        return int(np.count_nonzero(self.values <= threshold + TOLERANCE))

    def f1(self, threshold: float) -> float:
        """F1 at one threshold (see :func:`f1_score`)."""
        return f1_score(self.tp(threshold), self.n_pred, self.n_gt)

    def f1_curve(self, thresholds: np.ndarray) -> np.ndarray:
        """F1 at each threshold, vectorized."""
        t = np.asarray(thresholds, dtype=float)
        if self.higher_is_better:
            tp = (self.values[None, :] >= t[:, None] - TOLERANCE).sum(axis=1)
        else:
            tp = (self.values[None, :] <= t[:, None] + TOLERANCE).sum(axis=1)
        total = self.n_pred + self.n_gt
        return np.ones(len(t)) if total == 0 else 2.0 * tp / total


def canonical_order(keys: np.ndarray) -> np.ndarray:
    """The lexicographic order of rows of ``keys`` (N, F).

    Matching is done on canonically ordered entities, so that ties in the assignment are broken
    the same way whatever order a file lists its entities in.

    >>> import numpy as np
    >>> canonical_order(np.array([[1.0, 0.0], [0.0, 5.0], [0.0, 2.0]])).tolist()
    [2, 1, 0]
    """
    keys = np.asarray(keys, dtype=float).reshape(len(keys), -1)
    return np.lexsort(keys.T[::-1]) if keys.size else np.arange(len(keys))


def match(
    scores: np.ndarray,
    n_pred: int,
    n_gt: int,
    *,
    higher_is_better: bool = False,
    pred_order: np.ndarray | None = None,
    gt_order: np.ndarray | None = None,
) -> ClassMatch:
    """Hungarian matching on a (n_pred, n_gt) matrix of distances (or IoUs, maximized).

    With ``pred_order`` / ``gt_order`` (see :func:`canonical_order`) the assignment is solved on
    the reordered matrix; ``pairs`` always index the original rows and columns.

    >>> import numpy as np
    >>> match(np.array([[0.2, 0.9]]), 1, 2, higher_is_better=True).pairs
    ((0, 1),)
    """
    if n_pred == 0 or n_gt == 0:
        return ClassMatch(n_pred, n_gt, np.zeros(0), (), higher_is_better)
    # Non-finite entries would make the assignment infeasible; they never win a match.
    s = np.nan_to_num(np.asarray(scores, dtype=float), nan=0.0 if higher_is_better else 1e12, posinf=1e12)
    po = np.arange(n_pred) if pred_order is None else np.asarray(pred_order)
    go = np.arange(n_gt) if gt_order is None else np.asarray(gt_order)
    r, c = linear_sum_assignment(s[np.ix_(po, go)], maximize=higher_is_better)
    rows, cols = po[r], go[c]
    return ClassMatch(
        n_pred, n_gt, s[rows, cols], tuple(zip(rows.tolist(), cols.tolist(), strict=True)), higher_is_better
    )


#: Above this many (prediction, ground truth) pairs in one class, matching is sparse (see
#: :func:`match_sparse`); at or below it, the dense Hungarian matching of every pair (the paper's).
DENSE_PAIRS = 250_000


def match_sparse(
    rows: np.ndarray,
    cols: np.ndarray,
    values: np.ndarray,
    n_pred: int,
    n_gt: int,
    *,
    higher_is_better: bool = False,
) -> ClassMatch:
    """Exact Hungarian matching restricted to candidate pairs (``rows[k]``, ``cols[k]``, ``values[k]``).

    Pairs that are not candidates cannot be matched, as if the dense matrix held an infinite
    distance (or an IoU of 0) there: distances give the matching of most candidate pairs and,
    among those, the least total distance (the dense Hungarian's choice when every pair is a
    candidate); IoUs give the greatest total IoU. Solved with the sparse Jonker–Volgenant
    algorithm (scipy's LAPJVsp), each prediction also having a private "unmatched" edge, so
    large scenes cost about their number of candidate pairs. With a prefilter that keeps every
    pair that could pass the largest threshold, no true positive is lost; the matched values
    (median, p90) then cover candidate pairs only.

    >>> m = match_sparse(np.array([0, 1, 1]), np.array([0, 0, 1]), np.array([0.1, 0.05, 0.2]), 2, 3)
    >>> m.pairs, m.values.tolist()
    (((0, 0), (1, 1)), [0.1, 0.2])
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import min_weight_full_bipartite_matching

    rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
    values = np.asarray(values, dtype=float)
    if n_pred == 0 or n_gt == 0 or len(rows) == 0:
        return ClassMatch(n_pred, n_gt, np.zeros(0), (), higher_is_better)
    # Costs must be non-zero (zero means "no edge"): a distance d costs 1 + d, an IoU v costs 2 - v,
    # and leaving a prediction unmatched costs more than any edge (distances) or an IoU of 0.
    if higher_is_better:
        cost, unmatched = 2.0 - values, 2.0
    else:
        cost, unmatched = 1.0 + values, 2.0 + 2.0 * n_pred * (1.0 + float(values.max()))
    r = np.concatenate([rows, np.arange(n_pred)])
    c = np.concatenate([cols, n_gt + np.arange(n_pred)])
    w = np.concatenate([cost, np.full(n_pred, unmatched)])
    graph = csr_matrix((w, (r, c)), shape=(n_pred, n_gt + n_pred))
    a, b = min_weight_full_bipartite_matching(graph)
    real = b < n_gt
    a, b = a[real], b[real]
    lookup = dict(zip(zip(rows.tolist(), cols.tolist(), strict=True), values.tolist(), strict=True))
    vals = np.array([lookup[(i, j)] for i, j in zip(a.tolist(), b.tolist(), strict=True)], dtype=float)
    return ClassMatch(n_pred, n_gt, vals, tuple(zip(a.tolist(), b.tolist(), strict=True)), higher_is_better)
