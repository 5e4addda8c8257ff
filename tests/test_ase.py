"""ASE folders: the same readers for real ASE files and generated ones; PLY, XYZ and NPZ clouds."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from sslang import SslangError, load_language
from sslang.ase import (
    Confidence,
    PointCloud,
    load_points,
    load_scene_folder,
    read_points,
    read_trajectory,
    write_points,
    write_trajectory,
)
from sslang.synth.raycast import RayCaster, embree_available
from sslang.synth.sampler import scene_rng
from sslang.synth.scan import scan_folder
from sslang.synth.simulate import APARTMENT_SIM, simulate_points
from sslang.synth.stats import dataset_stats
from sslang.synth.walk import APARTMENT_WALK, rooms_of, walkthrough

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SCENE_0 = SHARED / "fixtures" / "ase" / "scene_0"
needs_scene_0 = pytest.mark.skipif(not SCENE_0.is_dir(), reason="../shared/fixtures/ase/scene_0 is absent")


@needs_scene_0
def test_the_real_ase_folder_reads():
    f = load_scene_folder(SCENE_0)
    assert len(f.scene.of("make_wall")) == 8 and f.points is None
    t = f.trajectory
    assert len(t) == 350 and t.graph_uid == "simulated"
    assert np.all(np.diff(t.timestamps_us) == 100_000)
    assert np.allclose(np.linalg.norm(t.quaternions, axis=1), 1.0)
    assert t.positions[0].tolist() == [1.512153615099417, 3.8880719330446656, 1.4342093633104345]
    # the device looks horizontally (its z axis) with its x axis down, as our walker's does
    r = t.rotations()
    assert np.mean(r[:, 2, 0] < -0.5) > 0.8 and np.mean(np.abs(r[:, 2, 2]) < 0.6) > 0.8


@needs_scene_0
def test_trajectory_round_trips_ase_bytes(tmp_path):
    t = read_trajectory(SCENE_0 / "trajectory.csv")
    write_trajectory(tmp_path / "trajectory.csv", t)
    assert (tmp_path / "trajectory.csv").read_bytes() == (SCENE_0 / "trajectory.csv").read_bytes()


@needs_scene_0
@pytest.mark.skipif(not embree_available(), reason="embreex is not installed")
def test_ase_ground_truth_can_be_walked_and_observed():
    scene = load_language().read_file(SCENE_0 / "ase_scene_language.txt")
    t = walkthrough(scene, np.random.default_rng(0), APARTMENT_WALK)  # the loop walk visits every room
    from shapely import contains_xy

    assert all(contains_xy(p, t.positions[:, 0], t.positions[:, 1]).any() for p, _ in rooms_of(scene))
    cloud = simulate_points(scene, t, scene_rng(0, 0, 3), APARTMENT_SIM).filtered()
    assert len(cloud) > 20_000


@needs_scene_0
@pytest.mark.skipif(not embree_available(), reason="embreex is not installed")
def test_the_real_scene_scanned_along_its_real_trajectory(tmp_path):
    # how the shipped model is evaluated: real ground truth, real walk, our ase scanner
    out = scan_folder(SCENE_0, tmp_path / "scan")
    assert (out / "trajectory.csv").read_bytes() == (SCENE_0 / "trajectory.csv").read_bytes()
    st = dataset_stats([out])
    # the real walk, measured on the RGB camera's axis (reference: median pitch -19°, 1.39 m/s)
    assert -22 <= st["view pitch (°, per frame)"].median <= -16
    assert 1.2 <= st["speed (m/s, per frame)"].median <= 1.5
    assert st["view off the walking direction (°, per moving frame)"].median < 10
    # closed exterior doors hold points, the interior doorway none; density falls with distance
    assert st["share of exterior doors filled (≥ 0.5× wall density)"].mean >= 0.5
    assert st["interior door fill (× wall density)"].median < 0.2
    near, far = st["wall density at 0.5 m from the walk"].median, st["wall density at 3 m from the walk"].median
    assert near >= 2 * far
    assert 0.5 <= st["filter pass share"].mean < 1.0
    for axis in "xyz":  # the filtered cloud's min corner stays at the ground truth's
        assert abs(st[f"filtered min corner − ground truth's, {axis} (m)"].median) <= 0.12


def test_points_round_trip_columns_by_name_and_the_confidence_filter(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-20, 20, (1000, 3))
    inv = rng.uniform(0, 0.002, 1000)
    dist = rng.uniform(0, 0.02, 1000)
    write_points(tmp_path / "p.csv.gz", PointCloud(xyz, inv, dist))
    back = read_points(tmp_path / "p.csv.gz", confidence=None)
    assert np.allclose(back.xyz, xyz, atol=6e-6) and np.allclose(back.inv_dist_std, inv, atol=6e-9)
    assert back.uid.tolist() == list(range(1000))
    keep = (inv <= 0.001) & (dist <= 0.01)
    assert len(read_points(tmp_path / "p.csv.gz")) == keep.sum()
    loose = read_points(tmp_path / "p.csv.gz", confidence=Confidence(0.002, 0.02))
    assert len(loose) == 1000
    # newer ASE files: other column order, num_observations, a text graph_uid, no gzip
    rows = ["graph_uid,num_observations,pz_world,uid,dist_std,px_world,inv_dist_std,py_world"]
    rows += [f"abc-1,{k},{z},{k},0.001,{x},0.0002,{y}" for k, (x, y, z) in enumerate(xyz[:5])]
    (tmp_path / "semidense_points.csv").write_text("\n".join(rows) + "\n")
    other = load_scene_folder(tmp_path).points
    assert np.allclose(other.xyz, xyz[:5])


def test_bad_point_files_are_errors_not_tracebacks(tmp_path):
    (tmp_path / "a.csv").write_text("uid,px_world\n1,2\n")
    with pytest.raises(SslangError, match="no column py_world"):
        read_points(tmp_path / "a.csv")
    with gzip.open(tmp_path / "b.csv.gz", "wt") as fh:
        fh.write("px_world,py_world,pz_world,inv_dist_std,dist_std\n1,2,3,4\n")
    with pytest.raises(SslangError, match="columns"):
        read_points(tmp_path / "b.csv.gz")
    # With a text column (graph_uid, parsed another way): a short row, a long row, a word in a number's place.
    head = "uid,graph_uid,px_world,py_world,pz_world,inv_dist_std,dist_std\n0,g,1,2,3,0,0\n"
    for row, message in [
        ("1,g,1,2,3,0", "rows do not all have 7 columns"),
        ("1,g,1,2,3,0,0,9", "rows do not all have 7 columns"),
        ("1,g,1,two,3,0,0", "malformed rows .*could not convert string 'two'"),
    ]:
        (tmp_path / "c.csv").write_text(head + row + "\n")
        with pytest.raises(SslangError, match=message):
            read_points(tmp_path / "c.csv")
    with pytest.raises(SslangError, match="not a folder"):
        load_scene_folder(tmp_path / "nope")


def test_load_points_reads_every_format(tmp_path):
    import trimesh

    pts = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    np.savetxt(tmp_path / "p.xyz", pts)
    np.savez(tmp_path / "p.npz", xyz=pts)
    trimesh.PointCloud(pts).export(tmp_path / "p.ply")
    write_points(tmp_path / "p.csv.gz", PointCloud(pts, np.zeros(2), np.zeros(2)))
    for name in ("p.xyz", "p.npz", "p.ply", "p.csv.gz"):
        assert np.allclose(load_points(tmp_path / name), pts), name


@pytest.mark.skipif(not embree_available(), reason="embreex is not installed")
def test_numpy_fallback_agrees_with_embree():
    import trimesh

    m = trimesh.creation.icosphere(2)
    rng = np.random.default_rng(1)
    o = rng.uniform(-0.2, 0.2, (500, 3))
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t1, f1 = RayCaster(m.vertices, m.faces, "embree").first_hit(o, d)
    t2, f2 = RayCaster(m.vertices, m.faces, "numpy").first_hit(o, d)
    assert np.allclose(t1, t2, atol=1e-5) and np.mean(f1 == f2) > 0.99
