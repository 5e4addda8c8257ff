"""Scoring scenes and aggregating the scores the way the paper does.

Per scene, every class present in the ground truth or the prediction gets an F1 at each threshold
(a class absent from both is not counted; present on one side only, it scores 0). A scene's score
is the mean over its classes; the dataset's score is the mean over scenes. A class's own figure is
its mean over the scenes where it is present. Average F1 is the mean over the thresholds (layout:
:data:`~sslang.metrics.layout.THRESHOLDS_CM`).

Objects need annotated ground truth: ASE's ``ase_scene_language.txt`` has no ``make_bbox`` at all
(the boxes live in other files), so by default a ground-truth scene without any box is *not
scored for objects* (``unannotated="skip"``; the summary counts such scenes) rather than scoring
every predicted box as a false positive; ``unannotated="score"`` scores it (F1 0 for every
predicted class). The same rule applies to parts (``make_prim``).

>>> from sslang import load_language
>>> lang = load_language()
>>> gt = lang.read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, "
...                "height=2.5, thickness=0.0")
>>> ev = evaluate([evaluate_scene(gt, gt, "same")])
>>> ev.summary()["layout"]["mean"]["avg_f1"], ev.summary()["objects"]["scored_scenes"]
(1.0, 0)
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..scene import Entity, Scene
from .ap import average_precision, greedy_hits, greedy_hits_sparse
from .boxes import box_iou, iou_matrix, overlap_candidates
from .confidence import confidences as read_confidences
from .layout import THRESHOLDS_CM, match_layout
from .matching import DENSE_PAIRS, ClassMatch
from .objects import IOU_THRESHOLDS, bbox_array, group_boxes, match_boxes, match_objects, match_parts
from .scoring import DerivedGeometry, derived_geometry

__all__ = ["Detections", "Evaluation", "SceneResult", "evaluate", "evaluate_scene"]

Unannotated = Literal["skip", "score"]


@dataclass(frozen=True)
class Detections:
    """One class's predicted boxes in one scene, for AP: confidences (NaN = none) and hits (N, T)."""

    confidences: np.ndarray
    hits: np.ndarray
    n_gt: int


@dataclass(frozen=True)
class SceneResult:
    """The matchings of one scene. ``objects`` / ``parts`` are None when not scored."""

    name: str
    layout: dict[str, ClassMatch]
    objects: dict[str, ClassMatch] | None
    parts: dict[str, ClassMatch] | None
    detections: dict[str, Detections] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    #: commands present in the scene that are deliberately not scored: command -> (why, n_gt, n_pred)
    not_scored: dict[str, tuple[str, int, int]] = field(default_factory=dict)


def evaluate_scene(
    pred: Scene | Sequence[Entity] | None,
    gt: Scene | Sequence[Entity],
    name: str = "",
    *,
    pred_confidences: Sequence[float | None] | None = None,
    unannotated: Unannotated = "skip",
    warnings: Sequence[str] = (),
) -> SceneResult:
    """Score one predicted scene against its ground truth (``pred=None``: an empty prediction).

    ``pred_confidences`` (one per predicted entity, None where unknown) defaults to those read
    from the prediction (see :mod:`sslang.metrics.confidence`).

    >>> from sslang import load_language
    >>> gt = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
    ...                           "b_z=0.0, height=2.5, thickness=0.0")
    >>> r = evaluate_scene(None, gt)
    >>> r.layout["wall"].f1(1.0), r.objects
    (0.0, None)
    """
    p = [] if pred is None else list(pred)
    g = list(gt)
    if pred_confidences is None:
        pred_confidences = read_confidences(pred) if isinstance(pred, Scene) else [None] * len(p)
    dp, dg = (
        derived_geometry(pred if isinstance(pred, Scene) else p),
        derived_geometry(gt if isinstance(gt, Scene) else g),
    )
    layout = match_layout(p, g, pred_extra=dp, gt_extra=dg)
    has_boxes = any(e.command == "make_bbox" for e in g)
    has_parts = any(e.command == "make_prim" for e in g)
    score_boxes = has_boxes or unannotated == "score"
    pairs: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    objects = match_objects(p, g, keep_pairs=pairs) if score_boxes else None
    extra = sorted(dp.objects.keys() | dg.objects.keys())
    if extra:
        objects = dict(objects or {})
        for cls in extra:
            objects[cls] = match_boxes(dp.objects.get(cls, []), dg.objects.get(cls, []))
    parts = match_parts(p, g) if has_parts or unannotated == "score" else None
    detections = _detections(p, g, pred_confidences, pairs) if score_boxes else {}
    return SceneResult(name, layout, objects, parts, detections, tuple(warnings), _not_scored(dp, dg))


def _not_scored(pred: DerivedGeometry, gt: DerivedGeometry) -> dict[str, tuple[str, int, int]]:
    out: dict[str, tuple[str, int, int]] = {}
    for c in pred.not_scored.keys() | gt.not_scored.keys():
        why = (gt.not_scored.get(c) or pred.not_scored[c])[0]
        out[c] = (why, gt.not_scored.get(c, ("", 0))[1], pred.not_scored.get(c, ("", 0))[1])
    return out


