"""Scoring derived from declarations and geometry: every command is scored or said not to be,
METRIC overrides, and the sparse matching of large classes (exact on what remains)."""

from __future__ import annotations

import math
import random
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sslang import Entity, Scene, load_language
from sslang.cli import main
from sslang.mesh.geometry import box, cylinder, yaw_matrix
from sslang.metrics import THRESHOLDS_CM, evaluate, evaluate_scene, match_layout
from sslang.metrics import matching as matching_module
from sslang.metrics.scoring import oriented_box, scoring

ROOT = Path(__file__).resolve().parents[1]
EXT_DIR = ROOT / "tests" / "extensions"
LARK = str(EXT_DIR / "radiator.lark")


def run(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_kinds_follow_the_declarations():
    sc = scoring(load_language([LARK, "pillar", "prim", "curved_wall", "wall_prim"]))
    # the paper's and the bundled definitions
    assert [sc.kind(c) for c in ("make_wall", "make_door", "make_window", "make_bbox")] == [
        "layout",
        "layout",
        "layout",
        "object",
    ]
    assert sc.kind("make_curved_wall") == sc.kind("make_wall_prim") == sc.kind("make_pillar") == "layout"
    assert sc.kind("make_prim") == "parts"
    # derived: a radiator refers to a wall (layout), a desk does not (object)
    assert sc.kind("make_radiator") == "layout" and sc.kind("make_desk") == "object"
    assert sc.class_name == {"make_radiator": "radiator", "make_desk": "desk"}
    assert sc.not_scored == {}


def test_the_default_box_is_the_oriented_box_of_the_geometry():
    parts = [box((1.0, 2.0, 0.5), (2.0, 1.0, 1.0), yaw_matrix(0.4)), cylinder((1.0, 2.0, 1.5), 0.2, 1.0)]
    c, r, s = oriented_box(parts)
    assert np.allclose(c, [1.0, 2.0, 1.0]) and np.allclose(s, [2.0, 1.0, 2.0])
    assert math.isclose(math.atan2(r[1, 0], r[0, 0]), 0.4, abs_tol=1e-6)


def _room(lang) -> Scene:
    return lang.read_file(EXT_DIR / "room.ssl")


def test_removing_the_new_entities_lowers_the_score():
    lang = load_language([LARK])
    gt = _room(lang)
    full = evaluate([evaluate_scene(gt, gt)]).summary()
    assert full["layout"]["classes"]["radiator"]["avg_f1"] == 1.0
    assert full["objects"]["classes"]["desk"]["avg_f1"] == 1.0
    pred = [e for e in gt if e.command not in ("make_radiator", "make_desk")]
    less = evaluate([evaluate_scene(pred, gt)]).summary()
    assert less["layout"]["classes"]["radiator"]["f1"] == [0.0] * 16
    assert less["layout"]["mean"]["avg_f1"] < full["layout"]["mean"]["avg_f1"]
    assert less["objects"]["classes"]["desk"]["f1"] == [0.0, 0.0]


def test_a_moved_radiator_scores_by_its_corner_distance():
    lang = load_language([LARK])
    gt = _room(lang)
    pred = [e.replace(position_x=e["position_x"] + 0.04) if e.command == "make_radiator" else e for e in gt]
    m = match_layout(pred, gt)  # without the derived geometry: no radiator class at all
    assert "radiator" not in m
    s = evaluate([evaluate_scene(Scene(pred, lang), gt)]).summary()["layout"]["classes"]["radiator"]
    i3, i5 = THRESHOLDS_CM.index(3), THRESHOLDS_CM.index(5)
    assert s["f1"][i3] == 0.0 and s["f1"][i5] == 1.0  # 4 cm: fails at 3 cm, passes at 5 cm
    assert s["median_cm"] == pytest.approx(4.0, abs=1e-3)


def _ext_with(tmp_path: Path, metric: str) -> str:
    folder = tmp_path / "ext"
    folder.mkdir(exist_ok=True)
    for f in EXT_DIR.glob("radiator*"):
        shutil.copy(f, folder / f.name)
    with open(folder / "radiator.py", "a") as f:
        f.write("\n" + metric + "\n")
    return str(folder / "radiator.lark")


def test_metric_none_is_not_scored_and_the_report_says_so(tmp_path):
    lark = _ext_with(tmp_path, 'METRIC = {"make_desk": None}')
    lang = load_language([lark])
    assert scoring(lang).not_scored == {"make_desk": "its module's METRIC maps it to None"}
    gt = lang.read_file(EXT_DIR / "room.ssl")
    s = evaluate([evaluate_scene(gt, gt)]).summary()
    assert "desk" not in s["objects"]["classes"]
    why = "its module's METRIC maps it to None"
    assert s["not_scored"] == {"make_desk": {"reason": why, "n_gt": 1, "n_pred": 1, "scenes": 1}}
    r = run("eval", "--ext", lark, EXT_DIR / "room.ssl", EXT_DIR / "room.ssl")
    assert r.exit_code == 0, r.output
    assert f"Not scored:\n  make_desk: 1 in ground truth, 1 predicted, in 1 scene ({why})" in r.stdout


def test_metric_kind_and_custom_points(tmp_path):
    lark = _ext_with(
        tmp_path,
        "import numpy as _np\n"
        "from sslang.metrics.scoring import Metric\n"
        "def _centre(e, ctx):\n"
        "    return _np.array([[e['position_x'], e['position_y'], e['position_z']]])\n"
        'METRIC = {"make_desk": "layout", "make_radiator": Metric("layout", points=_centre, name="heater")}',
    )
    sc = scoring(load_language([lark]))
    assert sc.kind("make_desk") == "layout" and sc.class_name["make_radiator"] == "heater"
    lang = load_language([lark])
    gt = lang.read_file(EXT_DIR / "room.ssl")
    pred = Scene(
        [e.replace(position_z=e["position_z"] + 0.02) if e.command == "make_radiator" else e for e in gt], lang
    )
    s = evaluate([evaluate_scene(pred, gt)]).summary()["layout"]["classes"]
    assert s["heater"]["median_cm"] == pytest.approx(2.0, abs=1e-6)
    assert "desk" in s


def test_a_metric_that_raises_is_located(tmp_path):
    lark = _ext_with(
        tmp_path,
        "from sslang.metrics.scoring import Metric\n"
        "def _bad(e, ctx):\n"
        "    return e['nope']\n"
        'METRIC = {"make_radiator": Metric("layout", points=_bad)}',
    )
    r = run("eval", "--ext", lark, EXT_DIR / "room.ssl", EXT_DIR / "room.ssl")
    assert r.exit_code == 1
    assert "room.ssl:8:1: error: make_radiator 7000: METRIC points raised KeyError" in r.stderr
    assert "Traceback" not in r.output


def test_a_command_without_geometry_is_not_scored(tmp_path):
    lark = _ext_with(tmp_path, 'GEOMETRY = {"make_radiator": None, "make_desk": desk}')
    sc = scoring(load_language([lark]))
    assert "make_radiator" in sc.not_scored and "no geometry" in sc.not_scored["make_radiator"]


def test_the_paper_commands_ignore_a_metric_override(tmp_path):
    lark = _ext_with(tmp_path, 'METRIC = {"make_wall": None, "make_bbox": None}')
    sc = scoring(load_language([lark]))
    assert sc.kind("make_wall") == "layout" and sc.kind("make_bbox") == "object" and sc.not_scored == {}


# -- large classes: the sparse route ---------------------------------------------------------------

BASE = load_language()


def _walls_and_boxes(rng: random.Random, n: int, jitter: float) -> tuple[list[Entity], list[Entity]]:
    gt, pred = [], []
    for i in range(n):
        x, y = rng.uniform(-40, 40), rng.uniform(-40, 40)
        a = rng.uniform(0, math.pi)
        ln = rng.uniform(0.5, 3.0)
        w = dict(a_x=x, a_y=y, a_z=0.0, b_x=x + ln * math.cos(a), b_y=y + ln * math.sin(a), b_z=0.0, height=2.5)
        gt.append(Entity.make(BASE, "make_wall", id=i, thickness=0.0, **{k: round(v, 4) for k, v in w.items()}))
        b = dict(position_x=x, position_y=y, position_z=0.5, angle_z=a, scale_x=0.8, scale_y=0.6, scale_z=1.0)
        gt.append(
            Entity.make(BASE, "make_bbox", id=3000 + i, **{"class": "chair"}, **{k: round(v, 4) for k, v in b.items()})
        )
        if rng.random() < 0.1:
            continue  # lost in the prediction
        d = {k: round(v + rng.gauss(0, jitter), 4) for k, v in w.items() if k.endswith(("_x", "_y"))}
        pred.append(gt[-2].replace(**d))
        pred.append(gt[-1].replace(position_x=round(x + rng.gauss(0, jitter), 4)))
    return pred, gt


def test_sparse_matching_gives_the_dense_f1_at_every_threshold(monkeypatch):
    pred, gt = _walls_and_boxes(random.Random(7), 300, 0.03)
    dense = evaluate([evaluate_scene(pred, gt)]).summary()
    monkeypatch.setattr(matching_module, "DENSE_PAIRS", 0)
    import sslang.metrics.layout as layout_module
    import sslang.metrics.objects as objects_module

    monkeypatch.setattr(layout_module, "DENSE_PAIRS", 0)
    monkeypatch.setattr(objects_module, "DENSE_PAIRS", 0)
    sparse = evaluate([evaluate_scene(pred, gt)]).summary()
    for group, cls in (("layout", "wall"), ("objects", "chair")):
        assert sparse[group]["classes"][cls]["f1"] == pytest.approx(dense[group]["classes"][cls]["f1"]), group
        assert sparse[group]["classes"][cls]["n_gt"] == 300
