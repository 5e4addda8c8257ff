"""What a scan sees of its ground truth (sslang.synth.coverage), the covering ASE walk, and the
training filter built on them (``sslang train --min-seen``)."""

from __future__ import annotations

import numpy as np
import pytest
from test_stats import ROOM, WALLS

from sslang import load_language
from sslang.synth.coverage import coverage
from sslang.synth.draft import scene_rng
from sslang.synth.styles import get_style
from sslang.synth.walk import WalkOptions, _wall_marks, rooms_of, walkthrough

# test_stats' 5 m × 4 m room, 3 m high: a door in the south wall (id 2, y = 0), a window in the north (id 0)


def _on_walls(walls, step: float = 0.1) -> np.ndarray:
    """Points on the faces of the given walls, ``step`` apart (1 cm into the room)."""
    out = []
    for a, b, c, d in walls:
        a_, b_ = np.array([a, b], float), np.array([c, d], float)
        n = int(np.hypot(*(b_ - a_)) / step)
        for t in (np.arange(n) + 0.5) / n:
            for z in np.arange(0.05, 3.0, step):
                out.append([*(a_ + t * (b_ - a_)), z])
    return np.array(out)


def test_every_wall_and_opening_with_points_is_seen():
    scene = load_language().read(ROOM)
    c = coverage(scene, _on_walls(WALLS))
    assert (c.seen, c.total, c.unseen, c.share) == (6, 6, (), 1.0)


def test_a_wall_without_points_and_its_window_are_unseen():
    scene = load_language().read(ROOM)
    c = coverage(scene, _on_walls(WALLS[1:]))  # nothing on the north wall
    assert sorted(e.id for e in c.unseen) == [0, 2000]
    assert (c.seen, c.total) == (4, 6) and c.share == pytest.approx(4 / 6)
    # points far off the wall's face (a ceiling 50 cm above it, a parallel wall 30 cm away) do not count
    off = _on_walls([WALLS[0]]) + np.array([0.0, 0.3, 0.0])
    assert 0 in [e.id for e in coverage(scene, np.r_[_on_walls(WALLS[1:]), off]).unseen]
    above = _on_walls([WALLS[0]]) + np.array([0.0, 0.0, 3.5])
    assert 0 in [e.id for e in coverage(scene, np.r_[_on_walls(WALLS[1:]), above]).unseen]


def test_an_opening_is_seen_by_its_jambs_and_min_points_counts():
    scene = load_language().read(ROOM)
    # the south wall only beside the door: its jambs and the wall around it
    pts = _on_walls(WALLS)
    hole = (np.abs(pts[:, 1]) < 0.05) & (np.abs(pts[:, 0] - 2.5) < 0.6)
    c = coverage(scene, pts[~hole])
    assert c.unseen == ()
    # the same wall, points only 3 m from the door: the wall is seen, the door is not
    south = pts[(np.abs(pts[:, 1]) < 0.05) & (pts[:, 0] < 0.8)]
    rest = pts[np.abs(pts[:, 1]) >= 0.05]
    assert [e.id for e in coverage(scene, np.r_[south, rest]).unseen] == [1000]
    # a wall with 19 points is unseen at the default 20, seen at 19
    few = np.c_[np.full(19, 4.99), np.linspace(1.0, 3.0, 19), np.full(19, 1.5)]  # mid-wall
    others = _on_walls([WALLS[0], WALLS[2], WALLS[3]])
    assert 1 in [e.id for e in coverage(scene, np.r_[few, others]).unseen]
    assert 1 not in [e.id for e in coverage(scene, np.r_[few, others], min_points=19).unseen]


def test_curved_walls_follow_their_curve_and_boxes_are_not_judged():
    lang = load_language(["curved_wall"])
    scene = lang.read(
        "make_curved_wall, id=5000, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, "
        "c1_x=1.0, c1_y=2.0, c2_x=3.0, c2_y=2.0, height=2.5, thickness=0.0\n"
        "make_bbox, id=3000, class=table, position_x=2.0, position_y=-2.0, position_z=0.4, "
        "angle_z=0.0, scale_x=1.0, scale_y=1.0, scale_z=0.8\n"
    )
    t = np.linspace(0, 1, 60)[:, None]
    a, c1, c2, b = (np.array(p, float) for p in ((0, 0), (1, 2), (3, 2), (4, 0)))
    curve = (1 - t) ** 3 * a + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t**2 * c2 + t**3 * b
    on_curve = np.c_[curve, np.full(len(curve), 1.2)]
    assert coverage(scene, on_curve).unseen == () and coverage(scene, on_curve).total == 1
    on_chord = np.c_[np.linspace(0, 4, 60), np.zeros(60), np.full(60, 1.2)]
    assert [e.id for e in coverage(scene, on_chord).unseen] == [5000]  # 1.5 m from the curve


