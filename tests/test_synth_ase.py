"""The ``ase`` style: synthetic scenes whose figures match real ASE's (bounds from the issue and
../shared/reference/ase-statistics.md), and the style machinery (objects, target conventions,
determinism, a seed sweep)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from click.testing import CliRunner

from sslang import SslangError, load_language
from sslang.cli import main
from sslang.synth.dataset import scene_dir, synthesize
from sslang.synth.draft import scene_rng
from sslang.synth.raycast import embree_available
from sslang.synth.stats import dataset_stats
from sslang.synth.styles import STYLES, get_style, make_scene
from sslang.synth.walk import walkthrough

needs_embree = pytest.mark.skipif(not embree_available(), reason="embreex is not installed (pip install embreex)")
LAYOUT_SCENES = 50
SCAN_SCENES = 10  # the default suite's scan check; 50 under -m slow


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    root = tmp_path_factory.mktemp("ase") / "layouts"
    synthesize(root, LAYOUT_SCENES, 0, points=False, progress=False, workers=2)
    return dataset_stats([root])


def test_ase_layouts_match_the_reference(layouts):
    st = layouts
    assert st.scenes == LAYOUT_SCENES
    # bounds of the issue, from the real figures (rooms 2 [1-5], walls 5.8 m, doors 1.38 m, 43 %)
    assert 1 <= st["rooms per scene"].median <= 3
    assert 4 <= st["wall length (m)"].median <= 8
    assert st["door width (m)"].median >= 1.1
    assert 0.3 <= st["share of doors naming two walls"].mean <= 0.6
    # the style's stated ranges
    rooms = st["rooms per scene"].values
    assert min(rooms) >= 1 and max(rooms) <= 5 and np.mean(np.array(rooms) <= 3) >= 0.75
    assert all(2.8 <= h <= 4.0 for h in st["wall height (m, per scene)"].values)
    assert min(st["door width (m)"].values) >= 1.0 and max(st["door width (m)"].values) <= 1.95
    assert all(1.9 <= h <= 2.07 for h in st["door height (m)"].values)
    assert all(0.11 <= g <= 0.17 for g in st["partition gap (m)"].values)
    assert st["share of scenes with an exterior door"].mean == 1.0
    assert st["share of scenes with all walls axis-aligned"].mean >= 0.9
    assert max(st["walls per room"].values) >= 6  # L and T rooms
    assert 20 <= st["room floor area (m²)"].median <= 60
    assert st["window height (m)"].median > 1.6  # larger and taller windows than the apartment's
    assert st["object boxes per scene"].values == [0.0] * LAYOUT_SCENES
    # an occasional open loop, walls sometimes out of id order (1 and 4 of 9 real scenes)
    assert 0 < st["share of scenes with an open wall loop"].mean < 0.3
    assert 0.2 < st["share of scenes with walls out of id order"].mean < 0.7


def test_ase_walks_match_the_reference(layouts):
    st = layouts
    # 30-60 s drawn, then on until every wall of every reachable room was come near (real: 35 s for
    # scene 0, about 58 s on average over ASE)
    assert min(st["duration (s)"].values) >= 25.0 and max(st["duration (s)"].values) <= 300.0
    assert 40.0 <= st["duration (s)"].median <= 65.0
    assert 1.2 <= st["speed (m/s, per frame)"].median <= 1.5
    assert -22 <= st["view pitch (°, per frame)"].median <= -16
    assert min(st["view pitch (°, per frame)"].values) <= -45
    assert 0.1 <= st["share of frames below 1.4 m"].mean <= 0.45  # crouches (real: 31 %)
    # the body turns where it walks: real scene 0 measures 4.3° here (1.4° with the exact RGB
    # calibration), the apartment walk's head sweeps 21.5°
    assert st["view off the walking direction (°, per moving frame)"].median < 10
    assert st["distance from the nearest wall (m, per frame)"].median >= 0.8  # through the middle


def _scan_figures(tmp_path_factory, n: int):
    root = tmp_path_factory.mktemp("ase_scan") / "d"
    synthesize(root, n, 0, points=True, progress=False, workers=2)
    return dataset_stats([root])


def _check_scan(st) -> None:
    near = st["wall density at 0.5 m from the walk"].median
    far = st["wall density at 3 m from the walk"].median
    assert near >= 3 * far, (near, far)
    assert st["share of exterior doors filled (≥ 0.5× wall density)"].mean >= 0.6
    assert st["share of points on the floor"].mean >= 0.1
    assert st["interior door fill (× wall density)"].median < 0.2  # doorways are open
    assert st["share of points > 2 cm behind a wall line"].mean >= 0.05  # recesses, leaves, frames
    assert 0.6 <= st["filter pass share"].mean < 0.97  # a realistic share fails the release's filter
    # the scan covers its ground truth, as real recordings do (scene 0, scanned along its real
    # walk, has points on all of it)
    assert st["share of walls, doors and windows with no points (per scene)"].mean <= 0.05
    assert st["share of scenes whose scan sees all walls, doors and windows"].mean >= 0.7
    for axis in "xyz":
        assert abs(st[f"filtered min corner − ground truth's, {axis} (m)"].median) <= 0.12


@needs_embree
def test_ase_scans_match_the_reference(tmp_path_factory):
    _check_scan(_scan_figures(tmp_path_factory, SCAN_SCENES))


@needs_embree
@pytest.mark.slow
def test_ase_scans_match_the_reference_on_50_scenes(tmp_path_factory):
    _check_scan(_scan_figures(tmp_path_factory, 50))


@needs_embree
def test_furniture_is_scanned_but_not_in_the_target():
    lang = load_language()
    made = make_scene(get_style("ase"), lang, 3, 2)
    assert made.target.of("make_bbox") == [] and len(made.scanned.of("make_bbox")) > 3
    boxes = make_scene(get_style("ase", objects="boxes"), lang, 3, 2, points=False)
    assert boxes.target.of("make_bbox") == made.scanned.of("make_bbox")
    # clutter: points on the furniture, away from every wall, floor and ceiling
    xyz = made.cloud.filtered().xyz
    h = made.target.of("make_wall")[0]["height"]
    off_slabs = (xyz[:, 2] > 0.1) & (xyz[:, 2] < h - 0.1)
    d = np.full(len(xyz), np.inf)
    for w in made.target.of("make_wall"):
        a, b = np.array([w["a_x"], w["a_y"]]), np.array([w["b_x"], w["b_y"]])
        t = np.clip(((xyz[:, :2] - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        d = np.minimum(d, np.linalg.norm(xyz[:, :2] - (a + t[:, None] * (b - a)), axis=1))
    assert np.mean(off_slabs & (d > 0.3)) > 0.05


@needs_embree
def test_ase_datasets_are_byte_identical_across_workers_and_shards(tmp_path):
    def files(root):
        return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    synthesize(tmp_path / "one", 2, 4, progress=False)
    synthesize(tmp_path / "two", 2, 4, workers=2, progress=False)
    for k in (1, 0):
        synthesize(tmp_path / "sharded", 2, 4, shard=(k, 2), progress=False)
    want = files(tmp_path / "one")
    assert "scene_000001/semidense_points.csv.gz" in want
    assert files(tmp_path / "two") == want == files(tmp_path / "sharded")
    assert json.loads(want["manifest.json"])["style"] == "ase"


def test_seed_9_index_91_samples_in_every_style():
    lang = load_language()  # this pair raised "high - low < 0" in floorplan._chamfer
    for style in STYLES.values():
        made = make_scene(style, lang, 9, 91, points=False)
        assert len(made.target.of("make_wall")) >= 4


def _sweep(style: str, pairs: list[tuple[int, int]]) -> None:
    lang = load_language()
    st = get_style(style)
    for seed, index in pairs:
        full = st.sample(lang, seed, index)
        target = st.target(full, seed, index)
        assert lang.read(target.write()) == target, (seed, index)
        walkthrough(full, scene_rng(seed, index, 2), st.walk)


@pytest.mark.parametrize("style", sorted(STYLES))
def test_a_small_seed_sweep_never_raises(style):
    _sweep(style, [(seed, index) for seed in range(100, 104) for index in range(10)])


@pytest.mark.slow
@pytest.mark.parametrize("style", sorted(STYLES))
def test_a_seed_sweep_of_2000_scenes_never_raises(style):
    _sweep(style, [(seed, index) for seed in range(40) for index in range(50)])


def test_unknown_style_and_objects_are_errors():
    with pytest.raises(SslangError, match="unknown style 'loft'; styles: apartment, ase, ase-v1, ase-v2, room"):
        get_style("loft")
    with pytest.raises(SslangError, match="objects must be one of none, boxes"):
        get_style("ase", objects="all")


def test_cli_style_and_objects(tmp_path):
    r = CliRunner()
    out = tmp_path / "d"
    args = ["synth", "--out", str(out), "--scenes", "2", "--no-points", "-q"]
    res = r.invoke(main, [*args, "--style", "apartment", "--objects", "none"])
    assert res.exit_code == 0, res.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert (manifest["style"], manifest["objects"]) == ("apartment", "none")
    assert "make_bbox" not in (scene_dir(out, 0) / "ase_scene_language.txt").read_text()
    res = r.invoke(main, [*args, "--style", "ase"])
    assert res.exit_code == 1 and "style='apartment'" in res.output
    res = r.invoke(main, [*args, "--style", "loft"])
    assert res.exit_code == 2
    boxes = tmp_path / "b"
    res = r.invoke(main, ["synth", "--out", str(boxes), "--scenes", "1", "--no-points", "-q", "--objects", "boxes"])
    assert res.exit_code == 0, res.output
    assert "make_bbox" in (scene_dir(boxes, 0) / "ase_scene_language.txt").read_text()


def test_ase_puts_openings_against_wall_ends_and_ase_v1_never(tmp_path):
    # Real scene 0: 4 of its 7 doors and windows end 0.12-0.15 m from a wall end. ase-v1 (the data
    # of the shipped model's stages 12-19) kept every one 0.2 m or more from both ends.
    share = "share of doors and windows within 0.2 m of a wall end"
    margin = "door or window: margin to its wall's nearer end (m)"
    figures = {}
    for style in ("ase", "ase-v1"):
        synthesize(tmp_path / style, 16, 3, points=False, progress=False, style=style)
        st = dataset_stats([tmp_path / style])
        assert st[margin].n > 40
        figures[style] = (st[share].mean, min(st[margin].values))
    assert 0.3 <= figures["ase"][0] <= 0.7 and figures["ase"][1] >= 0.1 - 1e-4
    assert figures["ase-v1"][0] == 0.0 and figures["ase-v1"][1] >= 0.2 - 1e-4


@pytest.mark.parametrize(
    ("style", "seed", "digest"),
    [
        ("ase-v1", 13, "b4edd572543dcf120d739d5594bb5c93acf8f1bc311f31eea66f1bfe374edaca"),
        ("ase-v2", 14, "ed221c39bd8989709b722e920b0c5d8eb08b8df915cb1e87a425941220c2c9cf"),
    ],
)
def test_old_styles_make_the_shipped_models_data_again(style, seed, digest):
    # `--style ase-v1 --seed 13` and `--style ase-v2 --seed 14` must keep making sets 13 and 14
    # (neural/shipped/small.toml): the first scene's target, as the set trained on has it.
    made = make_scene(STYLES[style], load_language(), seed, 0, points=False)
    assert hashlib.sha256(made.target.write().encode()).hexdigest() == digest


def test_ase_puts_some_window_sills_high_and_ase_v2_none(tmp_path):
    # Real ASE sills reach 2.40 m (median 0.50 m; scene 0 has one at 1.64 m); before, every
    # synthetic sill was at most 1.0 m.
    sill = "window sill (m)"
    highs = {}
    for style in ("ase", "ase-v2"):
        synthesize(tmp_path / style, 16, 4, points=False, progress=False, style=style)
        values = np.array(dataset_stats([tmp_path / style])[sill].values)
        assert len(values) > 20
        highs[style] = float((values > 1.0 + 1e-6).mean())
    assert 0.05 <= highs["ase"] <= 0.4 and highs["ase-v2"] == 0.0


def test_room_style_is_ase_with_one_room(tmp_path):
    # The first stage of the shipped model's curriculum: one room a scene, ASE conventions otherwise.
    from sslang.cli.synth import synth_command
    from sslang.synth.dataset import MARKER, generate_scene

    assert sorted(STYLES) == sorted(next(p for p in synth_command.params if p.name == "style").type.choices)
    for i in range(6):
        generate_scene(tmp_path, i, 5, points=False, style="room")
    infos = [json.loads((scene_dir(tmp_path, i) / MARKER).read_text()) for i in range(6)]
    assert [info["rooms"] for info in infos] == [1] * 6
    assert all(info["entities"]["make_door"] >= 1 for info in infos)  # the exterior door, as in ase
    assert STYLES["room"].walk == STYLES["ase"].walk and STYLES["room"].sim == STYLES["ase"].sim


def test_cli_scan_refuses_to_overwrite(tmp_path):
    r = CliRunner()
    synthesize(tmp_path / "d", 1, 2, points=False, progress=False)
    src = scene_dir(tmp_path / "d", 0)
    out = tmp_path / "scan"
    out.mkdir()
    (out / "mine.txt").write_text("mine")
    res = r.invoke(main, ["scan", str(src), "--out", str(out)])
    assert res.exit_code == 1 and "--force" in res.output
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt"]
    res = r.invoke(main, ["scan", str(tmp_path), "--out", str(tmp_path / "x")])
    assert res.exit_code == 1
