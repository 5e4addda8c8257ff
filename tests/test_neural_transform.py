"""Scene.transformed, derived from the declarations: it commutes with compile, and refuses what it cannot do."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sslang import SslangError, load_language
from sslang.declarations import Fragment
from sslang.language import build_language
from sslang.transform import command_transform, sort_key

EXTENSIONS = [(), ("prim",), ("curved_wall",), ("door_state",), ("wall_prim",), ("pillar",)]


def _rotate(v: np.ndarray, yaw: float, t) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    out = v.copy()
    out[:, 0] = c * v[:, 0] - s * v[:, 1] + t[0]
    out[:, 1] = s * v[:, 0] + c * v[:, 1] + t[1]
    out[:, 2] = v[:, 2] + t[2]
    return out


@pytest.mark.parametrize("exts", EXTENSIONS, ids=lambda e: "+".join(e) or "base")
def test_transform_commutes_with_compile(exts):
    from sslang.mesh.compiler import compile_scene
    from sslang.synth.sampler import sample_scene

    lang = load_language(exts)
    rng = np.random.default_rng(len(exts))
    # The first sampled scene that holds every command of the language.
    scene = next(
        s
        for s in (sample_scene(lang, seed=3, index=i) for i in range(60))
        if {e.command for e in s} == set(lang.commands)
    )
    # Commands that are axis-aligned boxes (or square pillars: orientation not in the declaration)
    # follow quarter turns only.
    quarter = any(command_transform(d).swaps for d in lang.commands.values()) or "pillar" in exts
    yaw = float(rng.integers(1, 4)) * math.pi / 2 if quarter else float(rng.uniform(0.2, 6.0))
    t = tuple(float(x) for x in rng.uniform(-3, 3, size=3))
    moved = scene.transformed(yaw=yaw, translation=t)
    a = compile_scene(scene)
    b = compile_scene(moved)
    assert list(a.nodes) == list(b.nodes)
    for name, node in a.nodes.items():
        want = _rotate(node.vertices, yaw, t)
        got = b.nodes[name].vertices
        assert len(got) and len(want)
        d1, _ = cKDTree(got).query(want)
        d2, _ = cKDTree(want).query(got)
        assert max(d1.max(), d2.max()) < 1e-4, name  # the mesh kernel works in float32
        assert abs(b.nodes[name].volume - node.volume) < 1e-4 * max(1.0, node.volume)


def test_angles_add_the_yaw_sizes_stay_and_relative_angles_stay():
    lang = load_language(["door_state", "prim"])
    scene = lang.read(
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=2.0, position_y=0.0, position_z=1.0, "
        "width=1.0, height=2.0, open_degree=0.5\n"
        "make_bbox, id=3000, class=bed, position_x=1.0, position_y=1.0, position_z=0.3, angle_z=3.0, "
        "scale_x=2.0, scale_y=1.6, scale_z=0.6\n"
        "make_prim, bbox_id=3000, prim_num=0, class=cuboid, center_x=1.0, center_y=1.0, center_z=0.3, "
        "angle_x=0.1, angle_y=0.2, angle_z=0.3, scale_x=1.0, scale_y=1.0, scale_z=1.0\n"
    )
    out = scene.transformed(yaw=1.0)
    door, box, prim = out[1], out[2], out[3]
    assert door["open_degree"] == 0.5 and door["width"] == 1.0
    assert box["angle_z"] == pytest.approx(4.0) and box["scale_x"] == 2.0
    assert (prim["angle_x"], prim["angle_y"]) == (0.1, 0.2) and prim["angle_z"] == pytest.approx(1.3)
    # A yaw that leaves the declared range wraps into (-pi, pi].
    assert scene.transformed(yaw=4.0)[2]["angle_z"] == pytest.approx(7.0 - 2 * math.pi)
    # The identity changes nothing.
    assert scene.transformed() == scene


def test_a_command_that_cannot_rotate_is_refused_by_name():
    base = load_language()
    text = (
        "%extend command: make_marker\n"
        'make_marker: "make_marker" arg{"id", ident{"7000"}} arg{"pos_x", coord_x} arg{"height", length}\n'
    )
    lang = build_language([*base.fragments, Fragment("marker.lark", text, "marker")], ("marker",))
    scene = lang.read("make_marker, id=7000, pos_x=1.0, height=2.0\n")
    with pytest.raises(SslangError, match="make_marker cannot be rotated: pos_x"):
        scene.transformed(yaw=0.3)
    # Translation alone is fine.
    assert scene.transformed(translation=(1.0, 0.0, 0.0))[0]["pos_x"] == 2.0

    wp = load_language(["wall_prim"])
    s = wp.read(
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_wall_prim, wall_id=0, pos_x=1.0, pos_y=0.1, pos_z=1.0, size_x=0.4, size_y=0.2, size_z=2.0\n"
    )
    with pytest.raises(SslangError, match="make_wall_prim is an axis-aligned box"):
        s.transformed(yaw=0.3)
    turned = s.transformed(yaw=math.pi / 2)[1]
    assert (turned["size_x"], turned["size_y"]) == (0.2, 0.4)


@pytest.mark.parametrize("exts", EXTENSIONS, ids=lambda e: "+".join(e) or "base")
def test_canonical_order_ignores_file_order_and_keeps_references(exts):
    from sslang.synth.sampler import sample_scene

    lang = load_language(exts)
    tok = lang.tokenizer("native")
    rng = np.random.default_rng(7)
    for index in range(4):
        scene = sample_scene(lang, seed=5, index=index)
        shuffled = scene.replace([scene.entities[k] for k in rng.permutation(len(scene))])
        a, b = scene.canonical(), shuffled.canonical()
        # The same targets whatever order the file lists its entities in...
        assert np.array_equal(tok.tokenize(a).tokens, tok.tokenize(b).tokens)
        # ...the same entities (ids and references untouched)...
        assert sorted((e.command, repr(e.values)) for e in a) == sorted((e.command, repr(e.values)) for e in scene)
        walls = [sort_key(e) for e in a if e.command == "make_wall"]
        assert walls == sorted(walls)


def test_canonical_order_keeps_each_door_on_its_wall():
    lang = load_language()
    tok = lang.tokenizer("native")
    from sslang.synth.sampler import sample_scene

    scene = sample_scene(lang, seed=2, index=1)
    walls = {e.id: e for e in scene if e.command == "make_wall"}
    back = tok.detokenize(tok.tokenize(scene.canonical()).tokens)
    back_walls = {e.id: e for e in back if e.command == "make_wall"}
    keys = ("a_x", "a_y", "b_x", "b_y")
    # Paired in canonical order, which detokenize keeps (it numbers the doors anew in that order,
    # so their ids pair up only where canonical order is id order).
    for e, f in zip(
        (e for e in scene.canonical() if e.command == "make_door"),
        (e for e in back if e.command == "make_door"),
        strict=True,
    ):
        w, v = walls[e["wall0_id"]], back_walls[f["wall0_id"]]
        assert all(abs(w[k] - v[k]) <= 0.05 for k in keys)


def test_the_dataset_targets_are_in_canonical_order(tmp_path):
    pytest.importorskip("torch")
    from sslang.neural.data import SceneDataset, toy_room

    lang = load_language()
    tok = lang.tokenizer("native")
    folder = toy_room(tmp_path / "room", 4.0, 3.0, door=True)
    scene = lang.read_file(folder / "ase_scene_language.txt")
    canon = SceneDataset([folder], lang, cache_dir=tmp_path / "cache")[0]
    file = SceneDataset([folder], lang, cache_dir=tmp_path / "cache", order="file")[0]
    origin = tuple(canon["origin"])
    assert canon["tokens"].tolist() == tok.tokenize(scene.canonical(), origin=origin).tokens.tolist()
    assert file["tokens"].tolist() == tok.tokenize(scene, origin=origin).tokens.tolist()
    # The toy room lists its walls around the loop; (z, y, x) order takes the far side left first.
    assert [e.id for e in scene.canonical() if e.command == "make_wall"] == [0, 1, 3, 2]
    with pytest.raises(SslangError, match="order must be one of canonical, file"):
        SceneDataset([folder], lang, cache_dir=tmp_path / "cache", order="random")
