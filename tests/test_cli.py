"""The command line: exit codes, located messages on stderr, JSON outputs, no tracebacks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from sslang.cli import main

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden"
BAD = ROOT / "tests" / "bad_input"


def run(*args: str, input: str | None = None):
    return CliRunner().invoke(main, list(args), input=input, catch_exceptions=False)


def test_check_valid_files_and_folders_exit_0():
    r = run("check", str(GOLDEN / "base.ssl"), str(GOLDEN / "comments.ssl"))
    assert r.exit_code == 0, r.output
    r = run(
        "check",
        "--ext",
        "prim",
        "--ext",
        "curved_wall",
        "--ext",
        "wall_prim",
        "--ext",
        "door_state",
        "--ext",
        "pillar",
        str(GOLDEN),
    )
    assert r.exit_code == 0, r.output
    assert "4 file(s)" in r.stderr


def test_check_invalid_exits_1_with_every_located_message():
    r = run("check", str(BAD / "several_errors.ssl"))
    assert r.exit_code == 1
    assert "several_errors.ssl:4:1: error: unknown command 'make_windoe'" in r.stderr
    assert "several_errors.ssl:5:79: error:" in r.stderr and "several_errors.ssl:6:42: error:" in r.stderr
    assert "Traceback" not in r.output


def test_check_json_lines():
    r = run("check", "--json", str(BAD / "nan.ssl"))
    assert r.exit_code == 1
    d = json.loads(r.stdout.splitlines()[0])
    assert (d["line"], d["column"], d["severity"]) == (2, 22, "error")


def test_usage_errors_exit_2():
    assert run("check").exit_code == 2
    assert run("check", "no/such/file.ssl").exit_code == 2
    r = run("chekc", "x")
    assert r.exit_code == 2 and "did you mean 'check'" in r.output
    assert run("tokenize", str(GOLDEN / "base.ssl"), "--profile", "bpe").exit_code == 2


def test_an_extension_that_names_nothing_is_a_usage_error(tmp_path):
    r = run("check", "--ext", "prm", str(GOLDEN / "base.ssl"))
    assert r.exit_code == 2 and "did you mean 'prim'" in r.stderr
    r = run("commands", "--ext", "foo")
    assert r.exit_code == 2 and "unknown extension 'foo'" in r.stderr
    r = run("check", "--ext", "prim", "--ext", str(tmp_path / "nope.lark"), str(GOLDEN / "base.ssl"))
    assert r.exit_code == 2 and "extension file not found" in r.stderr
    # an extension that exists but whose declarations are invalid is bad input
    (tmp_path / "bad.lark").write_text("%extend command: make_x\nmake_x: nonsense\n")
    assert run("commands", "--ext", str(tmp_path / "bad.lark")).exit_code == 1


def test_an_input_that_does_not_exist_is_a_usage_error(tmp_path):
    missing = str(tmp_path / "nonexist.ssl")
    for args in (["fmt", missing], ["tokenize", missing], ["compile", missing, "-o", str(tmp_path / "x.glb")]):
        r = run(*args)
        assert r.exit_code == 2 and f"{missing}: No such file or directory" in r.stderr, args
    r = run("fmt", str(tmp_path))
    assert r.exit_code == 1 and "Is a directory" in r.stderr  # there, but not a scene file


def test_check_of_a_folder_without_scene_files_is_an_error(tmp_path):
    (tmp_path / "notes.md").write_text("not a scene")
    r = run("check", str(tmp_path))
    assert r.exit_code == 1 and f"{tmp_path}: no scene files (*.ssl, *.txt) in the folder" in r.stderr
    assert "ok" not in r.stderr
    r = run("check", str(GOLDEN / "base.ssl"), str(tmp_path))
    assert r.exit_code == 1


def test_fmt_prints_canonical_text():
    messy = "make_wall , id=0,a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0  \r\n"
    r = run("fmt", "-", input=messy)
    assert r.exit_code == 0
    assert (
        r.stdout == "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
    )
    text = (GOLDEN / "no_final_newline.ssl").read_text()
    assert run("fmt", str(GOLDEN / "no_final_newline.ssl")).stdout == text


def test_tokenize_json_and_detokenize_round_trip(tmp_path):
    r = run("tokenize", str(GOLDEN / "base.ssl"), "--json")
    assert r.exit_code == 0
    payload = json.loads(r.stdout)
    assert set(payload) >= {"tokens", "slots", "profile", "language"}
    assert len(payload["tokens"]) == len(payload["slots"]) and payload["tokens"][0] == 1
    p = tmp_path / "t.json"
    p.write_text(r.stdout)
    back = run("detokenize", str(p))
    assert back.exit_code == 0 and back.stdout.count("make_wall") == 8


def test_tokenize_ase_with_origin():
    r = run("tokenize", str(GOLDEN / "base.ssl"), "--profile", "ase", "--origin", "-1,-1,0", "--json")
    assert r.exit_code == 0
    payload = json.loads(r.stdout)
    assert payload["origin"] == [-1.0, -1.0, 0.0] and payload["tokens"][2] == 7
    assert run("tokenize", str(GOLDEN / "base.ssl"), "--origin", "1,2").exit_code == 2


def test_tokenize_error_is_located():
    wall = "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=40.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
    r = run("tokenize", "-", "--profile", "ase", "--json", input=wall)
    assert r.exit_code == 1 and "make_wall 0 (line 1): b_x=40.0 is outside the ase range" in r.stderr
    # The profile writes a wall's corners in order (a before b): the error names the key the value
    # was written under, and its caret stands under it.
    swapped = "make_wall, id=2, a_x=3.5, a_y=0.0, a_z=0.0, b_x=-2.4, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
    r = run("tokenize", "-", "--profile", "ase", "--origin", "0,0,0", "--json", input=swapped)
    assert r.exit_code == 1 and "<stdin>:1:49: error: make_wall 2 (line 1): b_x=-2.4 is outside" in r.stderr, r.stderr


def test_detokenize_rejects_bad_json_and_other_languages(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    r = run("detokenize", str(p))
    assert r.exit_code == 1 and "expected JSON" in r.stderr
    p.write_text(json.dumps({"tokens": [1, 3], "language": "0" * 64}))
    r = run("detokenize", str(p))
    assert r.exit_code == 1 and "another language" in r.stderr
    p.write_text(json.dumps({"tokens": [1, 2, 5, 3]}))
    r = run("detokenize", str(p))
    assert r.exit_code == 1 and "needs 8 value tokens" in r.stderr


def test_corpus_refuses_to_overwrite(tmp_path):
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "a.ssl").write_text((GOLDEN / "base.ssl").read_text())
    out = tmp_path / "c.npz"
    assert run("tokenize", str(tmp_path / "in"), "-o", str(out)).exit_code == 0
    r = run("tokenize", str(tmp_path / "in"), "-o", str(out))
    assert r.exit_code == 1 and "--force" in r.stderr
    assert run("tokenize", str(tmp_path / "in"), "-o", str(out), "--force").exit_code == 0


def test_commands_and_grammar_are_generated_from_declarations():
    r = run("commands", "--ext", "pillar")
    assert r.exit_code == 0 and "make_pillar [pillar]" in r.stdout and "one of round | square" in r.stdout
    d = json.loads(run("commands", "--json").stdout)
    assert [c["name"] for c in d["commands"]] == ["make_wall", "make_door", "make_window", "make_bbox"]
    g = run("grammar", "--ext", "prim").stdout
    assert "make_prim:" in g and "%extend command: make_prim" in g
    assert "prim" in run("extensions").stdout
    stairs = Path(__file__).resolve().parents[1] / "examples" / "stairs" / "stairs.lark"
    listed = run("extensions", "--ext", str(stairs))
    assert listed.exit_code == 0 and f"stairs         {stairs} (--ext)" in listed.stdout
    assert run("extensions", "--ext", "nosuch").exit_code == 2


def test_user_extension_by_path(tmp_path):
    lark = ROOT / "examples" / "stairs" / "stairs.lark"
    house = ROOT / "examples" / "stairs" / "house.ssl"
    assert run("check", str(house)).exit_code == 0  # its "# ext: stairs.lark" comment selects the extension
    bare = tmp_path / "house.ssl"
    bare.write_text("\n".join(ln for ln in house.read_text().splitlines() if not ln.startswith("# ext:")))
    r = run("check", str(bare))
    assert r.exit_code == 1 and "unknown command 'make_stairs'" in r.stderr
    assert run("check", "--ext", str(lark), str(bare)).exit_code == 0


def test_pragma_selects_extensions_and_missing_extension_hints():
    assert run("check", str(ROOT / "examples" / "extensions.ssl")).exit_code == 0
    door = (
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, position_y=0.0, position_z=1.0, "
        "width=0.9, height=2.0, open_degree=0.5\n"
    )
    r = run("fmt", "-", input=door)
    assert r.exit_code == 1 and "select it with --ext door_state" in r.stderr
    assert run("fmt", "-", input="# ext: door_state\n" + door).exit_code == 0


def test_help_describes_the_tool():
    r = run("--help")
    assert r.exit_code == 0
    for word in ("check", "fmt", "tokenize", "detokenize", "commands", "grammar", "--ext"):
        assert word in r.stdout


@pytest.mark.parametrize("args", [["check", str(BAD / "nan.ssl")], ["fmt", str(BAD / "missing_comma.ssl")]])
def test_console_script_never_prints_a_traceback(args):
    p = subprocess.run([sys.executable, "-m", "sslang", *args], capture_output=True, text=True, check=False)
    assert (p.returncode == 1 and "Traceback" not in p.stderr and ":2:" in p.stderr) or ":3:" in p.stderr


def test_check_reads_stdin():
    r = run("check", "-", input="make_wall, id=0\n")
    assert r.exit_code == 1 and "<stdin>:1:" in r.stderr and "make_wall is missing" in r.stderr
    assert run("check", "-", input=(GOLDEN / "base.ssl").read_text()).exit_code == 0
