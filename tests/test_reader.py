"""Reader and writer: golden identity files, real ASE files byte for byte, the lenient superset, bad input."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import needs_fixtures, real_files

from sslang import Entity, SceneError, load_language

HERE = Path(__file__).resolve().parent
GOLDEN = sorted((HERE / "golden").glob("*.ssl"))
BAD = sorted((HERE / "bad_input").glob("*.ssl"))


def _extensions(text: str) -> list[str]:
    for line in text.splitlines():
        if line.startswith("# ext:"):
            return line.split(":", 1)[1].split()
    return []


@pytest.mark.parametrize("path", GOLDEN, ids=[p.stem for p in GOLDEN])
def test_golden_files_are_their_own_canonical_form(path: Path):
    text = path.read_text(encoding="utf-8")
    scene = load_language(_extensions(text)).read(text, str(path))
    assert scene.write() == text
    assert not scene.warnings


@needs_fixtures
@pytest.mark.parametrize("path", real_files(), ids=lambda p: p.parent.name + "/" + p.name)
def test_real_files_read_and_write_byte_for_byte(path: Path, base):
    data = path.read_bytes()
    scene = base.read_file(path)
    assert scene.write().encode("utf-8") == data
    assert scene.final_newline == data.endswith(b"\n")


@needs_fixtures
def test_ase_ground_truth_entities(base):
    scene = base.read_file(real_files()[0])
    assert [e.command for e in scene].count("make_wall") == 8
    door = scene.find("make_door", 1000)
    assert (door["wall0_id"], door["wall1_id"]) == (2, 4)
    assert door.line == 9 and door.position("width") == (9, door.source.index("width=") + 7)
    assert isinstance(door["width"], float) and isinstance(door.id, int)


def test_values_are_typed_and_located(base):
    text = (
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_bbox, id=3000, class=chair, position_x=1.0, position_y=2.0, position_z=0.45, angle_z=1e-05, "
        "scale_x=0.5, scale_y=0.5, scale_z=0.9\n"
    )
    scene = base.read(text, "t.ssl")
    wall, box = scene
    assert wall.params == {
        "id": 0,
        "a_x": 0.0,
        "a_y": 0.0,
        "a_z": 0.0,
        "b_x": 4.0,
        "b_y": 0.0,
        "b_z": 0.0,
        "height": 2.5,
        "thickness": 0.0,
    }
    assert box["class"] == "chair" and box["angle_z"] == 1e-05
    assert box.line == 2 and box.position() == (2, 1) and box.position("class") == (2, 27)


LENIENT = (
    "# a comment, then a blank line\n"
    "\n"
    "make_wall , id = 0 ,a_x=0.0,  a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\r\n"
    "\tmake_window, id=2000, wall_id=0, wall1_id=-1, position_x=2.0, position_y=0.0, position_z=1.5, width=1.0, "
    "height=1.2  # alias\n"
)


def test_lenient_superset_reads_and_formats_canonically(base):
    scene = base.read(LENIENT, "lenient.ssl")
    assert [e.command for e in scene] == ["make_wall", "make_window"]
    assert scene[1]["wall0_id"] == 0
    assert scene.write() == (
        "# a comment, then a blank line\n"
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_window, id=2000, wall0_id=0, wall1_id=-1, position_x=2.0, position_y=0.0, position_z=1.5, "
        "width=1.0, height=1.2  # alias\n"
    )
    # The formatted text is a fixed point.
    assert base.read(scene.write()).write() == scene.write()


def test_grammar_accepts_the_lenient_superset(base):
    tree = base.lark.parse(LENIENT)
    assert len(tree.children) == 2


def test_empty_and_blank_files(base):
    assert len(base.read("")) == 0
    assert base.read("").write() == ""
    assert len(base.read("\n\n   \n")) == 0


def test_out_of_order_keys_error_strict_and_reorder_lenient(base):
    line = "make_wall, a_x=0.0, id=0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0"
    with pytest.raises(SceneError, match="out of order"):
        base.read(line)
    scene = base.read(line, lenient=True)
    assert scene[0]["id"] == 0 and scene.warnings[0].severity == "warning"
    assert scene.write().startswith("make_wall, id=0, a_x=0.0")


@pytest.mark.parametrize("path", BAD, ids=[p.stem for p in BAD])
def test_bad_input_reports_each_error_with_its_location(path: Path):
    text = path.read_text(encoding="utf-8")
    expect = [ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("# expect:")]
    hints = [ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("# expect-hint:")]
    lang = load_language(_extensions(text))
    with pytest.raises(SceneError) as info:
        lang.read(text, path.name)
    errors = [d for d in info.value.diagnostics if d.severity == "error"]
    for e in expect:
        loc, message = e.split(": ", 1)
        line, col = map(int, loc.split(":"))
        match = [d for d in errors if (d.line, d.column) == (line, col) and message in d.message]
        assert match, f"no error {e!r} in {[str(d) for d in errors]}"
        rendered = str(match[0])
        assert rendered.startswith(f"{path.name}:{line}:{col}: error:")
        assert "^" in rendered  # the caret line
    for h in hints:
        assert any(h in d.hint for d in errors)
    # Lenient mode keeps every line that has no error of its own.
    scene = lang.read(text, path.name, lenient=True)
    bad_lines = {d.line for d in errors}
    kept = {e.line for e in scene}
    assert not kept & bad_lines
    assert all(w.severity == "warning" for w in scene.warnings)


def test_unknown_class_label_is_a_warning_not_an_error(base):
    scene = base.read(
        "make_bbox, id=3000, class=spaceship, position_x=1.0, position_y=2.0, position_z=0.5, "
        "angle_z=0.0, scale_x=1.0, scale_y=1.0, scale_z=1.0"
    )
    assert scene[0]["class"] == "spaceship"
    assert scene.warnings[0].severity == "warning" and "not a known object_class" in scene.warnings[0].message


def test_non_utf8_file_is_a_located_error(tmp_path, base):
    p = tmp_path / "latin1.ssl"
    p.write_bytes(b"make_wall, id=0\n# caf\xe9\n")
    with pytest.raises(SceneError, match=r"latin1.ssl:2:6: error: the line is not UTF-8 text \(byte 0xe9\)"):
        base.read_file(p)


def test_entity_make_and_replace(base):
    e = Entity.make(
        base, "make_wall", id=3, a_x=0.0, a_y=0.0, a_z=0.0, b_x=1.0, b_y=0.0, b_z=0.0, height=2.0, thickness=0.0
    )
    assert e.replace(height=3.0)["height"] == 3.0 and e["height"] == 2.0
    with pytest.raises(TypeError, match="make_wall needs a_x="):
        Entity.make(base, "make_wall", id=3)


def test_optional_parameters_are_written_only_when_given_or_not_default():
    lang = load_language(["door_state"])
    base_door = (
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, position_y=0.0, position_z=1.0, "
        "width=0.9, height=2.0"
    )
    scene = lang.read(base_door)
    assert scene[1]["open_degree"] == 0.0 and scene[1]["hinge_side"] == "left"
    assert scene.write() == base_door
    explicit = base_door + ", open_degree=0.0"
    assert lang.read(explicit).write() == explicit
    opened = scene[1].replace(open_degree=1.5)
    assert opened.decl.name == "make_door" and "open_degree=1.5" in scene.replace([scene[0], opened]).write()


# -- issue 14 ------------------------------------------------------------------------------------

_W = "make_wall, id={}, a_x=0.0, a_y=0.0, a_z=0.0, b_x=1.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0"


def test_a_lone_cr_ends_a_line(base):
    for sep in ("\r", "\r\n", "\n"):
        scene = base.read(sep.join(_W.format(i) for i in range(7)) + sep, "mac.ssl")
        assert [e.line for e in scene] == list(range(1, 8)) and scene.final_newline


def test_errors_of_one_line_are_capped_and_counted(base):
    from sslang.reader import MAX_ERRORS_PER_LINE

    line = "make_wall, id=0, " + ", ".join(f"q{i}=1" for i in range(500))
    with pytest.raises(SceneError) as e:
        base.read(line, "x.ssl")
    diags = e.value.diagnostics
    assert len(diags) == MAX_ERRORS_PER_LINE + 1
    assert diags[-1].message == f"{500 + 1 - MAX_ERRORS_PER_LINE} more error(s) on this line not shown"


def test_a_long_source_line_is_shown_around_the_caret():
    from sslang.errors import Diagnostic

    text = "a" * 5000 + "XYZ" + "b" * 5000
    shown = str(Diagnostic("f.ssl", 1, 5001, "here", text)).splitlines()
    assert shown[1].startswith("    ...") and shown[1].endswith("...") and len(shown[1]) < 140
    assert shown[1][shown[2].index("^") : shown[2].index("^") + 3] == "XYZ"


def test_undecodable_lines_are_errors_at_their_byte_or_skipped(base):
    data = (_W.format(0) + "\n" + _W.format(1) + "\xff\n# \xe9\n").encode("latin-1")
    with pytest.raises(SceneError) as e:
        base.reader.read_bytes(data, "l.ssl")
    assert [(d.line, d.column) for d in e.value.diagnostics] == [(2, len(_W.format(1)) + 1), (3, 3)]
    scene = base.reader.read_bytes(data, "l.ssl", lenient=True)
    assert len(scene) == 1 and all("\ufffd" in d.source_line for d in scene.warnings)
    assert "\udcff" not in scene.write()


def test_a_comment_after_a_skipped_line_never_becomes_the_pragma(base):
    from sslang.catalog import pragma_extensions

    text = "make_wal, id=0\n# ext: pillar\n" + _W.format(0) + "\n"
    assert pragma_extensions(text) == ()
    out = base.read(text, "p.ssl", lenient=True).write()
    assert pragma_extensions(out) == () and out.startswith("## ext: pillar\n")
    leading = "# ext: pillar\n" + _W.format(0) + "\n"
    assert base.read(leading, lenient=True).write() == leading


def test_duplicate_ids_name_the_first_line_in_file_order(base):
    text = "make_wall,  id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=1.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
    text += _W.format(0) + "\n"  # the first takes the general path (two spaces), the second the fast one
    with pytest.raises(SceneError, match=r"<string>:2:15: error: duplicate id 0: .* already defined on line 1"):
        base.read(text)


def test_a_number_that_overflows_a_float_is_out_of_range_not_inf(base):
    text = "make_wall, id=0, a_x=1e400, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
    with pytest.raises(SceneError) as e:
        base.read(text)
    assert "<string>:1:22: error: make_wall a_x: a number too large for a float" in str(e.value)
    with pytest.raises(SceneError, match="inf is not allowed: values must be finite numbers"):
        base.read(text.replace("1e400", "inf"))
