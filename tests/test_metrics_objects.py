"""Object metric: exact IoU, matching, the paper's AP/F1 toy example, confidences."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sslang import Entity, Scene, load_language
from sslang.metrics import (
    average_precision,
    box_iou,
    confidences,
    evaluate,
    evaluate_scene,
    match_objects,
    match_parts,
    oriented_box_iou,
)
from sslang.metrics.boxes import rectangle, rotation_xyz

LANG = load_language()
PRIM = load_language(["prim"])


def bbox(
    i: int,
    cls: str,
    x: float,
    y: float,
    z: float = 0.5,
    yaw: float = 0.0,
    sx: float = 1.0,
    sy: float = 1.0,
    sz: float = 1.0,
    comment: str = "",
) -> Entity:
    e = Entity.make(
        LANG,
        "make_bbox",
        id=i,
        **{"class": cls},
        position_x=x,
        position_y=y,
        position_z=z,
        angle_z=yaw,
        scale_x=sx,
        scale_y=sy,
        scale_z=sz,
    )
    return Entity(e.decl, e.values, comment=comment)


# -- exact IoU ---------------------------------------------------------------------------------
def test_two_unit_cubes_45_degrees_apart_meet_in_an_octagon():
    iou = box_iou([0, 0, 0, 0, 1, 1, 1], [0, 0, 0, math.pi / 4, 1, 1, 1])
    # The octagon's area is 2(√2 - 1); IoU = A / (2 - A) = √2 / 2.
    assert iou == pytest.approx(math.sqrt(2) / 2, abs=1e-12)


def test_iou_of_simple_cases():
    assert box_iou([0, 0, 0, 0, 2, 2, 2], [0, 0, 0, 0, 2, 2, 2]) == pytest.approx(1.0)
    assert box_iou([0, 0, 0, 0, 2, 2, 2], [0, 0, 1, 0, 2, 2, 2]) == pytest.approx(1 / 3)  # z overlap only half
    assert box_iou([0, 0, 0, 0, 1, 1, 1], [3, 0, 0, 0, 1, 1, 1]) == 0.0
    assert box_iou([0, 0, 0, 0, 1, 1, 1], [0, 0, 0, math.pi / 2, 1, 1, 1]) == pytest.approx(1.0)
    assert box_iou([0, 0, 0, 0, 0, 1, 1], [0, 0, 0, 0, 1, 1, 1]) == 0.0  # a flat box has no volume


boxes = st.tuples(
    st.floats(-2, 2),
    st.floats(-2, 2),
    st.floats(-1, 1),
    st.floats(-math.pi, math.pi),
    st.floats(0.05, 3),
    st.floats(0.05, 3),
    st.floats(0.05, 3),
)


# Two boxes whose long sides coincide: GEOS 3.14's floating-point overlay gives their
# intersection an area of 0 (one lies inside the other); its snap-rounding overlay does not.
_COINCIDENT_SIDES = (
    (-1.1375524628474138, 0.0, 0.0, -0.22539290433584203, 0.65625, 0.25, 1.0),
    (-1.1375524628474138, 0.0, 0.0, -0.22539290433584203, 0.6734277106740942, 0.25, 1.0),
)


@settings(max_examples=200, deadline=None)
@given(boxes, boxes)
@example(*_COINCIDENT_SIDES)
def test_iou_agrees_with_shapely_and_is_symmetric(a, b):
    pa, pb = (
        shapely.Polygon(rectangle(a[0], a[1], a[3], a[4], a[5])),
        shapely.Polygon(rectangle(b[0], b[1], b[3], b[4], b[5])),
    )
    dz = max(0.0, min(a[2] + a[6] / 2, b[2] + b[6] / 2) - max(a[2] - a[6] / 2, b[2] - b[6] / 2))
    # snapped to a 1e-12 m grid: robust where the sides coincide, off by ~1e-11 m² at most
    inter = shapely.intersection(pa, pb, grid_size=1e-12).area * dz
    expected = inter / (a[4] * a[5] * a[6] + b[4] * b[5] * b[6] - inter)
    assert box_iou(a, b) == pytest.approx(expected, abs=1e-9)
    assert box_iou(b, a) == pytest.approx(box_iou(a, b), abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(boxes, boxes)
def test_general_oriented_iou_matches_the_gravity_aligned_one(a, b):
    general = oriented_box_iou(a[:3], rotation_xyz(0, 0, a[3]), a[4:], b[:3], rotation_xyz(0, 0, b[3]), b[4:])
    assert general == pytest.approx(box_iou(a, b), abs=1e-7)


def test_tilted_cubes_meet_in_an_octagonal_prism_too():
    r = rotation_xyz(math.pi / 4, 0, 0)  # 45° about x: the same octagon, in the yz plane
    assert oriented_box_iou([0, 0, 0], np.eye(3), [1, 1, 1], [0, 0, 0], r, [1, 1, 1]) == pytest.approx(math.sqrt(2) / 2)
    assert oriented_box_iou([0, 0, 0], np.eye(3), [1, 1, 1], [5, 0, 0], r, [1, 1, 1]) == 0.0


# -- matching and F1 --------------------------------------------------------------------------
def test_objects_match_within_their_class_only():
    gt = [bbox(3000, "chair", 0, 0), bbox(3001, "table", 5, 0)]
    pred = [bbox(3000, "table", 0, 0), bbox(3001, "chair", 5, 0)]  # right places, swapped labels
    m = match_objects(pred, gt)
    assert m["chair"].f1(0.25) == 0.0 and m["table"].f1(0.25) == 0.0
    assert match_objects(gt, gt)["chair"].f1(0.5) == 1.0


def test_hungarian_matching_maximises_total_iou():
    gt = [bbox(3000, "chair", 0, 0), bbox(3001, "chair", 0.6, 0)]
    pred = [bbox(3000, "chair", 0.3, 0)]
    m = match_objects(pred, gt)["chair"]
    assert m.n_pred == 1 and m.n_gt == 2 and m.f1(0.5) == pytest.approx(2 / 3)


def test_parts_are_scored_by_box_iou_per_shape():
    prim = (
        "make_prim, bbox_id=3000, prim_num=0, class={}, center_x={}, center_y=0.0, center_z=0.5, angle_x={}, "
        "angle_y=0.0, angle_z=0.0, scale_x=1.0, scale_y=1.0, scale_z=1.0"
    )
    box = (
        "make_bbox, id=3000, class=table, position_x=0.0, position_y=0.0, position_z=0.5, angle_z=0.0, "
        "scale_x=1.0, scale_y=1.0, scale_z=1.0\n"
    )
    gt = PRIM.read(box + prim.format("cuboid", 0.0, 0.0))
    shifted = PRIM.read(box + prim.format("cuboid", 0.5, 0.0))
    tilted = PRIM.read(box + prim.format("cuboid", 0.0, 0.7853981633974483))
    cylinder = PRIM.read(box + prim.format("cylinder", 0.0, 0.0))
    assert match_parts(shifted, gt)["cuboid"].values.tolist() == [pytest.approx(1 / 3)]
    assert match_parts(tilted, gt)["cuboid"].values.tolist() == [pytest.approx(math.sqrt(2) / 2)]
    m = match_parts(cylinder, gt)
    assert m["cuboid"].f1(0.25) == 0.0 and m["cylinder"].n_gt == 0
    s = evaluate([evaluate_scene(tilted, gt)]).summary()["parts"]
    assert s["classes"]["cuboid"]["f1"] == [1.0, 1.0]


def test_ground_truth_without_boxes_is_not_scored_for_objects_unless_asked():
    wall = "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0"
    gt = LANG.read(wall)
    pred = [*LANG.read(wall), bbox(3000, "chair", 1, 1)]
    skip = evaluate([evaluate_scene(pred, gt)]).summary()["objects"]
    assert skip["scored_scenes"] == 0 and skip["classes"] == {} and skip["mean"]["f1"] is None
    score = evaluate([evaluate_scene(pred, gt, unannotated="score")]).summary()["objects"]
    assert score["scored_scenes"] == 1 and score["classes"]["chair"]["f1"] == [0.0, 0.0]


# -- AP: the paper's toy example (reference §4) ---------------------------------------------------
def test_ap_of_the_papers_toy_rankings():
    # Ranked by absolute confidence across scenes: hits 1,1,1,0,0,0.
    assert average_precision([6, 5, 4, 3, 2, 1], [1, 1, 1, 0, 0, 0], 6) == pytest.approx(0.5)
    # Ranked only within scenes (A, A, A, then B, B, B): hits 1,0,0,1,1,0. The paper prints 0.34;
    # non-interpolated AP is (1/1 + 2/4 + 3/5) / 6 = 0.35, all-point interpolated (1 + .6 + .6) / 6.
    assert average_precision([6, 5, 4, 3, 2, 1], [1, 0, 0, 1, 1, 0], 6) == pytest.approx(0.35)
    assert average_precision([6, 5, 4, 3, 2, 1], [1, 0, 0, 1, 1, 0], 6, interpolated=True) == pytest.approx(2.2 / 6)


def _toy_scenes(conf_a: list[float], conf_b: list[float]):
    """Two scenes with 3 ground-truth chairs each; A finds 1 of them, B finds 2 (3 misses in all)."""
    gts = [[bbox(3000 + k, "chair", 3.0 * k, 0) for k in range(3)] for _ in range(2)]
    hit = lambda k, c: bbox(3100 + k, "chair", 3.0 * k, 0, comment=f" conf={c}")  # noqa: E731
    miss = lambda k, c: bbox(3200 + k, "chair", 3.0 * k, 20, comment=f" conf={c}")  # noqa: E731
    pred_a = [hit(0, conf_a[0]), miss(1, conf_a[1]), miss(2, conf_a[2])]
    pred_b = [hit(0, conf_b[0]), hit(1, conf_b[1]), miss(2, conf_b[2])]
    return [
        evaluate_scene(Scene(p, LANG), Scene(g, LANG), n) for p, g, n in ((pred_a, gts[0], "A"), (pred_b, gts[1], "B"))
    ]


def test_the_toy_example_through_the_evaluator():
    # A: high (hit), medium, low; B: high, high (hits), low: ranked across scenes 1,1,1,0,0,0.
    ranked = evaluate(_toy_scenes([0.9, 0.5, 0.1], [0.8, 0.8, 0.2])).summary()["objects"]
    assert ranked["ap"]["map"] == [pytest.approx(0.5), pytest.approx(0.5)]
    # Confidences comparable only within a scene (A's all above B's): 1,0,0,1,1,0.
    within = evaluate(_toy_scenes([0.9, 0.8, 0.7], [0.6, 0.5, 0.4])).summary()["objects"]
    assert within["ap"]["map"] == [pytest.approx(0.35), pytest.approx(0.35)]
    # F1 does not see the ranking: 0.5 both times (scene A 1/3, scene B 2/3).
    assert ranked["mean"]["f1"] == within["mean"]["f1"] == [pytest.approx(0.5), pytest.approx(0.5)]


def test_ap_is_withheld_when_a_box_has_no_confidence():
    gt = [bbox(3000, "chair", 0, 0)]
    s = evaluate([evaluate_scene([bbox(3000, "chair", 0, 0)], gt)]).summary()["objects"]
    assert s["ap"] is None and "carry no confidence" in s["ap_note"]


# -- confidences ---------------------------------------------------------------------------------
LINE = (
    "make_bbox, id={}, class=chair, position_x=0.0, position_y=0.0, position_z=0.5, angle_z=0.0, scale_x=1.0, "
    "scale_y=1.0, scale_z=1.0"
)


def test_confidences_from_end_of_line_comments():
    scene = LANG.read(
        f"{LINE.format(3000)}  # conf=0.75\n{LINE.format(3001)}  # logp=-0.5 tokens=10\n{LINE.format(3002)}"
    )
    assert confidences(scene) == [0.75, pytest.approx(math.exp(-0.5)), None]


def test_confidences_from_a_sidecar(tmp_path):
    f = tmp_path / "pred.txt"
    f.write_text(f"{LINE.format(3000)}  # conf=0.1\n{LINE.format(3001)}\n")
    (tmp_path / "pred.txt.conf.json").write_text(json.dumps([0.9, 0.4]))
    assert confidences(LANG.read_file(f)) == [0.9, 0.4]  # the sidecar wins
    (tmp_path / "pred.txt.conf.json").write_text(json.dumps({"logp": {"2": -1.0}}))
    assert confidences(LANG.read_file(f)) == [0.1, pytest.approx(math.exp(-1.0))]
    (tmp_path / "pred.txt.conf.json").write_text("[0.5]")
    with pytest.raises(ValueError, match="1 values for 2 entities"):
        confidences(LANG.read_file(f))
