"""sslang stats: known answers on hand-made scene folders, and the command line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sslang.ase import PointCloud, write_points, write_trajectory
from sslang.cli import main
from sslang.synth.stats import dataset_stats, format_table
from sslang.synth.walk import RGB_AXIS, _device_quaternions
from sslang.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]

# A 5 m × 4 m room, 3 m high, walls clockwise seen from above (as ASE writes them); an exterior
# door 1.2 m × 2.0 m in the south wall (y = 0) and a window 1.5 m × 1.2 m in the north wall.
WALLS = [(0, 4, 5, 4), (5, 4, 5, 0), (5, 0, 0, 0), (0, 0, 0, 4)]
H = 3.0
DOOR = dict(x=2.5, y=0.0, w=1.2, h=2.0)
ROOM = "".join(
    f"make_wall, id={i}, a_x={a:.1f}, a_y={b:.1f}, a_z=0.0, b_x={c:.1f}, b_y={d:.1f}, b_z=0.0, "
    f"height={H}, thickness=0.0\n"
    for i, (a, b, c, d) in enumerate(WALLS)
) + (
    "make_door, id=1000, wall0_id=2, wall1_id=-1, position_x=2.5, position_y=0.0, position_z=1.0, "
    "width=1.2, height=2.0\n"
    "make_window, id=2000, wall0_id=0, wall1_id=-1, position_x=2.5, position_y=4.0, position_z=1.6, "
    "width=1.5, height=1.2\n"
)


def _straight_walk(speed: float = 1.3, seconds: float = 3.0, pitch_deg: float = -20.0) -> Trajectory:
    """Along y = 2 from x = 0.5 at ``speed``, 1.5 m high, the RGB camera pitched ``pitch_deg``."""
    n = int(seconds * 10) + 1
    t = np.arange(n) * 0.1
    pos = np.c_[0.5 + speed * t, np.full(n, 2.0), np.full(n, 1.5)]
    q = _device_quaternions(np.zeros(n), np.full(n, math.radians(pitch_deg)), np.zeros(n), RGB_AXIS)
    return Trajectory(np.arange(n, dtype=np.int64) * 100_000, pos, q)


def _grid_on_south_wall(step: float, depth: float, s_range, z_range) -> np.ndarray:
    """Points on a grid ``step`` apart, ``depth`` behind the south wall's line (y = -depth)."""
    xs = np.arange(s_range[0] + step / 2, s_range[1], step)
    zs = np.arange(z_range[0] + step / 2, z_range[1], step)
    gx, gz = np.meshgrid(xs, zs)
    return np.c_[gx.ravel(), np.full(gx.size, -depth), gz.ravel()]


def _folder(tmp_path, points: np.ndarray | None = None, traj: Trajectory | None = None):
    folder = tmp_path / "scene"
    folder.mkdir()
    (folder / "ase_scene_language.txt").write_text(ROOM)
    if points is not None:
        n = len(points)
        write_points(folder / "semidense_points.csv.gz", PointCloud(points, np.full(n, 1e-4), np.full(n, 1e-3)))
    if traj is not None:
        write_trajectory(folder / "trajectory.csv", traj)
    return folder


def test_a_single_room_of_known_size(tmp_path):
    st = dataset_stats([_folder(tmp_path)])
    assert st.scenes == 1
    assert st["rooms per scene"].values == [1.0]
    assert st["walls per scene"].values == [4.0]
    assert st["room floor area (m²)"].values == pytest.approx([20.0])
    assert sorted(st["wall length (m)"].values) == pytest.approx([4, 4, 5, 5])
    assert st["wall height (m, per scene)"].values == [H]
    assert st["scene span x (m)"].values == [5.0] and st["scene span y (m)"].values == [4.0]
    assert st["share of doors naming two walls"].mean == 0.0
    assert st["door width (m)"].values == [1.2] and st["space above a door (m)"].values == pytest.approx([1.0])
    assert st["window sill (m)"].values == pytest.approx([1.0])
    assert st["windows per room (per scene)"].values == [1.0]
    assert st["share of scenes with all walls axis-aligned"].mean == 1.0
    assert st["share of scenes with an open wall loop"].mean == 0.0
    assert st["share of scenes with walls out of id order"].mean == 0.0


