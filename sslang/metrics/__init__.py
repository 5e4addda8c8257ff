"""Evaluation: the SceneScript paper's layout and object metrics, AP with confidences.

- :mod:`~sslang.metrics.corners`: layout entities as corner sets (quads, sampled curves, cuboids)
- :mod:`~sslang.metrics.layout`: entity distance, matched per class
- :mod:`~sslang.metrics.boxes`: exact IoU of oriented boxes
- :mod:`~sslang.metrics.objects`: boxes and parts matched per class on IoU
- :mod:`~sslang.metrics.matching`: Hungarian matching and F1
- :mod:`~sslang.metrics.ap`: average precision
- :mod:`~sslang.metrics.confidence`: per-entity confidences of prediction files
- :mod:`~sslang.metrics.evaluate`: scene scores and their aggregation
- :mod:`~sslang.metrics.pairing`: files and folders of predictions and ground truth
- :mod:`~sslang.metrics.report`: tables and JSON; :mod:`~sslang.metrics.plots`: PNGs

>>> from sslang import load_language
>>> from sslang.metrics import evaluate, evaluate_scene
>>> gt = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
...                           "b_z=0.0, height=2.5, thickness=0.0")
>>> evaluate([evaluate_scene(gt, gt)]).summary()["layout"]["classes"]["wall"]["avg_f1"]
1.0
"""

from .ap import average_precision, greedy_hits
from .boxes import box_iou, iou_matrix, oriented_box_iou
from .confidence import confidences
from .corners import LAYOUT_CLASSES, entity_points, layout_points
from .evaluate import Evaluation, SceneResult, evaluate, evaluate_scene
from .layout import THRESHOLDS_CM, entity_distance, entity_distances, match_layout
from .matching import ClassMatch, f1_score, match
from .objects import IOU_THRESHOLDS, match_objects, match_parts
from .pairing import ScenePair, evaluate_paths, pair_paths

__all__ = [
    "IOU_THRESHOLDS",
    "LAYOUT_CLASSES",
    "THRESHOLDS_CM",
    "ClassMatch",
    "Evaluation",
    "ScenePair",
    "SceneResult",
    "average_precision",
    "box_iou",
    "confidences",
    "entity_distance",
    "entity_distances",
    "entity_points",
    "evaluate",
    "evaluate_paths",
    "evaluate_scene",
    "f1_score",
    "greedy_hits",
    "iou_matrix",
    "layout_points",
    "match",
    "match_layout",
    "match_objects",
    "match_parts",
    "oriented_box_iou",
    "pair_paths",
]
