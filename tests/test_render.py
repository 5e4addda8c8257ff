"""Pictures: floor plans, comparisons, point overlays and 3D views are written and show the scene."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import sslang
from sslang.cli import main
from sslang.mesh.render import load_points, render_plan

ROOT = Path(__file__).resolve().parents[1]
ALL = ["prim", "curved_wall", "wall_prim", "door_state", "pillar"]


def _pixels(path: Path) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(str(path))


def test_plan_draws_walls_and_compare_draws_two_colours(tmp_path):
    lang = sslang.load_language()
    scene = lang.read_file(ROOT / "examples" / "apartment.ssl")
    one = _pixels(render_plan(scene, tmp_path / "one.png"))
    assert one.shape[0] > 500
    grey = np.all(np.abs(one[..., :3] - np.array([0xB8, 0xB8, 0xB0]) / 255) < 0.02, axis=-1)
    assert grey.mean() > 0.01  # the wall fill is there
    moved = scene.replace(
        [e.replace(position_x=e["position_x"] + 1.0) if e.command == "make_bbox" else e for e in scene]
    )
    two = _pixels(render_plan(scene, tmp_path / "two.png", compare=moved))
    red = (two[..., 0] > 0.7) & (two[..., 1] < 0.4) & (two[..., 2] < 0.4)
    blue = (two[..., 2] > 0.5) & (two[..., 0] < 0.3)
    assert red.mean() > 0.001 and blue.mean() > 0.001


def test_load_points_formats(tmp_path):
    pts = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    np.savetxt(tmp_path / "p.xyz", pts)
    np.savez(tmp_path / "p.npz", points=pts)
    with gzip.open(tmp_path / "p.csv.gz", "wt") as fh:
        fh.write("uid,px_world,py_world,pz_world,extra\n1,0.0,1.0,2.0,9\n2,3.0,4.0,5.0,9\n")
    import trimesh

    trimesh.PointCloud(pts).export(tmp_path / "p.ply")
    for name in ("p.xyz", "p.npz", "p.csv.gz", "p.ply"):
        assert np.allclose(load_points(tmp_path / name), pts), name
    with pytest.raises(sslang.SslangError, match="cannot read a point cloud"):
        (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
        load_points(tmp_path / "bad.csv")


def test_cli_render_plan_points_and_3d(tmp_path):
    r = CliRunner()
    cloud = tmp_path / "c.xyz"
    np.savetxt(cloud, np.random.default_rng(0).uniform([0, 0, 0], [9, 7, 2.7], size=(2000, 3)))
    res = r.invoke(
        main,
        ["render", str(ROOT / "examples" / "apartment.ssl"), "-o", str(tmp_path / "p.png"), "--points", str(cloud)],
    )
    assert res.exit_code == 0, res.output
    args = [a for e in ALL for a in ("--ext", e)]
    res = r.invoke(
        main,
        ["render", str(ROOT / "examples" / "extensions.ssl"), "--view", "3d", "-o", str(tmp_path / "v.png"), *args],
    )
    assert res.exit_code == 0, res.output
    assert _pixels(tmp_path / "v.png")[..., :3].std() > 0.05  # not a blank picture


EXT = ROOT / "tests" / "extensions"


def test_extension_commands_are_drawn_in_their_colour_with_a_legend_and_a_label(tmp_path):
    from matplotlib.figure import Figure

    from sslang.mesh.render import plot_plan

    lang = sslang.load_language([str(EXT / "radiator.lark")])
    scene = lang.read_file(EXT / "room.ssl")
    fig = Figure()
    ax = fig.add_subplot()
    own = plot_plan(ax, scene)
    assert set(own) == {"make_radiator", "make_desk"}
    assert np.allclose(own["make_radiator"], np.array([200, 40, 40]) / 255)  # its COLOR
    assert {t.get_text() for t in ax.texts} >= {"radiator", "desk", "chair"}
    red = [p for p in ax.patches if np.allclose(p.get_edgecolor()[:3], own["make_radiator"])]
    assert len(red) >= 10  # the column radiator's fins and the panel radiator
    png = render_plan(scene, tmp_path / "plan.png")
    px = _pixels(png)[..., :3]
    assert (np.abs(px - np.array([200, 40, 40]) / 255).max(axis=-1) < 0.03).sum() > 50


def test_3d_view_shows_what_hangs_on_a_wall(tmp_path):
    from sslang.mesh.compiler import compile_scene
    from sslang.mesh.render import render_3d, view_triangles

    lang = sslang.load_language([str(EXT / "radiator.lark")])
    scene = lang.read_file(EXT / "room.ssl")
    # Without wall 3 (x = 0), a camera on the -x side looks into the room at wall 1 (x = 5) and the
    # panel radiator hanging on it (the column radiator, seen edge on, is left out).
    scene = scene.replace([e for e in scene if (e.command, e.id) not in (("make_wall", 3), ("make_radiator", 7000))])
    model = compile_scene(scene)
    eye = np.array([-1.0, 0.0, 0.3])
    eye /= np.linalg.norm(eye)
    tris, _colors, names = view_triangles(model, eye)
    edges = np.linalg.norm(tris - np.roll(tris, 1, axis=1), axis=-1).max(axis=1)
    assert edges.max() <= 0.2 + 1e-9  # long wall triangles were split (1/25 of the 5 m scene)
    assert "radiator_7001" in names and "wall_1" in names
    # A wall painted after everything in front of it would hide the radiator (one collection per
    # node, each sorted as a whole, did: 0 red pixels): its red must show.
    png = render_3d(model, tmp_path / "v.png", elev=float(np.degrees(np.arcsin(eye[2]))), azim=180.0)
    px = _pixels(png)[..., :3]
    red = (px[..., 0] > 0.4) & (px[..., 1] < 0.25) & (px[..., 2] < 0.25)
    assert red.sum() > 3000


def test_cli_render_output_must_be_a_picture_file(tmp_path):
    r = CliRunner()
    res = r.invoke(main, ["render", str(ROOT / "examples" / "apartment.ssl"), "-o", str(tmp_path / "plan")])
    assert res.exit_code == 2, res.output
    assert "unknown picture type '' (use .png, .svg, .pdf" in res.stderr and "tmp" not in res.stderr
    assert not list(tmp_path.iterdir())
    res = r.invoke(main, ["render", str(ROOT / "examples" / "apartment.ssl"), "-o", str(tmp_path / "plan.txt")])
    assert res.exit_code == 1 and "refusing to write a picture over a scene file name" in res.stderr


DEGENERATE = (
    "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=0.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
    "make_wall, id=1, a_x=0.0, a_y=0.0, a_z=0.0, b_x=3.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
)


@pytest.mark.parametrize("view", ["plan", "3d"])
def test_cli_render_warns_about_degenerate_entities_and_strict_fails_in_every_view(tmp_path, view):
    scene = tmp_path / "degen.ssl"
    scene.write_text(DEGENERATE)
    r = CliRunner()
    res = r.invoke(main, ["render", str(scene), "--view", view, "-o", str(tmp_path / "a.png")])
    assert res.exit_code == 0, res.output
    assert "degen.ssl:1:49: warning: wall_0: zero-length wall" in res.stderr
    res = r.invoke(main, ["render", str(scene), "--view", view, "-o", str(tmp_path / "b.png"), "--strict"])
    assert res.exit_code == 1, res.output
    assert "degen.ssl:1:49: error: wall_0: zero-length wall" in res.stderr and not (tmp_path / "b.png").exists()


def test_cli_render_strict_covers_the_compared_scene_and_scene_folders(tmp_path):
    from sslang.synth.dataset import scene_dir, synthesize

    scene = tmp_path / "degen.ssl"
    scene.write_text(DEGENERATE)
    r = CliRunner()
    apt = str(ROOT / "examples" / "apartment.ssl")
    res = r.invoke(main, ["render", apt, "--compare", str(scene), "-o", str(tmp_path / "c.png"), "--strict"])
    assert res.exit_code == 1 and "degen.ssl:1:49: error" in res.stderr
    data = tmp_path / "d"
    synthesize(data, 1, seed=2, points=False, progress=False)
    folder = scene_dir(data, 0)
    (folder / "ase_scene_language.txt").write_text(DEGENERATE)
    res = r.invoke(main, ["render", str(folder), "-o", str(tmp_path / "f.png")])
    assert res.exit_code == 0 and "warning: wall_0: zero-length wall" in res.stderr
    res = r.invoke(main, ["render", str(folder), "-o", str(tmp_path / "g.png"), "--strict"])
    assert res.exit_code == 1 and "error: wall_0: zero-length wall" in res.stderr


@pytest.mark.parametrize("view", ["plan", "3d"])
@pytest.mark.parametrize("thickness", ["nan", "-1", "0"])
def test_cli_render_refuses_a_bad_thickness_in_every_view(tmp_path, view, thickness):
    apt = str(ROOT / "examples" / "apartment.ssl")
    args = ["render", apt, "--view", view, "--thickness", thickness, "-o", str(tmp_path / "p.png")]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2 and "'default_thickness' must be > 0" in res.stderr
    assert not (tmp_path / "p.png").exists()


def test_cli_render_says_which_options_the_plan_does_not_draw(tmp_path):
    apt = str(ROOT / "examples" / "apartment.ssl")
    r = CliRunner()
    res = r.invoke(main, ["render", "--help"])
    for opt in ("--no-leaves", "--no-panes", "--slabs"):
        assert "3d view only" in res.output.split(opt, 1)[1].split("--", 1)[0], opt
    for opt in ("--thickness", "--bboxes"):  # the plan draws walls and boxes with them
        assert "3d view only" not in res.output.split(opt, 1)[1].split("--", 1)[0], opt
    res = r.invoke(main, ["render", apt, "--thickness", "0.5", "--slabs", "-o", str(tmp_path / "p.png")])
    assert res.exit_code == 0 and "warning: --slabs: 3d view only" in res.stderr
    res = r.invoke(main, ["render", apt, "-o", str(tmp_path / "thin.png")])
    assert res.exit_code == 0
    thin, thick = (tmp_path / "thin.png").read_bytes(), (tmp_path / "p.png").read_bytes()
    assert thin != thick  # 0.5 m walls are drawn thicker than the default 0.1 m
    res = r.invoke(main, ["render", apt, "--view", "3d", "--slabs", "-o", str(tmp_path / "v.png")])
    assert res.exit_code == 0 and "3d view only" not in res.stderr
    res = r.invoke(main, ["render", apt, "--view", "3d", "--points", apt, "-o", str(tmp_path / "w.png")])
    assert res.exit_code == 2 and "draw on floor plans only" in res.stderr