def test_an_open_loop_and_walls_out_of_order_are_seen(tmp_path):
    lines = ROOM.splitlines()
    lines[0], lines[1] = lines[1], lines[0].replace("b_x=5.0", "b_x=4.86")  # 0.14 m short, out of order
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "ase_scene_language.txt").write_text("\n".join(lines) + "\n")
    st = dataset_stats([folder])
    assert st["share of scenes with an open wall loop"].mean == 1.0
    assert st["share of scenes with walls out of id order"].mean == 1.0
    assert st["rooms per scene"].values == [0.0]


def test_a_door_of_known_fill(tmp_path):
    # the south wall at 400 points per m² around the door; its closed leaf 3 cm behind the wall
    # line at twice that density: the door's fill is 2 (× wall density)
    wall = _grid_on_south_wall(0.05, 0.0, (0.0, 5.0), (0.0, H))
    in_door = (np.abs(wall[:, 0] - DOOR["x"]) < DOOR["w"] / 2) & (wall[:, 2] < DOOR["h"])
    leaf = _grid_on_south_wall(0.05 / math.sqrt(2), 0.03, (1.9, 3.1), (0.0, 2.0))
    pts = np.r_[wall[~in_door], leaf]
    st = dataset_stats([_folder(tmp_path, pts, _straight_walk())])
    assert st["exterior door fill (× wall density)"].values == pytest.approx([2.0], rel=0.08)
    assert st["share of exterior doors filled (≥ 0.5× wall density)"].mean == 1.0
    assert st["share of points > 2 cm behind a wall line"].mean == pytest.approx(len(leaf) / len(pts), rel=0.02)
    assert st["points per scene (filtered)"].values == [len(pts)]
    # every point is on the south wall: 1 share within 5 cm of a wall, none on floor or ceiling
    assert st["share of points within 5 cm of a wall"].mean == 1.0


def test_wall_density_against_the_distance_from_the_walk(tmp_path):
    # a walk along the middle of the south wall, 0.5 m from it; only that wall has points (400 per
    # m²): the density 0.5 m from the walk is its own, and the other walls' lie farther away
    n = 21
    pos = np.c_[np.linspace(1.5, 3.5, n), np.full(n, 0.5), np.full(n, 1.5)]
    q = _device_quaternions(np.zeros(n), np.zeros(n), np.zeros(n), RGB_AXIS)
    traj = Trajectory(np.arange(n, dtype=np.int64) * 100_000, pos, q)
    wall = _grid_on_south_wall(0.05, 0.0, (0.0, 5.0), (0.0, H))
    in_door = (np.abs(wall[:, 0] - DOOR["x"]) < DOOR["w"] / 2) & (wall[:, 2] < DOOR["h"])
    st = dataset_stats([_folder(tmp_path, wall[~in_door], traj)])
    assert st["wall density at 0.5 m from the walk"].median == pytest.approx(400, rel=0.05)
    assert st["wall density at 3.25 m from the walk"].median == 0.0  # the north wall: no points
    assert st["exterior door fill (× wall density)"].values == [0.0]


def test_a_straight_walk_of_known_speed(tmp_path):
    st = dataset_stats([_folder(tmp_path, traj=_straight_walk(speed=1.3, seconds=3.0, pitch_deg=-20.0))])
    assert st["duration (s)"].values == pytest.approx([3.0])
    assert st["speed (m/s, per frame)"].median == pytest.approx(1.3)
    assert st["path length (m)"].values == pytest.approx([3.9])
    assert st["camera height (m, per frame)"].median == pytest.approx(1.5)
    assert st["view pitch (°, per frame)"].median == pytest.approx(-20.0, abs=1e-6)
    assert st["view off the walking direction (°, per moving frame)"].median == pytest.approx(0.0, abs=1e-6)
    # y = 2 in a 4 m deep room: 2 m from the long walls, 0.5 m from the west wall at the start
    d = st["distance from the nearest wall (m, per frame)"]
    assert min(d.values) == pytest.approx(0.5) and max(d.values) == pytest.approx(2.0)


