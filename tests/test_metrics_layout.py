"""Layout metric: known answers, the corner assignment, and invariances (property tests)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment

from sslang import Entity, Scene, load_language
from sslang.metrics import THRESHOLDS_CM, entity_distance, entity_distances, evaluate, evaluate_scene, match_layout
from sslang.metrics.corners import entity_points, layout_points

LANG = load_language()
EXT = load_language(["curved_wall", "wall_prim", "pillar"])


def wall(i: int, ax: float, ay: float, bx: float, by: float, h: float = 2.5, lang=LANG) -> Entity:
    return Entity.make(
        lang, "make_wall", id=i, a_x=ax, a_y=ay, a_z=0.0, b_x=bx, b_y=by, b_z=0.0, height=h, thickness=0.0
    )


def opening(cmd: str, i: int, w0: int, x: float, y: float, z: float, width: float, height: float) -> Entity:
    return Entity.make(
        LANG, cmd, id=i, wall0_id=w0, wall1_id=-1, position_x=x, position_y=y, position_z=z, width=width, height=height
    )


def room(x0: float = 0.0, y0: float = 0.0, w: float = 4.0, d: float = 3.0, first: int = 0) -> list[Entity]:
    c = [(x0, y0), (x0 + w, y0), (x0 + w, y0 + d), (x0, y0 + d)]
    walls = [wall(first + k, *c[k], *c[(k + 1) % 4]) for k in range(4)]
    return [
        *walls,
        opening("make_door", 1000 + first, first, x0 + 1.0, y0, 1.0, 0.9, 2.0),
        opening("make_window", 2000 + first, first + 1, x0 + w, y0 + 1.5, 1.5, 1.2, 1.0),
    ]


def shifted(entities: list[Entity], dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> list[Entity]:
    out = []
    for e in entities:
        ch = {}
        for k, d in (("x", dx), ("y", dy), ("z", dz)):
            for key in (f"a_{k}", f"b_{k}", f"position_{k}", f"c1_{k}", f"c2_{k}", f"pos_{k}"):
                if e.decl.param(key) is not None:
                    ch[key] = e[key] + d
        out.append(e.replace(**ch))
    return out


def summary(pred: list[Entity], gt: list[Entity]) -> dict:
    return evaluate([evaluate_scene(pred, gt)]).summary()


# -- known answers ---------------------------------------------------------------------------
def test_identical_scenes_score_one_everywhere():
    gt = room() + room(5.0, 0.0, 3.0, 3.0, first=4)
    s = summary(gt, gt)["layout"]
    assert set(s["classes"]) == {"wall", "door", "window"}
    for e in s["classes"].values():
        assert e["f1"] == [1.0] * len(THRESHOLDS_CM)
        assert e["median_cm"] == 0.0 and e["p90_cm"] == 0.0
    assert s["mean"]["avg_f1"] == 1.0


def test_a_3cm_shift_passes_at_5cm_and_fails_at_2cm():
    gt = room()
    s = summary(shifted(gt, dx=0.03), gt)["layout"]
    i2, i3, i5 = (THRESHOLDS_CM.index(t) for t in (2, 3, 5))
    for cls, e in s["classes"].items():
        assert e["f1"][i5] == 1.0, cls
        assert e["f1"][i2] == 0.0, cls
        assert e["median_cm"] == pytest.approx(3.0)
    assert s["mean"]["f1"][i3] == 1.0  # 3 cm off is within 3 cm (float noise is not decisive)
    # average F1: 0 at 1 and 2 cm, 1 from 3 cm on: 14 of 16 thresholds
    assert s["mean"]["avg_f1"] == pytest.approx(14 / 16)


def test_missing_and_extra_entities_count_in_f1():
    gt = room()
    pred = [e for e in gt if e.command != "make_window"] + [wall(9, 10.0, 10.0, 12.0, 10.0)]
    s = summary(pred, gt)["layout"]["classes"]
    assert s["window"]["f1"][0] == 0.0 and s["window"]["n_pred"] == 0
    # 4 of 4 true walls matched exactly, one extra: F1 = 2·4 / (5 + 4)
    assert s["wall"]["f1"][0] == pytest.approx(8 / 9)


def test_classes_absent_from_both_sides_are_not_averaged():
    gt = [wall(0, 0, 0, 4, 0)]
    s = summary(gt, gt)["layout"]
    assert list(s["classes"]) == ["wall"] and s["mean"]["avg_f1"] == 1.0


def test_wall_quad_and_opening_in_its_wall_plane():
    w = wall(0, 0.0, 0.0, 0.0, 4.0, h=3.0)  # along +y
    assert entity_points(w).tolist() == [[0, 0, 0], [0, 4, 0], [0, 4, 3], [0, 0, 3]]
    d = opening("make_door", 1000, 0, 0.0, 2.0, 1.0, 1.0, 2.0)
    assert entity_points(d, [w]).tolist() == [[0, 1.5, 0], [0, 2.5, 0], [0, 2.5, 2], [0, 1.5, 2]]


def test_an_opening_whose_wall_is_missing_takes_the_nearest_wall():
    walls = [wall(0, 0.0, 0.0, 4.0, 0.0), wall(1, 4.0, 0.0, 4.0, 3.0)]
    d = opening("make_door", 1000, 7, 3.9, 1.5, 1.0, 1.0, 2.0)  # wall 7 does not exist; wall 1 is nearest
    pts = entity_points(d, walls)
    assert np.allclose(pts[:, 0], 3.9) and np.allclose(sorted(set(pts[:, 1].round(9))), [1.0, 2.0])
    assert entity_points(d, []).tolist()[0] == [3.4, 1.5, 0.0]  # no wall at all: along x


def test_entity_distance_is_the_largest_corner_gap_of_the_best_pairing():
    a = np.array([[0, 0, 0], [4, 0, 0], [4, 0, 3], [0, 0, 3]], dtype=float)
    b = a.copy()
    b[2] += [0, 0, 0.10]
    b[0] += [0.02, 0, 0]
    assert entity_distance(a, b[[2, 3, 0, 1]]) == pytest.approx(0.10)


def test_curved_walls_compare_in_curve_order_either_way():
    cw = (
        "make_curved_wall, id=5000, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, c1_x=1.0, c1_y=1.0, "
        "c2_x=3.0, c2_y=1.0, height=2.5, thickness=0.0"
    )
    rev = (
        "make_curved_wall, id=5000, a_x=4.0, a_y=0.0, a_z=0.0, b_x=0.0, b_y=0.0, b_z=0.0, c1_x=3.0, c1_y=1.0, "
        "c2_x=1.0, c2_y=1.0, height=2.5, thickness=0.0"
    )
    m = match_layout(EXT.read(rev), EXT.read(cw))["curved_wall"]
    assert m.values.tolist() == [pytest.approx(0.0)]
    pts = layout_points(EXT.read(cw))["curved_wall"]
    assert pts.shape == (1, 10, 3) and pts[0, 2].tolist() == [2.0, 0.75, 0.0]  # the curve's midpoint


def test_pillars_and_wall_prims_are_scored_by_their_cuboid_corners():
    text = (
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_wall_prim, wall_id=0, pos_x=1.0, pos_y=0.0, pos_z=1.0, size_x=0.5, size_y=0.3, size_z=2.0\n"
        "make_pillar, id=4000, shape=round, position_x=2.0, position_y=2.0, position_z=0.0, width=0.4, "
        "height=2.5\n"
    )
    gt = EXT.read(text)
    pred = EXT.read(text.replace("pos_x=1.0", "pos_x=1.04").replace("position_x=2.0", "position_x=2.07"))
    layout = match_layout(pred, gt)
    assert layout["wall_prim"].values.tolist() == [pytest.approx(0.04)]
    assert layout["pillar"].values.tolist() == [pytest.approx(0.07)]
    assert layout_points(gt)["pillar"][0, :, 2].min() == 0.0  # a pillar stands on position_z


# -- the corner assignment ---------------------------------------------------------------------
quads = st.lists(st.floats(-5, 5, allow_nan=False, width=32), min_size=12, max_size=12).map(
    lambda v: np.array(v, dtype=float).reshape(4, 3)
)


@settings(max_examples=150, deadline=None)
@given(quads, quads)
def test_enumerated_assignment_equals_linear_sum_assignment(a, b):
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    r, c = linear_sum_assignment(d)
    ours = entity_distance(a, b)
    # Same optimum total; when the optimum is unique, the same maximum.
    best = min(sum(d[i, p[i]] for i in range(4)) for p in itertools.permutations(range(4)))
    assert d[r, c].sum() == pytest.approx(best)
    tied = [
        max(d[i, p[i]] for i in range(4))
        for p in itertools.permutations(range(4))
        if sum(d[i, p[i]] for i in range(4)) <= best + 1e-9
    ]
    assert ours == pytest.approx(min(tied))
    if len(tied) == 1:
        assert ours == pytest.approx(d[r, c].max())


def test_distance_matrices_are_chunked_without_changing_them(monkeypatch):
    import sslang.metrics.layout as layout

    rng = np.random.default_rng(0)
    p, g = rng.normal(size=(7, 4, 3)), rng.normal(size=(5, 4, 3))
    full = entity_distances(p, g)
    monkeypatch.setattr(layout, "_CHUNK", 200)
    assert np.array_equal(entity_distances(p, g), full)


# -- invariances ------------------------------------------------------------------------------
dyadic = st.integers(-160, 160).map(lambda i: i / 16)  # exact in binary: translations stay exact


@st.composite
def scenes(draw) -> tuple[list[Entity], list[Entity]]:
    """A ground truth of walls with openings, and a prediction: perturbed, some lost, some extra."""
    gt, pred = [], []
    n = draw(st.integers(1, 6))
    for i in range(n):
        ax, ay = draw(dyadic), draw(dyadic)
        bx, by = ax + draw(st.integers(1, 64)) / 16, ay + draw(st.integers(-32, 32)) / 16
        gt.append(wall(i, ax, ay, bx, by))
        if draw(st.booleans()):
            pred.append(wall(i, ax + draw(dyadic) / 32, ay + draw(dyadic) / 32, bx, by + draw(dyadic) / 64))
    for j in range(draw(st.integers(0, 3))):
        host = gt[draw(st.integers(0, n - 1))]
        t = draw(st.integers(1, 15)) / 16
        x = host["a_x"] + t * (host["b_x"] - host["a_x"])
        y = host["a_y"] + t * (host["b_y"] - host["a_y"])
        cmd = draw(st.sampled_from(["make_door", "make_window"]))
        base = 1000 if cmd == "make_door" else 2000
        gt.append(opening(cmd, base + j, host.id, x, y, 1.0, 0.75, 1.5))
        if draw(st.booleans()):
            pred.append(opening(cmd, base + j, host.id, x + draw(dyadic) / 32, y, 1.0 + draw(dyadic) / 64, 0.75, 1.5))
    for k in range(draw(st.integers(0, 2))):
        pred.append(wall(100 + k, draw(dyadic), draw(dyadic), draw(dyadic) + 0.5, draw(dyadic)))
    return pred, gt


def _figures(pred: list[Entity], gt: list[Entity]) -> dict:
    # F1 must not change at all; distances may move by float noise (door corners use a unit vector).
    s = summary(pred, gt)["layout"]
    return {
        c: (e["f1"], pytest.approx(e["median_cm"], abs=1e-9), pytest.approx(e["p90_cm"], abs=1e-9))
        for c, e in s["classes"].items()
    }


@settings(max_examples=60, deadline=None)
@given(scenes(), st.randoms(use_true_random=False))
def test_permuting_entities_changes_nothing(pair, rnd):
    pred, gt = pair
    p2, g2 = pred[:], gt[:]
    rnd.shuffle(p2)
    rnd.shuffle(g2)
    assert _figures(p2, g2) == _figures(pred, gt)


@settings(max_examples=60, deadline=None)
@given(scenes())
def test_swapping_a_walls_corners_changes_nothing(pair):
    pred, gt = pair
    swap = [
        e.replace(a_x=e["b_x"], a_y=e["b_y"], b_x=e["a_x"], b_y=e["a_y"]) if e.command == "make_wall" else e
        for e in pred
    ]
    assert _figures(swap, gt) == _figures(pred, gt)


@settings(max_examples=60, deadline=None)
@given(scenes(), dyadic, dyadic, dyadic)
def test_translating_both_scenes_changes_nothing(pair, dx, dy, dz):
    pred, gt = pair
    assert _figures(shifted(pred, dx, dy, dz), shifted(gt, dx, dy, dz)) == _figures(pred, gt)


def test_scene_objects_and_entity_lists_give_the_same_result():
    gt = room()
    s1 = evaluate([evaluate_scene(Scene(gt, LANG), Scene(gt, LANG))]).summary()
    assert s1["layout"]["mean"]["avg_f1"] == 1.0 and not math.isnan(s1["layout"]["mean"]["avg_f1"])
