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