def test_compare_prints_both_side_by_side(tmp_path):
    a = dataset_stats([_folder(tmp_path)])
    other = tmp_path / "b"
    other.mkdir()
    b = dataset_stats([_folder(other, traj=_straight_walk())])
    table = format_table(a, b, ("mine", "theirs"))
    assert "| mine (1 scenes) | theirs (1 scenes) |" in table
    assert "| room floor area (m²) | 20 [20–20], mean 20 | 20 [20–20], mean 20 |" in table
    assert "| speed (m/s, per frame) | — | 1.30" in table


def test_cli_stats_json_plots_and_errors(tmp_path):
    folder = _folder(tmp_path, traj=_straight_walk())
    r = CliRunner()
    res = r.invoke(main, ["stats", str(folder), "--compare", str(folder), "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["data"]["stats"]["rooms per scene"]["median"] == 1.0
    assert data["compare"]["scenes"] == 1
    res = r.invoke(main, ["stats", str(folder), "--plots", str(tmp_path / "fig")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "fig" / "layout.png").stat().st_size > 5_000
    res = r.invoke(main, ["stats", str(folder), "--plots", str(tmp_path / "fig")])
    assert res.exit_code == 1 and "not empty" in res.output
    res = r.invoke(main, ["stats", str(tmp_path / "nowhere")])
    assert res.exit_code == 2 and "nowhere: no such file or folder" in res.output
    res = r.invoke(main, ["stats", str(folder / "ase_scene_language.txt")])
    assert res.exit_code == 1 and "not a folder" in res.output
    empty = tmp_path / "empty"
    empty.mkdir()
    res = r.invoke(main, ["stats", str(empty)])
    assert res.exit_code == 1 and "no scene folders" in res.output


PILLAR = "make_pillar, id=4000, shape=round, position_x=1.0, position_y=1.0, position_z=0.0, width=0.3, height=2.5\n"


def test_cli_stats_reads_scenes_with_ext(tmp_path):
    folder = _folder(tmp_path)
    with (folder / "ase_scene_language.txt").open("a") as f:
        f.write(PILLAR)  # an extension's command, no "# ext:" comment, no manifest
    r = CliRunner()
    res = r.invoke(main, ["stats", str(folder)])
    assert res.exit_code == 1 and "unknown command 'make_pillar'" in res.output and "--ext pillar" in res.output
    res = r.invoke(main, ["stats", str(folder), "--ext", "pillar", "--json", "--plots", str(tmp_path / "fig")])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["data"]["stats"]["walls per scene"]["median"] == 4
    assert (tmp_path / "fig" / "density_maps.png").is_file()
    res = r.invoke(main, ["stats", str(folder)])  # --ext does not outlive its command
    assert res.exit_code == 1
    assert r.invoke(main, ["stats", str(folder), "--ext", "pilar"]).exit_code == 2


def test_cli_scan_takes_ext_and_lists_every_style(tmp_path):
    from sslang.synth.styles import STYLES

    stairs = ROOT / "examples" / "stairs"
    folder = _folder(tmp_path, traj=_straight_walk(seconds=1.0))
    text = (stairs / "house.ssl").read_text().replace("# ext: stairs.lark", f"# ext: {stairs / 'stairs.lark'}")
    (folder / "ase_scene_language.txt").write_text(text)
    r = CliRunner()
    # the comment names the extension: data, whose Python runs only on the user's word
    res = r.invoke(main, ["scan", str(folder), "--out", str(tmp_path / "a")])
    assert res.exit_code == 1 and f"pass --ext {stairs / 'stairs.lark'}" in res.output
    res = r.invoke(main, ["scan", str(folder), "--out", str(tmp_path / "a"), "--ext", str(stairs / "stairs.lark")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "a" / "semidense_points.csv.gz").is_file()
    assert r.invoke(main, ["scan", str(tmp_path / "nowhere"), "--out", str(tmp_path / "b")]).exit_code == 2
    help_text = r.invoke(main, ["scan", "--help"]).output
    assert "[" + "|".join(STYLES) + "]" in help_text and "--ext" in help_text
    res = r.invoke(main, ["scan", str(folder), "--out", str(tmp_path / "b"), "--style", "bogus"])
    assert res.exit_code == 2 and "'ase-v2'" in res.output
