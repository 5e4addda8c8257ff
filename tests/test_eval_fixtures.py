"""A real number: the released model's greedy output on ASE scene 0 against its ground truth.

The figures are asserted as computed by sslang.metrics and re-derived here independently: quads
built by hand from the parsed values, every corner permutation and every one-to-one assignment
enumerated by brute force (no scipy, no sslang.metrics geometry).
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import pytest

from sslang import load_language
from sslang.metrics import THRESHOLDS_CM, evaluate_paths

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PRED = SHARED / "fixtures" / "released_model_outputs" / "ase_0_topp_0.0.txt"
GT = SHARED / "fixtures" / "ase" / "scene_0" / "ase_scene_language.txt"
pytestmark = pytest.mark.skipif(not (PRED.is_file() and GT.is_file()), reason="../shared fixtures absent")


def _quads(scene) -> dict[str, list[list[tuple[float, float, float]]]]:
    walls = {e.id: e for e in scene if e.command == "make_wall"}
    out: dict[str, list] = {"wall": [], "door": [], "window": []}
    for e in scene:
        p = e.params
        if e.command == "make_wall":
            a, b, h = (p["a_x"], p["a_y"], p["a_z"]), (p["b_x"], p["b_y"], p["b_z"]), p["height"]
            out["wall"].append([a, b, (b[0], b[1], b[2] + h), (a[0], a[1], a[2] + h)])
        elif e.command in ("make_door", "make_window"):
            w = walls[p["wall0_id"]]
            dx, dy = w["b_x"] - w["a_x"], w["b_y"] - w["a_y"]
            n = math.hypot(dx, dy)
            ux, uy = dx / n * p["width"] / 2, dy / n * p["width"] / 2
            x, y, z, hh = p["position_x"], p["position_y"], p["position_z"], p["height"] / 2
            out[e.command[5:]].append(
                [(x - ux, y - uy, z - hh), (x + ux, y + uy, z - hh), (x + ux, y + uy, z + hh), (x - ux, y - uy, z + hh)]
            )
    return out


def _entity_distance(q: list, r: list) -> float:
    best = None
    for perm in itertools.permutations(range(4)):
        d = [math.dist(q[i], r[perm[i]]) for i in range(4)]
        if best is None or sum(d) < best[0] - 1e-12:
            best = (sum(d), max(d))
    return best[1]


def _brute_force_match(d: list[list[float]]) -> list[float]:
    """Matched distances of the assignment of minimum total (square matrices here)."""
    n = len(d)
    best = min(itertools.permutations(range(n)), key=lambda p: sum(d[i][p[i]] for i in range(n)))
    return [d[i][best[i]] for i in range(n)]


def test_released_greedy_output_on_ase_scene_0():
    ev = evaluate_paths(PRED, GT)
    s = ev.summary()
    lay = s["layout"]
    i5 = THRESHOLDS_CM.index(5)
    c = lay["classes"]
    assert [c[k]["n_gt"] for k in ("wall", "door", "window")] == [8, 3, 4]
    assert [c[k]["n_pred"] for k in ("wall", "door", "window")] == [8, 3, 4]
    # F1 @ 5 cm: 6 of 8 walls, 3 of 3 doors, 3 of 4 windows
    assert [c[k]["f1"][i5] for k in ("wall", "door", "window")] == [0.75, 1.0, 0.75]
    assert lay["mean"]["f1"][i5] == pytest.approx(5 / 6)
    # Average F1 over the 16 thresholds: walls 78/128, doors 38/48, windows 48/64
    assert c["wall"]["avg_f1"] == pytest.approx(78 / 128)
    assert c["door"]["avg_f1"] == pytest.approx(38 / 48)
    assert c["window"]["avg_f1"] == pytest.approx(0.75)
    assert lay["mean"]["avg_f1"] == pytest.approx((78 / 128 + 38 / 48 + 0.75) / 3)  # 0.7170
    assert [round(c[k]["median_cm"], 2) for k in ("wall", "door", "window")] == [4.53, 4.30, 3.60]
    assert [round(c[k]["p90_cm"], 1) for k in ("wall", "door", "window")] == [155.3, 4.6, 6.5]
    # ASE ground truth has no boxes: objects are not scored (38 predicted boxes are ignored).
    assert s["objects"]["scored_scenes"] == 0 and s["objects"]["classes"] == {}

    # Independently: brute-force corners and assignment give the same matched distances.
    lang = load_language()
    qp, qg = _quads(lang.read_file(PRED)), _quads(lang.read_file(GT))
    for cls in ("wall", "door", "window"):
        d = [[_entity_distance(a, b) for b in qg[cls]] for a in qp[cls]]
        expected = sorted(_brute_force_match(d))
        got = sorted(ev.scenes[0].layout[cls].values.tolist())
        assert got == pytest.approx(expected, abs=1e-12), cls
        f1 = [2 * sum(x <= t / 100 + 1e-9 for x in expected) / (len(qp[cls]) + len(qg[cls])) for t in THRESHOLDS_CM]
        assert c[cls]["f1"] == pytest.approx(f1)
