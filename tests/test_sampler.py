"""The scene sampler: valid, reproducible, ASE-like scenes for every selection of extensions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Point, Polygon

from sslang import SslangError, load_language
from sslang.mesh.compiler import CompileOptions, compile_scene
from sslang.synth.plan import APARTMENT_PLAN
from sslang.synth.sampler import SampleOptions, sample_scene, sampler_table
from sslang.synth.walk import rooms_of

ROOT = Path(__file__).resolve().parents[1]
N = 24  # scenes per statistical check
# The statistical checks here encode the apartment style's layouts (grids of small rooms, some
# diagonal walls, 0.15 m partitions); the ase style's are in tests/test_synth_ase.py.
APARTMENT = SampleOptions(plan=APARTMENT_PLAN)


@pytest.fixture(scope="module")
def base_scenes(base):
    return [sample_scene(base, 11, k, APARTMENT) for k in range(N)]


@pytest.fixture(scope="module")
def full_scenes(full):
    return [sample_scene(full, 12, k, APARTMENT) for k in range(12)]


def test_every_command_has_a_sampler(full):
    assert list(sampler_table(full)) == list(full.order)


def test_a_command_without_sampler_is_an_error_naming_it(tmp_path):
    (tmp_path / "stool.lark").write_text(
        '%extend command: make_stool\nmake_stool: "make_stool" arg{"id", ident{"8000"}} arg{"height", length}\n'
    )
    (tmp_path / "stool.py").write_text("GEOMETRY = {'make_stool': None}\n")  # geometry, but no SAMPLER
    lang = load_language([str(tmp_path / "stool.lark")])
    with pytest.raises(SslangError, match=r"stool\.lark:\d+: command 'make_stool' has no sampler"):
        sample_scene(lang, 0, 0)


def test_the_user_extension_example_samples_its_command():
    lang = load_language([str(ROOT / "examples" / "stairs" / "stairs.lark")])
    scenes = [sample_scene(lang, 1, k) for k in range(20)]
    flights = [e for s in scenes for e in s.of("make_stairs")]
    assert flights, "the stairs sampler never placed a flight in 20 scenes"
    for s in scenes:
        assert lang.read(s.write()) == s
    # Flights climb along each of the four quarter turns, from the middle of their bottom step's
    # outer edge: the start lies on the edge of the flight's plan, its top at the far end.
    turns = {round(f["angle_z"] / (math.pi / 2)) % 4 for f in flights}
    assert len(turns) >= 3, turns
    for s in scenes:
        for f in s.of("make_stairs"):
            node = compile_scene(s).nodes[f"stairs_{f['id']}"]
            lo, hi = node.vertices.min(0), node.vertices.max(0)
            extent = sorted(hi[:2] - lo[:2])
            assert extent == pytest.approx([f["width"], f["run"]], abs=1e-5)
            u = np.array([math.cos(f["angle_z"]), math.sin(f["angle_z"])])
            start = np.array([f["position_x"], f["position_y"]])
            mid = (lo[:2] + hi[:2]) / 2
            assert np.allclose(start + u * f["run"] / 2, mid, atol=1e-5)


def test_same_seed_same_scene_and_other_seeds_differ(base, full):
    for lang in (base, full):
        a, b = sample_scene(lang, 3, 1), sample_scene(lang, 3, 1)
        assert a.write() == b.write()
        assert a.write() != sample_scene(lang, 3, 2).write() != sample_scene(lang, 4, 1).write()


@pytest.mark.parametrize("which", ["base", "full"])
def test_scenes_read_back_tokenize_and_compile_watertight(which, base_scenes, full_scenes):
    scenes = base_scenes if which == "base" else full_scenes
    for s in scenes:
        lang = s.language
        text = s.write()
        assert lang.read(text) == s  # what `sslang check` runs, strict
        assert not lang.read(text).warnings
        assert len(lang.tokenizer("native").tokenize(s)) <= 2048
        for align in ("center", "inside"):
            compile_scene(s, CompileOptions(wall_alignment=align))  # raises unless every node is watertight


def test_ase_conventions(base_scenes):
    for s in base_scenes:
        walls, doors, windows, boxes = (s.of(c) for c in ("make_wall", "make_door", "make_window", "make_bbox"))
        assert [w.id for w in walls] == list(range(len(walls)))
        assert [d.id for d in doors] == list(range(1000, 1000 + len(doors)))
        assert [w.id for w in windows] == list(range(2000, 2000 + len(windows)))
        assert [b.id for b in boxes] == list(range(3000, 3000 + len(boxes)))
        assert len({w["height"] for w in walls}) == 1 and 2.4 <= walls[0]["height"] <= 3.5
        assert all(w["thickness"] == 0.0 and w["a_z"] == 0.0 == w["b_z"] for w in walls)
        by_id = {w.id: w for w in walls}
        for o in doors + windows:
            w0 = by_id[o["wall0_id"]]
            c = np.array([o["position_x"], o["position_y"]])
            assert math.isclose(o["position_z"], o["height"] / 2, abs_tol=1e-5) or o.command == "make_window"
            if o["wall1_id"] == -1:
                assert _line_distance(c, w0) < 1e-5  # on its (outside) wall
            else:
                w1 = by_id[o["wall1_id"]]
                assert o.command == "make_door" and w0.id != w1.id
                assert _parallel(w0, w1)
                assert _line_distance(c, w0) == pytest.approx(0.075, abs=1e-4)
                assert _line_distance(c, w1) == pytest.approx(0.075, abs=1e-4)


def test_layout_statistics(base_scenes):
    n_rooms = [len(rooms_of(s)) for s in base_scenes]
    assert min(n_rooms) >= 1 and max(n_rooms) <= 10 and max(n_rooms) - min(n_rooms) >= 4
    shapes = [len(poly.exterior.coords) - 1 for s in base_scenes for poly, _ in rooms_of(s)]
    assert sum(k >= 6 for k in shapes) >= 3  # L and U shaped rooms
    diagonal = sum(
        1
        for s in base_scenes
        for w in s.of("make_wall")
        if min(abs(w["b_x"] - w["a_x"]), abs(w["b_y"] - w["a_y"])) > 1e-3
    )
    assert diagonal >= 3  # some non-Manhattan walls
    for s in base_scenes:
        rooms = rooms_of(s)
        per_room_doors = [0] * len(rooms)
        per_room_windows = [0] * len(rooms)
        room_of = {wid: k for k, (_, ids) in enumerate(rooms) for wid in ids}
        for d in s.of("make_door"):
            for key in ("wall0_id", "wall1_id"):
                if d[key] != -1:
                    per_room_doors[room_of[d[key]]] += 1
        for w in s.of("make_window"):
            per_room_windows[room_of[w["wall0_id"]]] += 1
        if len(rooms) > 1:
            assert min(per_room_doors) >= 1, "a room nobody can enter"
        assert max(per_room_windows) <= 8 and max(per_room_doors) <= 8


def test_objects_do_not_interpenetrate_and_stand_plausibly(base_scenes):
    against, chairs_at_tables, chairs, on_top = 0, 0, 0, 0
    for s in base_scenes:
        boxes = s.of("make_bbox")
        fps = [_footprint(b) for b in boxes]
        zs = [(b["position_z"] - b["scale_z"] / 2, b["position_z"] + b["scale_z"] / 2) for b in boxes]
        floors = [poly for poly, _ in rooms_of(s)]
        for i, b in enumerate(boxes):
            assert any(f.buffer(1e-4).contains(fps[i]) for f in floors), f"{b} is not inside a room"
            for j in range(i):
                dz = min(zs[i][1], zs[j][1]) - max(zs[i][0], zs[j][0])
                if dz > 1e-5:
                    assert fps[i].intersection(fps[j]).area * dz < 1e-6, (boxes[i], boxes[j])
            if b["class"] in ("bed",) or (b["class"] == "cabinet" and b["scale_z"] > 1.8):
                d = min(_line_distance(np.array([b["position_x"], b["position_y"]]), w) for w in s.of("make_wall"))
                against += d == pytest.approx(b["scale_y"] / 2 + 0.02, abs=1e-3)
            if b["class"] == "chair":
                chairs += 1
                chairs_at_tables += any(
                    boxes[j]["class"] == "table" and fps[j].distance(fps[i]) < 0.45 for j in range(len(boxes))
                )
            if (
                zs[i][0] > 0.05
                and b["scale_z"] < 0.6
                and b["class"] not in ("picture_frame_or_painting", "mirror", "clock")
            ):
                on_top += any(abs(zs[j][1] - zs[i][0]) < 1e-4 and fps[j].contains(fps[i]) for j in range(len(boxes)))
    assert against >= N // 2  # beds and wardrobes stand against walls
    assert chairs_at_tables >= chairs // 3
    assert on_top >= N // 2  # small things stand on tables and cabinets


def test_extension_entities(full_scenes):
    seen = {c: 0 for c in ("make_prim", "make_curved_wall", "make_wall_prim", "make_pillar")}
    for s in full_scenes:
        for c in seen:
            seen[c] += len(s.of(c))
        boxes = {b.id: b for b in s.of("make_bbox")}
        parts: dict[int, list] = {}
        for p in s.of("make_prim"):
            parts.setdefault(p["bbox_id"], []).append(p)
        for bid, ps in parts.items():
            b = boxes[bid]
            assert b["class"] in ("table", "chair", "sofa")
            lo, hi = _prims_extent(b, ps)
            half = np.array([b["scale_x"], b["scale_y"], b["scale_z"]]) / 2
            assert np.allclose(lo, -half, atol=2e-5) and np.allclose(hi, half, atol=2e-5), b
        for d in s.of("make_door"):
            assert 0.0 <= d["open_degree"] <= 1.66
            if d["wall1_id"] != -1:
                assert d["open_degree"] >= 1.3  # doors on the way stand open
        fps = [_footprint(b) for b in s.of("make_bbox")]
        for p in s.of("make_pillar"):
            c = Point(p["position_x"], p["position_y"]).buffer(p["width"] / 2)
            assert all(c.intersection(f).area < 1e-6 for f in fps)
    assert all(v > 0 for v in seen.values()), seen


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 10**6))
def test_any_seed_gives_a_valid_scene(seed, index):
    lang = load_language()
    s = sample_scene(lang, seed, index)
    assert lang.read(s.write()) == s
    assert len(lang.tokenizer("native").tokenize(s)) <= 2048
    assert 1 <= len(rooms_of(s)) <= 10


def _footprint(b) -> Polygon:
    c, s = math.cos(b["angle_z"]), math.sin(b["angle_z"])
    hx, hy = b["scale_x"] / 2, b["scale_y"] / 2
    return Polygon(
        [
            (x * c - y * s + b["position_x"], x * s + y * c + b["position_y"])
            for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))
        ]
    )


def _prims_extent(b, parts) -> tuple[np.ndarray, np.ndarray]:
    c, s = math.cos(b["angle_z"]), math.sin(b["angle_z"])
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for p in parts:
        dx, dy = p["center_x"] - b["position_x"], p["center_y"] - b["position_y"]
        local = np.array([dx * c + dy * s, -dx * s + dy * c, p["center_z"] - b["position_z"]])
        half = np.array([p["scale_x"], p["scale_y"], p["scale_z"]]) / 2
        assert abs(p["angle_z"] - b["angle_z"]) < 1e-9 and p["angle_x"] == p["angle_y"] == 0.0
        lo, hi = np.minimum(lo, local - half), np.maximum(hi, local + half)
    return lo, hi


def _line_distance(p: np.ndarray, w) -> float:
    a, b = np.array([w["a_x"], w["a_y"]]), np.array([w["b_x"], w["b_y"]])
    u = (b - a) / np.linalg.norm(b - a)
    q = p - a
    return abs(float(u[0] * q[1] - u[1] * q[0]))


def _parallel(w0, w1) -> bool:
    u0 = np.array([w0["b_x"] - w0["a_x"], w0["b_y"] - w0["a_y"]])
    u1 = np.array([w1["b_x"] - w1["a_x"], w1["b_y"] - w1["a_y"]])
    u0, u1 = u0 / np.linalg.norm(u0), u1 / np.linalg.norm(u1)
    return abs(float(u0[0] * u1[1] - u0[1] * u1[0])) < 1e-6
