"""The CSG compiler: dispatch completeness, per-command golden invariants, robustness, fixtures."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

import sslang
from sslang.errors import SceneError, SslangError
from sslang.language import available_extensions
from sslang.mesh.compiler import CompileOptions, compile_scene, geometry_table
from sslang.mesh.kernel import check_watertight

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
ALL = ["prim", "curved_wall", "wall_prim", "door_state", "pillar"]
FULL = sslang.load_language(ALL)


def wall(i, ax, ay, bx, by, h=2.5, t=0.2, z=0.0):
    return f"make_wall, id={i}, a_x={ax}, a_y={ay}, a_z={z}, b_x={bx}, b_y={by}, b_z={z}, height={h}, thickness={t}"


def compiled(text: str, lang=FULL, **opts):
    return compile_scene(lang.read(text, "test.ssl"), CompileOptions(**opts))


def closed(node) -> bool:
    m = trimesh.Trimesh(node.vertices, node.faces, process=True)
    return bool(m.is_watertight and m.is_winding_consistent and m.volume > 0)


# -- dispatch -------------------------------------------------------------------


def test_every_command_of_every_extension_has_geometry():
    lang = sslang.load_language(list(available_extensions()))
    table = geometry_table(lang)
    assert set(table) == set(lang.commands)
    assert all(callable(fn) for fn in table.values())


def test_door_state_overrides_door_geometry():
    base = geometry_table(sslang.load_language())["make_door"]
    assert geometry_table(sslang.load_language(["door_state"]))["make_door"] is not base


def test_command_without_geometry_is_an_error_naming_it(tmp_path):
    (tmp_path / "stool.lark").write_text(
        '%extend command: make_stool\nmake_stool: "make_stool" arg{"id", ident{"7000"}} arg{"position_x", coord_x}\n'
    )
    lang = sslang.load_language([str(tmp_path / "stool.lark")])
    with pytest.raises(SslangError, match=r"stool.lark:2: command 'make_stool' has no geometry"):
        geometry_table(lang)


def test_user_extension_by_path_brings_its_geometry(tmp_path):
    (tmp_path / "stool.lark").write_text(
        '%extend command: make_stool\nmake_stool: "make_stool" arg{"id", ident{"7000"}} arg{"position_x", coord_x}\n'
    )
    (tmp_path / "stool.py").write_text(
        "from sslang.mesh.geometry import cylinder\n"
        "GEOMETRY = {'make_stool': lambda e, ctx: cylinder((e['position_x'], 0, 0.25), 0.2, 0.5)}\n"
    )
    lang = sslang.load_language([str(tmp_path / "stool.lark")])
    m = compile_scene(lang.read("make_stool, id=7000, position_x=1.0"))
    node = m.nodes["stool_7000"]
    assert node.volume == pytest.approx(math.pi * 0.04 * 0.5, rel=0.01)
    assert node.vertices[:, 0].mean() == pytest.approx(1.0, abs=1e-6)


# -- golden invariants per command ------------------------------------------------


def test_wall_box_volume_bounds_and_genus():
    node = compiled(wall(0, 0.0, 0.0, 4.0, 0.0)).nodes["wall_0"]
    assert node.volume == pytest.approx(4.0 * 0.2 * 2.5)
    assert np.allclose(node.vertices.min(axis=0), [0, -0.1, 0]) and np.allclose(
        node.vertices.max(axis=0), [4, 0.1, 2.5]
    )
    assert len(node.faces) == 12 and node.genus == 0 and closed(node)


def test_zero_thickness_takes_the_default():
    m = compiled(wall(0, 0.0, 0.0, 3.0, 0.0, t=0.0), default_thickness=0.12)
    assert m.nodes["wall_0"].volume == pytest.approx(3.0 * 0.12 * 2.5)


def test_corners_close_walls_at_a_joint_grow_by_half_thickness():
    m = compiled("\n".join([wall(0, 0.0, 0.0, 4.0, 0.0), wall(1, 4.0, 0.0, 4.0, 3.0)]))
    w0 = m.nodes["wall_0"]
    assert w0.vertices[:, 0].max() == pytest.approx(4.1) and w0.vertices[:, 0].min() == pytest.approx(0.0)
    assert m.nodes["wall_1"].vertices[:, 1].min() == pytest.approx(-0.1)


def test_window_makes_a_hole_door_a_notch_with_jambs_labelled():
    text = "\n".join(
        [
            wall(0, 0.0, 0.0, 4.0, 0.0),
            "make_window, id=2000, wall0_id=0, wall1_id=-1, position_x=2.0, position_y=0.0, position_z=1.5, "
            "width=1.0, height=1.0",
            "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=0.8, position_y=0.0, position_z=1.0, "
            "width=0.8, height=2.0",
        ]
    )
    m = compiled(text, lang=sslang.load_language(), door_leaves=False, window_panes=False)
    w = m.nodes["wall_0"]
    assert w.volume == pytest.approx(0.2 * (4.0 * 2.5 - 1.0 - 0.8 * 2.0))
    assert w.genus == 1 and closed(w)
    assert 20 <= len(w.faces) <= 80
    labels = set(m.entity_of_face["wall_0"])
    assert labels == {"wall_0", "window_2000", "door_1000"}
    assert list(m.nodes) == ["wall_0"]  # no leaves, no panes: openings have no node of their own


def test_partition_door_cuts_both_walls_and_has_a_leaf():
    text = "\n".join(
        [
            wall(0, 0.0, 0.0, 4.0, 0.0, t=0.0),
            wall(1, 4.0, 0.15, 0.0, 0.15, t=0.0),
            "make_door, id=1000, wall0_id=0, wall1_id=1, position_x=2.0, position_y=0.075, position_z=1.0, "
            "width=0.9, height=2.0",
        ]
    )
    m = compiled(text)
    for name in ("wall_0", "wall_1"):
        assert m.nodes[name].volume == pytest.approx(0.1 * (4.0 * 2.5 - 0.9 * 2.0))
    leaf = m.nodes["door_1000"]
    assert leaf.volume == pytest.approx((0.9 - 0.01) * 0.04 * (2.0 - 0.01))
    assert m.nodes["door_1000"].vertices[:, 1].mean() == pytest.approx(0.075, abs=1e-6)


def test_open_door_leaf_turns_about_its_hinge():
    base = [
        wall(0, 0.0, 0.0, 4.0, 0.0),
        wall(1, 4.0, 0.0, 4.0, 3.0),
        wall(2, 4.0, 3.0, 0.0, 3.0),
        wall(3, 0.0, 3.0, 0.0, 0.0),
    ]
    door = (
        "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=2.0, position_y=0.0, position_z=1.0, "
        "width=0.9, height=2.0, open_degree=1.5708, hinge_side={}, open_direction={}"
    )
    ys, xs = {}, {}
    for hinge in ("left", "right"):
        for direction in ("in", "out"):
            leaf = compiled("\n".join([*base, door.format(hinge, direction)])).nodes["door_1000"]
            ys[hinge, direction] = leaf.vertices[:, 1].mean()
            xs[hinge, direction] = leaf.vertices[:, 0].mean()
            assert closed(leaf)
    assert ys["left", "in"] > 0.4 and ys["left", "out"] < -0.4  # the room lies at y > 0
    assert abs(xs["left", "in"] - xs["right", "in"]) > 0.8  # the hinges are at opposite jambs


def test_bbox_solid_and_wireframe():
    text = (
        "make_bbox, id=3000, class=bed, position_x=1.0, position_y=2.0, position_z=0.3, angle_z=0.5, "
        "scale_x=2.0, scale_y=1.6, scale_z=0.6"
    )
    solid = compiled(text).nodes["bbox_3000"]
    assert solid.volume == pytest.approx(2.0 * 1.6 * 0.6) and len(solid.faces) == 12
    wire = compiled(text, bbox_style="wireframe").nodes["bbox_3000"]
    assert 0 < wire.volume < 0.1 * solid.volume and wire.genus == 5 and closed(wire)
    assert compiled(text, bbox_style="none").nodes == {}


def test_prims_replace_their_box_and_rotate():
    text = "\n".join(
        [
            "make_bbox, id=3000, class=table, position_x=0.0, position_y=0.0, position_z=0.5, angle_z=0.0, "
            "scale_x=1.0, scale_y=1.0, scale_z=1.0",
            "make_prim, bbox_id=3000, prim_num=0, class=cuboid, center_x=0.0, center_y=0.0, center_z=0.5, "
            "angle_x=0.0, angle_y=0.0, angle_z=0.7854, scale_x=1.0, scale_y=0.1, scale_z=0.1",
            "make_prim, bbox_id=3000, prim_num=1, class=cylinder, center_x=2.0, center_y=0.0, center_z=0.5, "
            "angle_x=1.5708, angle_y=0.0, angle_z=0.0, scale_x=0.2, scale_y=0.2, scale_z=1.0",
        ]
    )
    m = compiled(text)
    node = m.nodes["bbox_3000"]
    cyl = math.pi * 0.1**2 * 1.0 * (32 / (2 * math.pi)) * math.sin(2 * math.pi / 32)  # 32-gon area
    assert node.volume == pytest.approx(0.01 + cyl, rel=1e-3)
    # the cylinder lies along y after turning 90° about x
    assert node.vertices[:, 1].max() == pytest.approx(0.5, abs=1e-3)
    assert set(m.entity_of_face["bbox_3000"]) == {"prim_0", "prim_1"}


def test_curved_wall_wall_prim_and_pillars():
    text = "\n".join(
        [
            wall(0, 0.0, 0.0, 4.0, 0.0),
            "make_wall_prim, wall_id=0, pos_x=2.0, pos_y=0.15, pos_z=1.25, size_x=0.4, size_y=0.2, size_z=2.5",
            "make_curved_wall, id=5000, a_x=0.0, a_y=5.0, a_z=0.0, b_x=4.0, b_y=5.0, b_z=0.0, c1_x=1.0, c1_y=5.0, "
            "c2_x=3.0, c2_y=5.0, height=2.0, thickness=0.2",
            "make_pillar, id=4000, shape=round, position_x=1.0, position_y=2.0, position_z=0.0, width=0.4, height=2.5",
            "make_pillar, id=4001, shape=square, position_x=3.0, position_y=2.0, position_z=0.0, width=0.4, height=2.5",
        ]
    )
    m = compiled(text)
    assert m.nodes["wall_0"].volume == pytest.approx(4 * 0.2 * 2.5 + 0.4 * 0.15 * 2.5)  # overlapping by 5 cm
    assert set(m.entity_of_face["wall_0"]) == {"wall_0", "wall_prim_0"}
    assert m.nodes["curved_wall_5000"].volume == pytest.approx(4.0 * 0.2 * 2.0, rel=1e-3)  # a straight "curve"
    assert m.nodes["pillar_4001"].volume == pytest.approx(0.4 * 0.4 * 2.5)
    assert m.nodes["pillar_4000"].volume == pytest.approx(math.pi * 0.04 * 2.5, rel=0.01)
    assert all(closed(n) for n in m.nodes.values())


def test_slabs_from_closed_loops():
    text = "\n".join(
        [
            wall(0, 0.0, 0.0, 4.0, 0.0),
            wall(1, 4.0, 0.0, 4.0, 3.0),
            wall(2, 4.0, 3.0, 0.0, 3.0),
            wall(3, 0.0, 3.0, 0.0, 0.0),
        ]
    )
    m = compiled(text, slabs=True)
    assert m.nodes["floor_0"].volume == pytest.approx(12 * 0.1)
    assert m.nodes["ceiling_0"].vertices[:, 2].min() == pytest.approx(2.5)


# -- robustness -------------------------------------------------------------------


def test_degenerate_entities_warn_with_their_line_and_the_rest_compiles():
    text = "\n".join(
        [
            wall(0, 0.0, 0.0, 4.0, 0.0),
            wall(1, 1.0, 1.0, 1.0, 1.0),  # zero length
            "make_window, id=2000, wall0_id=0, wall1_id=-1, position_x=2.0, position_y=0.0, position_z=1.5, "
            "width=0.0, height=1.0",  # zero size
            "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=2.0, position_y=3.0, position_z=1.0, "
            "width=0.9, height=2.0",  # 3 m off its wall
            "make_bbox, id=3000, class=bed, position_x=1.0, position_y=2.0, position_z=0.3, angle_z=0.5, "
            "scale_x=0.0, scale_y=1.6, scale_z=0.6",  # zero size
        ]
    )
    m = compiled(text)
    found = {(w.line, w.message.split(":")[0]) for w in m.warnings}
    assert found == {(2, "wall_1"), (3, "window_2000"), (4, "door_1000"), (5, "bbox_3000")}
    assert all(w.severity == "warning" and w.file == "test.ssl" for w in m.warnings)
    assert m.nodes["wall_0"].volume == pytest.approx(4 * 0.2 * 2.5)  # the stray door cut nothing
    with pytest.raises(SceneError, match=r"test.ssl:2:\d+: error: wall_1: zero-length wall"):
        compiled(text, strict=True)


def test_nan_entity_is_reported_not_silently_empty():
    lang = sslang.load_language()
    good = lang.read(wall(0, 0.0, 0.0, 4.0, 0.0))[0]
    bad = good.replace(b_x=float("nan"), id=1)
    m = compile_scene(lang.read(wall(0, 0.0, 0.0, 4.0, 0.0)).replace([good, bad]))
    assert list(m.nodes) == ["wall_0"]
    assert any("wall_1" in w.message for w in m.warnings)


def test_exact_duplicates_merge_and_references_follow():
    text = "\n".join(
        [
            wall(0, 0.0, 0.0, 4.0, 0.0),
            wall(1, 4.0, 0.0, 0.0, 0.0),  # the same wall written backwards
            "make_window, id=2000, wall0_id=1, wall1_id=-1, position_x=2.0, position_y=0.0, position_z=1.5, "
            "width=1.0, height=1.0",
        ]
    )
    m = compiled(text, window_panes=False)
    assert list(m.nodes) == ["wall_0"] and m.nodes["wall_0"].genus == 1
    assert any("duplicates wall_0" in w.message for w in m.warnings)


def test_ase_double_walls_stay_two_walls():
    m = compiled("\n".join([wall(0, 0.0, 0.0, 4.0, 0.0, t=0.0), wall(1, 4.0, 0.146, 0.0, 0.146, t=0.0)]))
    assert list(m.nodes) == ["wall_0", "wall_1"] and not m.warnings


def test_output_is_deterministic():
    text = (ROOT / "examples" / "apartment.ssl").read_text()
    a = compile_scene(sslang.load_language().read(text))
    b = compile_scene(sslang.load_language().read(text))
    assert list(a.nodes) == list(b.nodes)
    for n in a.nodes:
        assert np.array_equal(a.nodes[n].vertices, b.nodes[n].vertices)
        assert np.array_equal(a.nodes[n].faces, b.nodes[n].faces)


def test_check_watertight_catches_collapsing_slivers():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1 - 1e-9, 0, 0]], dtype=float)
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    assert check_watertight({"tet": (v, f)}) == []
    f_sliver = np.array([[0, 2, 4], [4, 2, 1], [0, 4, 3], [4, 1, 3], [1, 2, 3], [0, 3, 2]])
    assert check_watertight({"sliver": (v, f_sliver)}) == ["sliver"]


# -- examples and real files ------------------------------------------------------------


@pytest.mark.parametrize("name,exts", [("room.ssl", []), ("apartment.ssl", []), ("extensions.ssl", ALL)])
def test_examples_compile_clean(name, exts):
    m = compile_scene(sslang.load_language(exts).read_file(ROOT / "examples" / name))
    assert not m.warnings and m.nodes
    assert all(closed(n) for n in m.nodes.values())


def test_extensions_example_uses_every_command():
    scene = FULL.read_file(ROOT / "examples" / "extensions.ssl")
    assert {e.command for e in scene} == set(FULL.commands)


def _fixtures():
    if not SHARED.is_dir():
        return []
    return sorted(
        [*SHARED.glob("fixtures/ase/*/ase_scene_language.txt"), *SHARED.glob("fixtures/released_model_outputs/*.txt")]
    )


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared is absent")
@pytest.mark.parametrize("path", _fixtures(), ids=lambda p: p.name)
def test_real_files_compile(path):
    m = compile_scene(sslang.load_language().read_file(path))
    assert len(m.nodes) >= 10
    walls = [n for n in m.nodes if n.startswith("wall_")]
    assert walls and all(closed(m.nodes[n]) for n in walls)
    u = m.mesh()
    assert u.is_watertight and u.volume > 0


# -- issue 14: valid scenes refused or entities lost --------------------------------------------


@pytest.mark.parametrize("angle", [0.3, 1.5708, -1.5708, 0.0, math.pi / 2, 2.0])
def test_wireframe_boxes_are_watertight_at_any_angle(angle):
    text = (
        f"make_bbox, id=3000, class=bed, position_x=7.6, position_y=2.0, position_z=0.3, angle_z={angle}, "
        "scale_x=2.0, scale_y=1.6, scale_z=0.6"
    )
    wire = compiled(text, bbox_style="wireframe").nodes["bbox_3000"]
    assert closed(wire) and wire.genus == 5
    assert not check_watertight({"w": (wire.vertices, wire.faces)})


def test_the_apartment_compiles_with_wireframe_boxes():
    scene = sslang.load_language().read_file(ROOT / "examples" / "apartment.ssl")
    model = compile_scene(scene, CompileOptions(bbox_style="wireframe"))
    boxes = [n for n in model.nodes if n.startswith("bbox_")]
    assert len(boxes) == len(scene.of("make_bbox")) and all(closed(model.nodes[b]) for b in boxes)


def test_a_thick_wall_with_a_wide_door_at_its_end():
    text = (
        "make_wall, id=0, a_x=0.2, a_y=0.060277045330972, a_z=0.0, b_x=-5.48, b_y=-3.197, b_z=0.0, height=2.7, "
        "thickness=25.6\n"
        "make_door, id=1003, wall0_id=0, wall1_id=-1, position_x=0.2, position_y=0.060277045330972, "
        "position_z=1.5, width=13.095381, height=25.6"
    )
    model = compile_scene(sslang.load_language().read(text, "t.ssl"))
    meshes = {n: (node.vertices, node.faces) for n, node in model.nodes.items()}
    assert not check_watertight(meshes)
    # the wall is there (what the door leaves of it), or named in a warning: never silently gone
    assert "wall_0" in model.nodes or any("wall_0" in d.message for d in model.warnings)


STAIRS = ROOT / "examples" / "stairs" / "stairs.lark"


@pytest.mark.parametrize("x", [-1.5, -0.7, -3.25, -10.1, -0.05, 1.5, 4.2])
@pytest.mark.parametrize("angle", [0.0, 0.3, -2.0])
def test_stairs_compile_at_negative_x(x, angle):
    """Touching boxes share their faces exactly: the box faces are snapped, not centre and size apart
    (centre ± size/2 rounded differently for two steps left faces an ulp apart, on one sign of x)."""
    lang = sslang.load_language([str(STAIRS)])
    text = (
        f"make_stairs, id=6000, position_x={x}, position_y=2.0, position_z=0.0, angle_z={angle}, width=1.0, "
        "run=4.0, rise=2.7, steps=15"
    )
    node = compile_scene(lang.read(text, "s.ssl")).nodes["stairs_6000"]
    assert closed(node) and not check_watertight({"s": (node.vertices, node.faces)})


def test_touching_boxes_share_their_faces_bit_for_bit():
    from sslang.mesh.geometry import box, box_faces, yaw_matrix

    run = 4.0 / 15
    for x0 in (-1.5, 1.5, -7.3):
        for a in (0.0, 0.3):
            ux, uy = math.cos(a), math.sin(a)
            steps = [
                box((x0 + ux * (k + 0.5) * run, 2.0 + uy * (k + 0.5) * run, 0.5), (run, 1.0, 1.0), yaw_matrix(a))
                for k in range(15)
            ]
            for left, right in itertools.pairwise(steps):
                assert box_faces(left)[1][0] == box_faces(right)[0][0]


def test_an_opening_whose_only_host_wall_is_zero_length_is_named():
    text = (
        "make_wall, id=0, a_x=1.0, a_y=1.0, a_z=0.0, b_x=1.0, b_y=1.0, b_z=0.0, height=2.7, thickness=0.0\n"
        "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, position_y=1.0, position_z=1.0, "
        "width=0.9, height=2.0\n"
        "make_window, id=2000, wall0_id=0, wall1_id=0, position_x=1.0, position_y=1.0, position_z=1.5, "
        "width=0.9, height=1.0"
    )
    model = compiled(text)
    assert model.nodes == {}
    msgs = [str(d) for d in model.warnings]
    assert any(m.startswith("test.ssl:2:30: warning: door_1000: its host wall 0 is zero-length") for m in msgs)
    assert any("window_2000: its host wall 0 is zero-length" in m for m in msgs)


def test_compile_of_a_scene_without_solids_is_a_message_not_a_trimesh_error(tmp_path):
    for text in ("", wall(0, 0.0, 0.0, 0.0, 0.0)):
        model = compiled(text)
        for suffix in ("glb", "obj", "ply", "stl"):
            with pytest.raises(SslangError, match="nothing to write"):
                model.export(tmp_path / f"x.{suffix}")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("x0", [-49.0, 0.0, 45.0])
@pytest.mark.parametrize("gap", [1e-6, 3e-6, 5e-5])
def test_a_sliver_left_by_an_opening_is_skipped_by_name_wherever_it_lies(x0, gap):
    text = wall(0, x0, 0.0, x0 + 4, 0.0) + (
        f"\nmake_door, id=1000, wall0_id=0, wall1_id=-1, position_x={x0 + 1.75 - gap / 2!r}, position_y=0.0, "
        f"position_z=1.25, width={4.5 - gap!r}, height=2.5"
    )
    model = compiled(text, door_leaves=False)
    assert model.nodes == {}
    (warning,) = model.warnings
    assert warning.message == "wall_0: what its openings leave of it is thinner than 0.1 mm; skipped"