def _detections(
    pred: list[Entity], gt: list[Entity], conf: Sequence[float | None], pairs: dict | None = None
) -> dict[str, Detections]:
    gp, gg = group_boxes(pred), group_boxes(gt)
    out = {}
    for cls, ip in gp.items():
        ig = gg.get(cls, [])
        c = np.array([np.nan if conf[i] is None else conf[i] for i in ip], dtype=float)
        if ig and len(ip) * len(ig) > DENSE_PAIRS:
            if pairs is not None and cls in pairs:
                rows, cols, v = pairs[cls]
            else:
                a, b = bbox_array(pred[i] for i in ip), bbox_array(gt[i] for i in ig)
                rows, cols = overlap_candidates(a, b, tree=True)
                v = np.array([box_iou(a[i], b[j]) for i, j in zip(rows.tolist(), cols.tolist(), strict=True)])
                keep = v > 0
                rows, cols, v = rows[keep], cols[keep], v[keep]
            hits = greedy_hits_sparse(rows, cols, v, np.nan_to_num(c, nan=-np.inf), IOU_THRESHOLDS)
        elif ig:
            iou = iou_matrix(bbox_array(pred[i] for i in ip), bbox_array(gt[i] for i in ig))
            # Unknown confidences rank last; AP is only reported when none is unknown.
            hits = greedy_hits(iou, np.nan_to_num(c, nan=-np.inf), IOU_THRESHOLDS)
        else:
            hits = np.zeros((len(ip), len(IOU_THRESHOLDS)), dtype=bool)
        out[cls] = Detections(c, hits, len(ig))
    for cls, ig in gg.items():
        if cls not in out:
            out[cls] = Detections(np.zeros(0), np.zeros((0, len(IOU_THRESHOLDS)), dtype=bool), len(ig))
    return out


def _nanmean(values: Iterable[float]) -> float | None:
    v = [x for x in values if x is not None and not math.isnan(x)]
    return float(np.mean(v)) if v else None