def test_no_points_sees_nothing_and_nothing_judged_is_fully_seen():
    scene = load_language().read(ROOM)
    assert coverage(scene, np.zeros((0, 3))).seen == 0
    boxes = load_language().read(
        "make_bbox, id=3000, class=table, position_x=2.0, position_y=2.0, position_z=0.4, "
        "angle_z=0.0, scale_x=1.0, scale_y=1.0, scale_z=0.8\n"
    )
    assert coverage(boxes, np.zeros((0, 3))).share == 1.0


@pytest.mark.parametrize("index", range(8))
def test_the_ase_walk_comes_near_every_wall_of_every_room_it_can_reach(index):
    # Past its drawn 30-60 s, the walk goes on until it came within `reach` of every stretch of
    # wall of the rooms its doors lead to (a cut-short walk left 17 % of walls unscanned).
    lang = load_language()
    st = get_style("ase")
    scene = st.sample(lang, 0, index)
    opts = WalkOptions()
    t = walkthrough(scene, scene_rng(0, index, 2), opts)
    xy = t.positions[:, :2]
    rooms = rooms_of(scene)
    inside = [k for k, (poly, _) in enumerate(rooms) if poly.contains_properly(_point(xy[0]))]
    assert inside, "the walk starts in a room"
    for poly, _ in rooms:
        marks = _wall_marks(poly)
        gap = np.min(np.hypot(marks[:, None, 0] - xy[None, :, 0], marks[:, None, 1] - xy[None, :, 1]), axis=1)
        # every room of these layouts is reachable through doors; the chaikin-smoothed path cuts
        # corners, so a little slack over `reach`
        assert gap.max() <= opts.reach + 0.5, (index, float(gap.max()))
    assert 1.0 <= len(t) / 10 <= opts.max_seconds


def _point(xy):
    from shapely.geometry import Point

    return Point(*xy)


def test_train_min_seen_leaves_out_scenes_whose_scan_misses_ground_truth(tmp_path):
    pytest.importorskip("torch")
    from sslang.ase import read_points, write_points
    from sslang.neural.data import SceneDataset, toy_room

    lang = load_language()
    full = toy_room(tmp_path / "d" / "full", 4.0, 3.0, seed=1)
    part = toy_room(tmp_path / "d" / "part", 4.0, 3.0, seed=2)
    cloud = read_points(part / "semidense_points.csv.gz")
    keep = cloud.xyz[:, 1] > 0.2  # drop the points of the wall along y = 0
    write_points(part / "semidense_points.csv.gz", cloud.subset(keep))
    cache = tmp_path / "cache"
    ds = SceneDataset([full, part], lang, min_seen=1.0, cache_dir=cache)
    assert ds.names() == [str(full)] and [n for n, _ in ds.unseen] == [str(part)]
    assert ds.unseen[0][1] == pytest.approx(3 / 4)
    assert len(list((cache / "seen").rglob("*.json"))) == 2  # cached: computed once per scene
    again = SceneDataset([full, part], lang, min_seen=0.7, cache_dir=cache)
    assert len(again) == 2 and again.unseen == []
    assert len(SceneDataset([full, part], lang, cache_dir=cache)) == 2  # off by default


def test_dataset_workers_prepare_the_same_cache_and_scenes(tmp_path):
    pytest.importorskip("torch")
    from sslang.neural.data import SceneDataset, toy_room

    lang = load_language()
    folders = [toy_room(tmp_path / "d" / f"r{i}", 3.0 + i, 3.0, door=bool(i % 2), seed=i) for i in range(5)]
    broken = tmp_path / "d" / "broken"
    broken.mkdir()
    (broken / "ase_scene_language.txt").write_text("make_wall, id=0\n")  # no points, bad program
    one = SceneDataset([*folders, broken], lang, min_seen=1.0, cache_dir=tmp_path / "c1")
    two = SceneDataset([*folders, broken], lang, min_seen=1.0, cache_dir=tmp_path / "c2", workers=2)
    assert two.names() == one.names() and len(one) == 5
    assert two.skipped == one.skipped == [(str(broken), f"{broken}: no semidense_points.csv.gz")]
    for a, b in zip(one.entries, two.entries, strict=True):
        assert np.array_equal(a.tokens, b.tokens) and np.array_equal(a.slots, b.slots) and a.n_voxels == b.n_voxels

    def files(root):
        return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())

    assert files(tmp_path / "c2") == files(tmp_path / "c1") and len(files(tmp_path / "c1")) == 15
