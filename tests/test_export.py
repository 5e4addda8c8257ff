"""Exports: GLB round trip (names, colours, extras), OBJ/PLY/STL watertight after vertex merging, STEP, IFC, CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

import sslang
from sslang.cli import main
from sslang.mesh.compiler import compile_scene

ROOT = Path(__file__).resolve().parents[1]
ALL = ["prim", "curved_wall", "wall_prim", "door_state", "pillar"]
EXT_ARGS = [a for e in ALL for a in ("--ext", e)]


@pytest.fixture(scope="module")
def apartment():
    return compile_scene(sslang.load_language().read_file(ROOT / "examples" / "apartment.ssl"))


def test_glb_round_trip_keeps_names_colours_and_extras(apartment, tmp_path):
    out = apartment.export(tmp_path / "a.glb")
    back = trimesh.load(out)
    assert sorted(back.geometry) == sorted(apartment.nodes)
    g = back.geometry["door_1000"]
    extras = g.metadata["extras"]
    assert extras["command"] == "make_door" and extras["id"] == 1000
    assert extras["params"]["wall1_id"] == 4 + 3  # the bedroom's west wall
    assert list(g.visual.material.baseColorFactor) == list(apartment.nodes["door_1000"].color)
    wall = back.geometry["wall_1"]
    prov = wall.metadata["extras"]["provenance"]
    assert sum(n for _, n, _ in prov) == len(wall.faces)
    assert {label for _, _, label in prov} == {"wall_1", "door_1000"}
    assert back.metadata["sslang"]["language"] == apartment.source.language.hash


@pytest.mark.parametrize("kind", ["obj", "ply", "stl"])
def test_single_mesh_formats_stay_watertight_after_merging(apartment, tmp_path, kind):
    out = apartment.export(tmp_path / f"a.{kind}")
    back = trimesh.load(out, force="mesh", process=True)  # merges vertices
    assert back.is_watertight and back.is_winding_consistent
    assert back.volume == pytest.approx(apartment.mesh().volume, rel=1e-5)


def test_union_mesh_keeps_provenance(apartment):
    mesh = apartment.mesh()
    labels = {apartment.label(int(i)) for i in np.unique(mesh.face_attributes["entity"])}
    assert {"wall_0", "door_1000", "window_2000", "bbox_3004"} <= labels


def test_step_round_trip_volumes_and_names(tmp_path):
    bd = pytest.importorskip("build123d")
    model = compile_scene(sslang.load_language().read_file(ROOT / "examples" / "room.ssl"))
    out = model.export(tmp_path / "room.step")
    back = bd.import_step(str(out))
    kids = {k.label: k for k in back.children}
    assert set(kids) == set(model.nodes)
    for name, node in model.nodes.items():
        assert kids[name].volume / 1e9 == pytest.approx(node.volume, rel=1e-6)  # STEP reads back in mm


def test_ifc_wall_with_opening_has_the_right_volume(tmp_path):
    pytest.importorskip("ifcopenshell")
    import ifcopenshell
    import ifcopenshell.geom

    model = compile_scene(sslang.load_language().read_file(ROOT / "examples" / "room.ssl"))
    out = model.export(tmp_path / "room.ifc")
    f = ifcopenshell.open(str(out))
    assert f.schema == "IFC4"
    assert f.by_type("IfcSIUnit")[0].Prefix is None  # metres
    settings = ifcopenshell.geom.settings()
    settings.set("use-world-coords", True)
    wall = next(w for w in f.by_type("IfcWall") if w.Name == "wall_0")
    assert [r.RelatedOpeningElement.HasFillings[0].RelatedBuildingElement.is_a() for r in wall.HasOpenings] == [
        "IfcDoor"
    ]
    shape = ifcopenshell.geom.create_shape(settings, wall)
    mesh = trimesh.Trimesh(np.array(shape.geometry.verts).reshape(-1, 3), np.array(shape.geometry.faces).reshape(-1, 3))
    expected = 0.2 * (4.0 * 2.5 - 0.9 * 2.0)  # 4 m wall (plus a 0.1 m corner at each end) minus the door
    assert mesh.volume == pytest.approx(expected + 2 * 0.1 * 0.2 * 2.5, rel=1e-6)
    assert mesh.volume == pytest.approx(model.nodes["wall_0"].volume, rel=1e-6)
    assert {w.Name for w in f.by_type("IfcWindow")} == {"window_2000"}


def test_cli_compile_every_format_and_errors(tmp_path):
    r = CliRunner()
    for kind in ("glb", "obj", "ply", "stl"):
        res = r.invoke(
            main, ["compile", str(ROOT / "examples" / "extensions.ssl"), "-o", str(tmp_path / f"x.{kind}"), *EXT_ARGS]
        )
        assert res.exit_code == 0, res.output
    res = r.invoke(main, ["compile", str(ROOT / "examples" / "room.ssl"), "-o", str(tmp_path / "x.glb")])
    assert res.exit_code == 1 and "exists; use --force" in res.output
    bad = tmp_path / "bad.ssl"
    bad.write_text("make_wall, id=0, a_x=0.0\n")
    res = r.invoke(main, ["compile", str(bad), "-o", str(tmp_path / "bad.glb")])
    assert res.exit_code == 1 and "bad.ssl:1:" in res.output and "Traceback" not in res.output
    res = r.invoke(main, ["compile", str(bad), "-o", str(bad), "--force"])
    assert res.exit_code == 1 and "refusing" in res.output
    res = r.invoke(main, ["compile", str(ROOT / "examples" / "room.ssl"), "-o", str(tmp_path / "x.3mf")])
    assert res.exit_code == 2 and "unknown output type" in res.output


def test_cli_compile_warns_with_location(tmp_path):
    scene = tmp_path / "s.ssl"
    scene.write_text(
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=0.0, b_y=0.0, b_z=0.0, height=2.5, "
        "thickness=0.0\nmake_wall, id=1, a_x=0.0, a_y=0.0, a_z=0.0, b_x=3.0, b_y=0.0, b_z=0.0, "
        "height=2.5, thickness=0.0\n"
    )
    res = CliRunner().invoke(main, ["compile", str(scene), "-o", str(tmp_path / "s.glb")])
    assert res.exit_code == 0 and "s.ssl:1:" in res.output and "wall_0: zero-length wall" in res.output
    res = CliRunner().invoke(main, ["compile", str(scene), "-o", str(tmp_path / "t.glb"), "--strict"])
    assert res.exit_code == 1