@dataclass
class Evaluation:
    """Scene results and their aggregate; :meth:`summary` is the JSON-ready form."""

    scenes: list[SceneResult]
    warnings: list[str] = field(default_factory=list)
    thresholds_cm: tuple[float, ...] = THRESHOLDS_CM
    #: further layout thresholds (cm) reported as ``f1_at`` beside the curve, outside the average
    extra_cm: tuple[float, ...] = ()
    _summary: dict | None = field(default=None, repr=False)

    def summary(self) -> dict:
        """Figures by group (layout, objects, parts): per class, their mean, counts, AP."""
        if self._summary is None:
            self._summary = {
                "scenes": len(self.scenes),
                "layout": self._layout(),
                "objects": self._group("objects", np.asarray(IOU_THRESHOLDS)),
                "parts": self._group("parts", np.asarray(IOU_THRESHOLDS)),
                "not_scored": self._not_scored(),
                "warnings": list(self.warnings),
            }
        return self._summary

    def _layout(self) -> dict:
        out = self._group("layout", np.asarray(self.thresholds_cm) / 100.0)
        if self.extra_cm:
            extra = self._group("layout", np.asarray(self.extra_cm) / 100.0)
            keys = [f"{t:g}" for t in self.extra_cm]
            for cls, e in out["classes"].items():
                e["f1_at"] = dict(zip(keys, extra["classes"][cls]["f1"], strict=True))
            mean = extra["mean"]["f1"]
            out["mean"]["f1_at"] = None if mean is None else dict(zip(keys, mean, strict=True))
        return out

    def _not_scored(self) -> dict[str, dict[str, object]]:
        """Commands present in the scenes that are deliberately not scored, why, and how many."""
        out: dict[str, dict[str, object]] = {}
        for s in self.scenes:
            for c, (why, n_gt, n_pred) in s.not_scored.items():
                e = out.setdefault(c, {"reason": why, "n_gt": 0, "n_pred": 0, "scenes": 0})
                e["n_gt"] = int(e["n_gt"]) + n_gt  # type: ignore[call-overload]
                e["n_pred"] = int(e["n_pred"]) + n_pred  # type: ignore[call-overload]
                e["scenes"] = int(e["scenes"]) + 1  # type: ignore[call-overload]
        return out

    def per_scene(self) -> list[dict]:
        """One row per scene: its layout and object scores (None where not scored)."""
        t = np.asarray(self.thresholds_cm) / 100.0
        i5 = self.thresholds_cm.index(5) if 5 in self.thresholds_cm else None
        rows = []
        for s in self.scenes:
            curves = [m.f1_curve(t) for m in s.layout.values()]
            lay = np.mean(curves, axis=0) if curves else None
            obj = [m.f1_curve(np.asarray(IOU_THRESHOLDS)) for m in (s.objects or {}).values()]
            rows.append(
                {
                    "name": s.name,
                    "layout_avg_f1": None if lay is None else float(lay.mean()),
                    "layout_f1_5cm": None if lay is None or i5 is None else float(lay[i5]),
                    "layout": {
                        c: {"n_gt": m.n_gt, "n_pred": m.n_pred, "f1_5cm": m.f1(0.05)} for c, m in s.layout.items()
                    },
                    "objects_f1": None if not obj else np.mean(obj, axis=0).tolist(),
                    "warnings": list(s.warnings),
                }
            )
        return rows

    def _group(self, group: str, thresholds: np.ndarray) -> dict:
        per_class: dict[str, list[np.ndarray]] = {}
        counts: dict[str, list[int]] = {}
        values: dict[str, list[np.ndarray]] = {}
        scene_means = []
        scored = 0
        for s in self.scenes:
            matches: dict[str, ClassMatch] | None = getattr(s, group)
            if matches is None:
                continue
            scored += 1
            curves = []
            for cls, m in matches.items():
                c = m.f1_curve(thresholds)
                curves.append(c)
                per_class.setdefault(cls, []).append(c)
                n = counts.setdefault(cls, [0, 0])
                n[0] += m.n_gt
                n[1] += m.n_pred
                values.setdefault(cls, []).append(m.values)
            if curves:
                scene_means.append(np.mean(curves, axis=0))
        distance = group == "layout"
        classes = {}
        for cls, curves in per_class.items():
            f1 = np.mean(curves, axis=0)
            v = np.concatenate(values[cls]) if values[cls] else np.zeros(0)
            entry = {
                "f1": f1.tolist(),
                "avg_f1": float(f1.mean()),
                "scenes": len(curves),
                "n_gt": counts[cls][0],
                "n_pred": counts[cls][1],
                "matched": len(v),
            }
            if distance:
                entry["median_cm"] = float(np.median(v) * 100) if len(v) else None
                entry["p90_cm"] = float(np.percentile(v, 90) * 100) if len(v) else None
            else:
                entry["median_iou"] = float(np.median(v)) if len(v) else None
            classes[cls] = entry
        mean_curve = np.mean(scene_means, axis=0) if scene_means else None
        out = {
            "thresholds": (thresholds * 100).round(6).tolist() if distance else thresholds.tolist(),
            "unit": "cm" if distance else "IoU",
            "scored_scenes": scored,
            "classes": classes,
            "mean": {
                "f1": None if mean_curve is None else mean_curve.tolist(),
                "avg_f1": None if mean_curve is None else float(mean_curve.mean()),
                "scenes": len(scene_means),
            },
        }
        if group == "objects":
            self._add_ap(out)
        return out

    def _add_ap(self, out: dict) -> None:
        dets: dict[str, list[Detections]] = {}
        for s in self.scenes:
            for cls, d in s.detections.items():
                dets.setdefault(cls, []).append(d)
        n_pred = sum(len(d.confidences) for ds in dets.values() for d in ds)
        missing = sum(int(np.isnan(d.confidences).sum()) for ds in dets.values() for d in ds)
        out["ap"] = None
        if n_pred == 0 or missing:
            if missing:
                out["ap_note"] = f"{missing} of {n_pred} predicted boxes carry no confidence: AP not computed"
            return
        per_class = {}
        for cls, ds in dets.items():
            conf = np.concatenate([d.confidences for d in ds])
            hits = np.concatenate([d.hits for d in ds])
            n_gt = sum(d.n_gt for d in ds)
            per_class[cls] = [average_precision(conf, hits[:, t], n_gt) for t in range(len(IOU_THRESHOLDS))]
            if cls in out["classes"]:
                out["classes"][cls]["ap"] = None if n_gt == 0 else per_class[cls]
        mean = [_nanmean(v[t] for v in per_class.values()) for t in range(len(IOU_THRESHOLDS))]
        out["ap"] = {
            "definition": "non-interpolated (sum of precision x recall step), greedy matching by "
            "confidence, ranked across scenes; classes without ground truth excluded",
            "map": mean,
        }


def evaluate(
    results: Iterable[SceneResult],
    warnings: Sequence[str] = (),
    thresholds_cm: Sequence[float] = THRESHOLDS_CM,
    extra_cm: Sequence[float] = (),
) -> Evaluation:
    """Aggregate scene results (see the module docstring for the averaging). ``extra_cm``: layout
    thresholds (cm) reported too (``classes[c]["f1_at"]``), outside the average F1.

    >>> from sslang import load_language
    >>> gt = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
    ...                           "b_z=0.0, height=2.5, thickness=0.0")
    >>> pred = load_language().read("make_wall, id=0, a_x=0.15, a_y=0.0, a_z=0.0, b_x=4.15, b_y=0.0, "
    ...                             "b_z=0.0, height=2.5, thickness=0.0")
    >>> evaluate([evaluate_scene(pred, gt)], extra_cm=(10, 20)).summary()["layout"]["classes"]["wall"]["f1_at"]
    {'10': 0.0, '20': 1.0}
    """
    return Evaluation(list(results), list(warnings), tuple(thresholds_cm), tuple(extra_cm))
