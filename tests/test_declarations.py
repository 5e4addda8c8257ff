"""Declarations: what the .lark files declare, and bad declarations reported where they are written."""

from __future__ import annotations

from pathlib import Path

import pytest

from sslang import DeclarationError, SslangError, load_language
from sslang.catalog import base_fragments
from sslang.declarations import Fragment
from sslang.language import build_language
from sslang.values import Enum, Ident, Label, Real, Ref

HERE = Path(__file__).resolve().parent
BAD = sorted((HERE / "bad_declarations").glob("*.lark"))


def test_base_commands_and_parameters_in_canonical_order(base):
    assert list(base.commands) == ["make_wall", "make_door", "make_window", "make_bbox"]
    wall = base.command("make_wall")
    assert wall.keys == ("id", "a_x", "a_y", "a_z", "b_x", "b_y", "b_z", "height", "thickness")
    door = base.command("make_door")
    assert door.keys == ("id", "wall0_id", "wall1_id", "position_x", "position_y", "position_z", "width", "height")
    assert door.param("wall_id").key == "wall0_id"  # the alias
    bbox = base.command("make_bbox")
    assert bbox.keys[:2] == ("id", "class")


def test_types_carry_their_declared_metadata(base):
    ax = base.command("make_wall").param("a_x").type
    assert isinstance(ax, Real) and (ax.min, ax.max, ax.resolution, ax.axis, ax.unit) == (-50.0, 50.0, 0.05, "x", "m")
    height = base.command("make_wall").param("height").type
    assert isinstance(height, Real) and height.name == "length" and height.axis == ""
    ident = base.command("make_window").ident
    assert isinstance(ident.type, Ident) and ident.type.first == 2000
    w1 = base.command("make_door").param("wall1_id").type
    assert isinstance(w1, Ref) and (w1.command, w1.none) == ("make_wall", -1)
    w0 = base.command("make_door").param("wall0_id").type
    assert isinstance(w0, Ref) and w0.none is None
    cls = base.command("make_bbox").param("class").type
    assert isinstance(cls, Label) and "picture_frame" in cls.vocabulary and "chair" in cls.vocabulary


def test_extensions_add_commands_and_override_door(full):
    assert list(full.commands)[4:] == ["make_prim", "make_curved_wall", "make_wall_prim", "make_pillar"]
    door = full.command("make_door")
    assert door.keys[-3:] == ("open_degree", "hinge_side", "open_direction")
    assert door.extended_by == ("door_state",)
    hinge = door.param("hinge_side")
    assert hinge.optional and hinge.default == "left" and isinstance(hinge.type, Enum)
    assert full.command("make_prim").extension == "prim"
    assert full.command("make_prim").param("bbox_id").type.command == "make_bbox"


def test_dependency_order_puts_referenced_commands_first(full):
    order = full.order
    for name in order:
        for p in full.commands[name].params:
            if isinstance(p.type, Ref):
                assert order.index(p.type.command) < order.index(name)


def test_language_is_cached_immutable_and_hashed(base):
    assert load_language() is base
    assert load_language(["prim"]) is load_language(["prim"])
    assert load_language(["prim"]).hash != base.hash
    # Same declarations, same hash, however they are loaded.
    again = build_language(base_fragments())
    assert again.hash == base.hash and again is not base
    with pytest.raises(TypeError):
        base.commands["make_x"] = None  # a read-only mapping
    with pytest.raises(AttributeError):
        base.hash = "x"


def test_hash_depends_on_declaration_text():
    frags = base_fragments()
    changed = [Fragment(f.name, f.text.replace('"25.6"', '"30.0"')) for f in frags]
    assert build_language(changed).hash != build_language(frags).hash


def test_unknown_extension_is_a_clear_error():
    with pytest.raises(SslangError, match=r"unknown extension 'prm'; did you mean 'prim'\?"):
        load_language(["prm"])
    with pytest.raises(SslangError, match="extension file not found"):
        load_language(["nowhere/x.lark"])


def test_unknown_command_lookup_suggests(base):
    with pytest.raises(SslangError, match="did you mean 'make_door'"):
        base.command("make_dor")


@pytest.mark.parametrize("path", BAD, ids=[p.stem for p in BAD])
def test_bad_declaration_names_file_and_line(path: Path):
    expect = [ln.split(":", 1)[1].strip() for ln in path.read_text().splitlines() if ln.startswith("// expect:")]
    hints = [ln.split(":", 1)[1].strip() for ln in path.read_text().splitlines() if ln.startswith("// expect-hint:")]
    with pytest.raises(DeclarationError) as info:
        load_language([str(path)])
    diags = info.value.diagnostics
    assert len(diags) == len(expect)
    for d, e in zip(diags, expect, strict=True):
        line, message = e.split(": ", 1)
        assert d.file == str(path)
        assert d.line == int(line)
        assert message in d.message
        assert f"{path}:{line}:" in str(d)
    for d, h in zip(diags, hints, strict=False):
        assert h in d.hint


def test_grammar_text_is_the_merged_declarations(full):
    text = full.grammar
    assert "make_prim:" in text and "%override make_door" in text and "coord_x:" in text
    assert full.lark.parse(
        "make_pillar, id=4000, shape=round, position_x=1.0, position_y=1.0, position_z=0.0, width=0.3, height=2.5\n"
    )


def test_extension_packages_are_discovered_through_entry_points(tmp_path, monkeypatch):
    # A third-party package: a module with its declaration beside it, registered in the
    # "sslang.extensions" entry-point group of an installed distribution.
    pkg = tmp_path / "sslang_shelves"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "shelf.py").write_text("GEOMETRY = {}\n")
    (pkg / "shelf.lark").write_text(
        '%extend command: make_shelf\nmake_shelf: "make_shelf" arg{"id", ident{"7000"}} arg{"depth", size}\n'
    )
    dist = tmp_path / "sslang_shelves-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: sslang-shelves\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[sslang.extensions]\nshelf = sslang_shelves.shelf\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    from sslang.language import available_extensions

    assert "shelf" in available_extensions()
    lang = load_language(["shelf"])
    assert "make_shelf" in lang.commands and lang.modules["shelf"] == "sslang_shelves.shelf"
    assert lang.read("make_shelf, id=7000, depth=0.3")[0]["depth"] == 0.3
