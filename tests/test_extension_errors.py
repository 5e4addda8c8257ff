"""Mistakes in an extension's files, and in the ``# ext:`` comments naming them, are located
messages (FILE:LINE:COL or FILE:LINE, the function's file and line), never tracebacks;
``--debug`` shows the traceback for the extension's author."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sslang import load_language
from sslang.cli import main
from sslang.errors import SslangError, TokenizeError
from sslang.synth.draft import Draft
from sslang.synth.plan import Plan

ROOT = Path(__file__).resolve().parents[1]
EXT_DIR = ROOT / "tests" / "extensions"


def run(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture()
def ext(tmp_path) -> Path:
    for f in EXT_DIR.iterdir():
        if f.suffix in (".lark", ".py", ".ssl"):
            shutil.copy(f, tmp_path / f.name)
    return tmp_path


def patch(path: Path, old: str, new: str) -> int:
    """Replace ``old`` by ``new`` in a file; the line number of the change."""
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    return text[: text.index(old)].count("\n") + 1


def test_a_geometry_that_raises_is_located_at_the_entity_and_the_function(ext):
    line = patch(ext / "radiator.py", "    wall = ctx.entity(", "    1 / 0\n    wall = ctx.entity(")
    r = run("compile", "--ext", ext / "radiator.lark", ext / "room.ssl", "-o", ext / "room.glb")
    assert r.exit_code == 1
    assert (
        f"room.ssl:8:1: error: make_radiator 7000: GEOMETRY raised ZeroDivisionError: division by zero "
        f"at radiator.py:{line}" in r.stderr
    )
    assert "Traceback" not in r.output and not (ext / "room.glb").exists()
    debug = run("--debug", "compile", "--ext", ext / "radiator.lark", ext / "room.ssl", "-o", ext / "room.glb")
    assert debug.exit_code == 1
    assert "Traceback (most recent call last)" in debug.stderr and "1 / 0" in debug.stderr


def test_a_geometry_that_returns_something_else_names_what_it_returned(ext):
    patch(
        ext / "radiator.py", '    return [box(c, (e["width"]', '    return (1.0, 2.0)\n    return [box(c, (e["width"]'
    )
    r = run("compile", "--ext", ext / "radiator.lark", ext / "room.ssl", "-o", ext / "room.glb")
    assert r.exit_code == 1
    assert re.search(
        r"room\.ssl:9:1: error: make_radiator 7001: GEOMETRY \(radiator\.py:\d+\) returned float 1\.0", r.stderr
    )
    assert "Traceback" not in r.output


def test_a_sampler_that_raises_names_the_seed_scene_and_line(ext, tmp_path):
    line = patch(ext / "radiator.py", "        w = plan.walls[k]\n", "        w = plan.walls[k]\n        {}['x']\n") + 1
    r = run(
        "synth",
        "--ext",
        ext / "radiator.lark",
        "--out",
        tmp_path / "d",
        "--scenes",
        "1",
        "--seed",
        "3",
        "--no-points",
        "-q",
    )
    assert r.exit_code == 1
    assert f"seed 3 scene 0: make_radiator: SAMPLER emit raised KeyError: 'x' at radiator.py:{line}" in r.stderr
    assert "Traceback" not in r.output


def test_draft_add_with_an_unknown_key_suggests_the_closest():
    lang = load_language([str(EXT_DIR / "radiator.lark")])
    draft = Draft(lang, Plan([], [], [], 2.5), np.random.default_rng(0))
    with pytest.raises(SslangError, match=r"make_desk has no parameter 'lges'; did you mean 'legs'\?"):
        draft.add(
            "make_desk",
            position_x=0.0,
            position_y=0.0,
            position_z=0.0,
            angle_z=0.0,
            width=1.0,
            depth=0.5,
            height=0.7,
            lges=4,
        )
    with pytest.raises(SslangError, match="missing legs="):
        draft.add(
            "make_desk", position_x=0.0, position_y=0.0, position_z=0.0, angle_z=0.0, width=1.0, depth=0.5, height=0.7
        )


def test_a_bad_pragma_is_located_and_check_goes_on(tmp_path):
    (tmp_path / "a.ssl").write_text("# a room\n#  ext: prim missing.lark\nmake_wall, id=0\n")
    (tmp_path / "b.ssl").write_text("# ext: pilar\n")
    good = (ROOT / "tests" / "golden" / "base.ssl").read_text()
    (tmp_path / "c.ssl").write_text(good)
    r = run("check", tmp_path)
    assert r.exit_code == 1
    assert "a.ssl:2:14: error: the '# ext:' comment names missing.lark, which is not there" in r.stderr
    assert "b.ssl:1:8: error: unknown extension 'pilar'; did you mean 'pillar'?" in r.stderr
    assert "3 file(s)" in r.stderr and "2 invalid" in r.stderr  # the last file was checked too
    r = run("check", "--json", tmp_path)
    rows = [json.loads(x) for x in r.stdout.splitlines()]
    assert [(Path(d["file"]).name, d["line"], d["column"]) for d in rows] == [("a.ssl", 2, 14), ("b.ssl", 1, 8)]


def test_a_lark_that_is_not_utf8_is_located(tmp_path):
    (tmp_path / "bad.lark").write_bytes(b"// caf\xe9\n%extend command: make_x\n")
    r = run("check", "--ext", tmp_path / "bad.lark", ROOT / "tests" / "golden" / "base.ssl")
    assert r.exit_code == 1
    assert "bad.lark:1:7: error: the declaration file is not UTF-8 (byte 0xe9)" in r.stderr
    (tmp_path / "s.ssl").write_text("# ext: bad.lark\n")
    r = run("check", tmp_path / "s.ssl")
    assert r.exit_code == 1 and "s.ssl:1:8:" in r.stderr and "not UTF-8" in r.stderr
    assert "Traceback" not in r.output


@pytest.mark.parametrize("name", ["x" * 300, "x" * 300 + ".lark", "a/" + "y" * 300 + ".lark", "bad name!"])
def test_absurd_extension_names_are_messages(name):
    r = run("check", "--ext", name, ROOT / "tests" / "golden" / "base.ssl")
    assert r.exit_code == 2  # names no extension: a usage error
    assert "Traceback" not in r.output
    assert "extension" in r.stderr


def test_a_tokenizer_refuses_a_command_its_language_lacks():
    lang = load_language([str(EXT_DIR / "radiator.lark")])
    scene = lang.read_file(EXT_DIR / "room.ssl")
    for profile in ("native", "ase"):
        with pytest.raises(TokenizeError, match="language does not declare make_radiator"):
            load_language().tokenizer(profile).tokenize(scene)
    door_state = load_language(["door_state"]).read(
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, position_y=0.0, position_z=1.0, width=0.9, "
        "height=2.0, open_degree=0.5, hinge_side=left, open_direction=in\n"
    )
    with pytest.raises(TokenizeError, match="declares other parameters for make_door"):
        load_language().tokenizer("native").tokenize(door_state)


def test_the_ase_profile_names_a_command_it_cannot_express(tmp_path):
    (tmp_path / "lamp.lark").write_text(
        '%extend command: make_lamp\nmake_lamp: "make_lamp" arg{"id", ident{"8000"}} arg{"pillar", ref{"make_pillar"}} '
        'arg{"height", size}\n'
    )
    lang = load_language(["pillar", str(tmp_path / "lamp.lark")])
    scene = lang.read(
        "make_pillar, id=4000, shape=round, position_x=0.0, position_y=0.0, position_z=0.0, width=0.3, height=2.5\n"
        "make_lamp, id=8000, pillar=4000, height=1.8\n"
    )
    with pytest.raises(TokenizeError, match=r"make_lamp 8000 \(line 2\): the ase profile cannot express make_lamp"):
        lang.tokenizer("ase").tokenize(scene)
    assert len(lang.tokenizer("native").tokenize(scene)) > 10  # the native profile can
    (tmp_path / "s.ssl").write_text("# ext: pillar lamp.lark\n" + scene.write())
    r = run("tokenize", tmp_path / "s.ssl", "--profile", "ase")
    assert r.exit_code == 1 and "cannot express make_lamp" in r.stderr and "Traceback" not in r.output


def test_the_ase_profile_stays_bit_exact_for_the_base_commands():
    base, radiator = load_language(), load_language([str(EXT_DIR / "radiator.lark")])
    text = (ROOT / "examples" / "apartment.ssl").read_text()
    a = base.tokenizer("ase").tokenize(base.read(text))
    b = radiator.tokenizer("ase").tokenize(radiator.read(text))
    assert a.tokens.tolist() == b.tokens.tolist() and a.slots.tolist() == b.slots.tolist()


def test_a_declared_key_with_a_space_is_rejected_at_load(tmp_path):
    (tmp_path / "x.lark").write_text(
        '%extend command: make_x\nmake_x: "make_x" arg{"id", ident{"7000"}} arg{"my key", size}\n'
    )
    r = run("commands", "--ext", tmp_path / "x.lark")
    assert r.exit_code == 1
    assert "x.lark:2:" in r.stderr and "parameter key 'my key' must be a word" in r.stderr


def test_an_unknown_command_declared_by_a_lark_beside_the_scene_gets_the_ext_hint(ext):
    text = (ext / "room.ssl").read_text().replace("# ext: radiator.lark\n", "")
    (ext / "bare.ssl").write_text(text)
    r = run("check", ext / "bare.ssl")
    assert r.exit_code == 1
    assert "radiator.lark beside this file declares it: select it with --ext" in r.stderr
    assert "'# ext: radiator.lark'" in r.stderr
    r = run("compile", ext / "bare.ssl", "-o", ext / "bare.glb")
    assert r.exit_code == 1 and "radiator.lark beside this file declares it" in r.stderr


def test_a_door_written_as_the_paper_writes_it_defaults_wall1_id(tmp_path):
    wall = "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
    door = "make_door, id=1000, wall_id=0, position_x=1.0, position_y=0.0, position_z=1.0, width=0.9, height=2.0\n"
    (tmp_path / "paper.ssl").write_text(wall + door)
    assert run("check", tmp_path / "paper.ssl").exit_code == 0
    r = run("fmt", tmp_path / "paper.ssl")
    assert "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0" in r.stdout
    # The canonical key still needs its partner: a missing wall1_id there is an error.
    (tmp_path / "canon.ssl").write_text(wall + door.replace("wall_id=0", "wall0_id=0"))
    r = run("check", tmp_path / "canon.ssl")
    assert r.exit_code == 1 and "missing wall1_id" in r.stderr
