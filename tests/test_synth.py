"""sslang synth: reproducible ASE folders, and point clouds that look like Aria's semi-dense points.

These tests encode the ``apartment`` style (the generator before the ``ase`` style): its
datasets are made with ``style="apartment"``. The ``ase`` style's own figures are in
tests/test_synth_ase.py."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from sslang import SslangError, load_language
from sslang.ase import load_scene_folder
from sslang.cli import main
from sslang.synth.dataset import MARKER, scene_dir, synthesize
from sslang.synth.plan import APARTMENT_PLAN
from sslang.synth.raycast import embree_available
from sslang.synth.sampler import SampleOptions, sample_scene, scene_rng
from sslang.synth.simulate import APARTMENT_SIM, simulate_points
from sslang.synth.walk import APARTMENT_WALK, rooms_of, walkthrough

SEED, SCENES = 1, 3
# Without embreex the numpy ray caster is minutes per apartment: point clouds need Embree here.
needs_embree = pytest.mark.skipif(not embree_available(), reason="embreex is not installed (pip install embreex)")
POINTS = embree_available()
APARTMENT = SampleOptions(plan=APARTMENT_PLAN)


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "one"
    synthesize(root, SCENES, SEED, points=POINTS, progress=False, style="apartment")
    return root


def test_same_seed_is_byte_identical_across_workers_and_shards(dataset, tmp_path):
    two = tmp_path / "two"
    synthesize(two, SCENES, SEED, workers=2, points=POINTS, progress=False, style="apartment")
    sharded = tmp_path / "sharded"
    for k in (1, 0):
        synthesize(sharded, SCENES, SEED, shard=(k, 2), points=POINTS, progress=False, style="apartment")
    want = _files(dataset)
    assert set(want) >= {"manifest.json", "scene_000000/ase_scene_language.txt", "scene_000002/trajectory.csv"}
    assert ("scene_000001/semidense_points.csv.gz" in want) == POINTS
    assert _files(two) == want
    assert _files(sharded) == want


def test_resumes_and_redoes_unfinished_scenes(dataset, tmp_path):
    root = tmp_path / "d"
    synthesize(root, 2, SEED, points=False, progress=False)
    lang_file = scene_dir(root, 1) / "ase_scene_language.txt"
    before = lang_file.read_bytes()
    (scene_dir(root, 1) / MARKER).unlink()
    lang_file.write_text("half a file")
    s = synthesize(root, 3, SEED, points=False, progress=False)
    assert (s.done, s.skipped) == (2, 1)
    assert lang_file.read_bytes() == before
    assert json.loads((root / "manifest.json").read_text())["scenes"] == 3


def test_refuses_foreign_folders(tmp_path):
    mine = tmp_path / "user"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(SslangError, match="not an sslang dataset"):
        synthesize(mine, 1, 0, points=False, progress=False)
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    other = tmp_path / "other"
    synthesize(other, 1, 0, points=False, progress=False)
    with pytest.raises(SslangError, match="seed=0"):
        synthesize(other, 1, 9, points=False, progress=False)
    with pytest.raises(SslangError, match="language"):
        synthesize(other, 1, 0, ["pillar"], points=False, progress=False)
    with pytest.raises(SslangError, match="shard"):
        synthesize(other, 1, 0, shard=(2, 2), points=False, progress=False)


@needs_embree
def test_folders_read_back_with_the_ase_readers(dataset):
    lang = load_language()
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert manifest["seed"] == SEED and manifest["language"] == lang.hash and manifest["scenes"] == SCENES
    total = 0
    for k in range(SCENES):
        f = load_scene_folder(scene_dir(dataset, k))
        info = json.loads((scene_dir(dataset, k) / MARKER).read_text())
        assert f.scene == sample_scene(lang, SEED, k, APARTMENT)
        assert len(f.points) == info["points_confident"]
        assert len(load_scene_folder(scene_dir(dataset, k), confidence=None).points) == info["points"]
        assert np.all(np.diff(f.trajectory.timestamps_us) == 100_000)
        assert np.allclose(np.linalg.norm(f.trajectory.quaternions, axis=1), 1.0)
        total += info["points"]
    assert manifest["counts"]["points"] == total


@needs_embree
def test_point_clouds_are_semi_dense_and_where_the_ground_truth_is(dataset):
    for k in range(SCENES):
        f = load_scene_folder(scene_dir(dataset, k))
        pts, scene = f.points, f.scene
        assert 30_000 <= len(pts) <= 1_500_000
        d = surface_distance(scene, pts.xyz)
        assert np.mean(d < 0.05) >= 0.9, np.mean(d < 0.05)
        # uncertainty grows with the square of the distance to the observing frame
        r = np.sqrt(pts.dist_std / pts.inv_dist_std)
        assert r.min() >= 0.25 and r.max() <= 7.5
        assert np.all(pts.inv_dist_std <= 0.001) and np.all(pts.dist_std <= 0.01)
        # most walls are seen, not all of every wall (parts stay unobserved)
        walls = scene.of("make_wall")
        seen = [np.sum(_wall_distance(w, pts.xyz) < 0.05) >= 20 for w in walls]
        assert np.mean(seen) >= 0.6
        # dense along edges: far more points per m² near the floor-wall line than on the wall's middle
        near_floor = (pts.xyz[:, 2] < 0.05) | (pts.xyz[:, 2] > scene.of("make_wall")[0]["height"] - 0.05)
        mid = (pts.xyz[:, 2] > 1.0) & (pts.xyz[:, 2] < 1.1)
        on_walls = np.min([_wall_distance(w, pts.xyz) for w in walls], axis=0) < 0.03
        assert np.sum(near_floor & on_walls) > 3 * np.sum(mid & on_walls)


@needs_embree
def test_unfiltered_clouds_carry_outliers(dataset):
    raw = load_scene_folder(scene_dir(dataset, 0), confidence=None)
    d = surface_distance(raw.scene, raw.points.xyz)
    assert 0.005 <= np.mean(d > 0.2) <= 0.05
    assert np.mean(raw.points.inv_dist_std > 0.001) > 0.001


def test_the_walk_visits_every_room_through_doors():
    lang = load_language()
    for k in range(4):
        s = sample_scene(lang, 5, k, APARTMENT)
        t = walkthrough(s, scene_rng(5, k, 2), APARTMENT_WALK)
        from shapely import contains_xy

        visited = [bool(contains_xy(poly, t.positions[:, 0], t.positions[:, 1]).any()) for poly, _ in rooms_of(s)]
        assert all(visited), k
        assert np.all((t.positions[:, 2] > 1.3) & (t.positions[:, 2] < 1.85))
        step = np.linalg.norm(np.diff(t.positions[:, :2], axis=0), axis=1)
        assert step.max() < 0.3  # no jumps through walls: at most a fast step per 0.1 s


@needs_embree
def test_extension_scenes_simulate(tmp_path):
    lang = load_language(["prim", "door_state", "pillar", "curved_wall", "wall_prim"])
    s = sample_scene(lang, 2, 1, APARTMENT)
    cloud = simulate_points(s, walkthrough(s, scene_rng(2, 1, 2), APARTMENT_WALK), scene_rng(2, 1, 3), APARTMENT_SIM)
    assert len(cloud.filtered()) > 20_000


def test_cli_synth_and_render(tmp_path):
    r = CliRunner()
    out = tmp_path / "data"
    res = r.invoke(main, ["synth", "--out", str(out), "--scenes", "2", "--seed", "3", "--no-points", "--ext", "pillar"])
    assert res.exit_code == 0, res.output
    assert "synth" in res.output and "scene/s" in res.output  # the progress bar, with its rate
    assert json.loads((out / "manifest.json").read_text())["extensions"] == ["pillar"]
    res = r.invoke(main, ["synth", "--out", str(out), "--scenes", "2", "--seed", "4", "--no-points", "--ext", "pillar"])
    assert res.exit_code == 1 and "seed=3" in res.output
    res = r.invoke(main, ["synth", "--out", str(out), "--scenes", "2", "--shard", "2/2"])
    assert res.exit_code == 2
    res = r.invoke(main, ["render", str(scene_dir(out, 0)), "-o", str(tmp_path / "p.png")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "p.png").stat().st_size > 10_000


# -- distances to the ground truth's surfaces ------------------------------------------------


def _wall_distance(w, xyz: np.ndarray) -> np.ndarray:
    a = np.array([w["a_x"], w["a_y"]])
    b = np.array([w["b_x"], w["b_y"]])
    ab = b - a
    t = np.clip(((xyz[:, :2] - a) @ ab) / (ab @ ab), 0.0, 1.0)
    dxy = np.linalg.norm(xyz[:, :2] - (a + t[:, None] * ab), axis=1)
    dz = np.maximum(0.0, np.maximum(w["a_z"] - xyz[:, 2], xyz[:, 2] - (w["a_z"] + w["height"])))
    return np.hypot(dxy, dz)


def _box_distance(b, xyz: np.ndarray) -> np.ndarray:
    c, s = math.cos(b["angle_z"]), math.sin(b["angle_z"])
    d = xyz - np.array([b["position_x"], b["position_y"], b["position_z"]])
    local = np.c_[d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]]
    q = np.abs(local) - np.array([b["scale_x"], b["scale_y"], b["scale_z"]]) / 2
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    return np.where(outside > 0, outside, -q.max(axis=1))


def surface_distance(scene, xyz: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest ground-truth surface: zero-thickness walls, floors
    and ceilings of the rooms, box faces."""
    import shapely

    d = np.full(len(xyz), np.inf)
    walls = scene.of("make_wall")
    for w in walls:
        d = np.minimum(d, _wall_distance(w, xyz))
    h = walls[0]["height"]
    for poly, _ in rooms_of(scene):
        inside = shapely.contains_xy(poly.buffer(0.2), xyz[:, 0], xyz[:, 1])
        d = np.where(inside, np.minimum(d, np.minimum(np.abs(xyz[:, 2]), np.abs(xyz[:, 2] - h))), d)
    for b in scene.of("make_bbox"):
        d = np.minimum(d, _box_distance(b, xyz))
    return d
