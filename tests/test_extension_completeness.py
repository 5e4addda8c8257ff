"""A command the project has never seen works in every tool (issue 10's acceptance test).

The test-only extension ``tests/extensions/radiator.lark`` declares commands unlike any shipped
one: ``make_radiator`` hangs on a wall (a wall reference, an enumeration, an optional depth) and
``make_desk`` is a parametric table (an integer, a boolean and optional parameters); its module
imports a helper file beside it. Every subcommand is run on it, through the ``# ext:`` comment
and through ``--ext``.
"""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sslang import load_language
from sslang.cli import main
from sslang.cli.main import LAZY_COMMANDS

ROOT = Path(__file__).resolve().parents[1]
EXT_DIR = ROOT / "tests" / "extensions"
LARK = EXT_DIR / "radiator.lark"
ROOM = EXT_DIR / "room.ssl"
NEW = ("make_radiator", "make_desk")

#: Subcommands this test runs; a subcommand registered in LAZY_COMMANDS and missing here fails
#: test_every_subcommand_is_covered. ``predict`` is covered once it exists (test_predict below).
COVERED = {
    "check",
    "fmt",
    "commands",
    "grammar",
    "extensions",
    "tokenize",
    "detokenize",
    "compile",
    "render",
    "eval",
    "synth",
    "stats",
    "scan",
    "predict",
}
#: Subcommands that never read a scene file of the language (training and checkpoints); their
#: own tests cover them.
NOT_SCENE_TOOLS = {"train", "model"}


def run(*args: str, input: str | None = None):
    return CliRunner().invoke(main, [str(a) for a in args], input=input, catch_exceptions=False)


@pytest.fixture()
def room(tmp_path) -> Path:
    """The example room and the extension beside it, in a folder of its own."""
    for f in EXT_DIR.iterdir():
        if f.suffix in (".lark", ".py", ".ssl"):
            shutil.copy(f, tmp_path / f.name)
    return tmp_path / "room.ssl"


def test_every_subcommand_is_covered():
    missing = set(LAZY_COMMANDS) - COVERED - NOT_SCENE_TOOLS
    assert not missing, f"subcommands without a completeness check: {sorted(missing)}"


def test_check_fmt_commands_grammar_extensions(room):
    r = run("check", room)
    assert r.exit_code == 0, r.output
    assert "9 entities: ok" in r.stderr
    r = run("fmt", room)
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith("# ext: radiator.lark\n")
    assert "make_desk, id=7500" in r.stdout and "drawer=True" in r.stdout
    assert "depth=0.1" not in r.stdout.splitlines()[7]  # an optional value at its default is left out
    r = run("commands", "--ext", LARK, "--json")
    names = [c["name"] for c in json.loads(r.stdout)["commands"]]
    assert names[-2:] == list(NEW)
    assert "make_desk" in run("grammar", "--ext", LARK).stdout
    assert run("extensions").exit_code == 0


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_tokenize_file_by_pragma_and_detokenize(room, profile):
    r = run("tokenize", room, "--profile", profile, "--json")
    assert r.exit_code == 0, r.output
    payload = json.loads(r.stdout)
    lang = load_language([str(room.with_suffix(".lark").with_name("radiator.lark"))])
    tok = lang.tokenizer(profile)
    commands = {tok.command_token[c] for c in NEW}
    t = payload["tokens"]
    assert (
        sum(b in commands for a, b in itertools.pairwise(t) if a == tok.part) == 3
    )  # two radiators, a desk: none dropped
    (room.parent / "tok.json").write_text(r.stdout)
    back = run("detokenize", room.parent / "tok.json", "--ext", room.parent / "radiator.lark")
    assert back.exit_code == 0, back.output
    assert back.stdout.count("make_radiator") == 2 and back.stdout.count("make_desk") == 1


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_tokenize_folder_by_pragma(room, profile):
    (room.parent / "second.ssl").write_text(room.read_text().replace("legs=4", "legs=5"))
    r = run("tokenize", room.parent, "--profile", profile, "-o", room.parent / "corpus.npz")
    assert r.exit_code == 0, r.output
    with np.load(room.parent / "corpus.npz") as npz:
        data = dict(npz)
    assert list(data["names"]) == ["room.ssl", "second.ssl"]
    tok = load_language([str(room.parent / "radiator.lark")]).tokenizer(profile)
    t = data["tokens"]
    after_part = t[1:][t[:-1] == tok.part]
    assert int(np.isin(after_part, [tok.command_token[c] for c in NEW]).sum()) == 6


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_decode_knows_the_new_commands(room, profile):
    from sslang.automaton import build_automaton

    lang = load_language([str(room.parent / "radiator.lark")])
    tokens = lang.tokenizer(profile).tokenize(lang.read_file(room)).tokens
    auto = build_automaton(lang, profile)
    assert auto.accepts(tokens)
    other = load_language().tokenizer(profile)
    assert not build_automaton(load_language(), profile).accepts(tokens[: other.max_length]) or profile == "ase"


@pytest.mark.parametrize("suffix", [".glb", ".obj", ".ply", ".stl"])
def test_compile_every_mesh_format(room, suffix):
    out = room.with_suffix(suffix)
    r = run("compile", "--ext", room.parent / "radiator.lark", room, "-o", out)
    assert r.exit_code == 0, r.output
    assert out.stat().st_size > 1000
    assert "9 nodes" in r.stderr


@pytest.mark.parametrize("suffix", [".step", ".ifc"])
def test_compile_cad_and_bim(room, suffix):
    pytest.importorskip("build123d" if suffix == ".step" else "ifcopenshell")
    out = room.with_suffix(suffix)
    r = run("compile", "--ext", room.parent / "radiator.lark", room, "-o", out)
    assert r.exit_code == 0, r.output
    assert out.stat().st_size > 1000


@pytest.mark.parametrize("view", ["plan", "3d"])
def test_render_plan_and_3d(room, view):
    out = room.with_name(f"{view}.png")
    r = run("render", "--ext", room.parent / "radiator.lark", room, "--view", view, "-o", out)
    assert r.exit_code == 0, r.output
    assert out.stat().st_size > 5000


def test_synth_by_path_with_workers_then_every_tool_finds_the_language(tmp_path):
    out = tmp_path / "data"
    r = run("synth", "--ext", LARK, "--out", out, "--scenes", "2", "--workers", "2", "--no-points", "-q")
    assert r.exit_code == 0, r.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["extensions"] == [str(LARK.resolve())]
    assert manifest["language"] == load_language([str(LARK)]).hash
    text = (out / "scene_000000" / "ase_scene_language.txt").read_text()
    assert text.startswith(f"# ext: {LARK.resolve()}\n")
    assert manifest["counts"]["make_radiator"] >= 2
    # No --ext: check and tokenize read the pragma; eval needs the geometry, so --ext allows it.
    assert run("check", out).exit_code == 0
    assert run("tokenize", out, "-o", tmp_path / "c.npz").exit_code == 0
    r = run("eval", "--ext", LARK, out, out, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["layout"]["classes"]["radiator"]["avg_f1"] == 1.0
    # One worker gives the same bytes.
    again = tmp_path / "again"
    assert run("synth", "--ext", LARK, "--out", again, "--scenes", "2", "--no-points", "-q").exit_code == 0
    for k in ("scene_000000", "scene_000001"):
        name = "ase_scene_language.txt"
        assert (out / k / name).read_bytes() == (again / k / name).read_bytes()


def test_synth_by_name_of_a_bundled_extension(tmp_path):
    r = run("synth", "--ext", "pillar", "--out", tmp_path / "d", "--scenes", "1", "--no-points", "-q")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "d" / "scene_000000" / "ase_scene_language.txt").read_text().startswith("# ext: pillar\n")


def test_eval_score_drops_when_the_new_entities_are_removed(room):
    lark = room.parent / "radiator.lark"
    full = run("eval", "--ext", lark, room, room, "--json")
    assert full.exit_code == 0, full.output
    pred = room.with_name("pred.ssl")
    lines = room.read_text().splitlines(keepends=True)
    pred.write_text("".join(ln for ln in lines if not ln.startswith(("make_radiator", "make_desk"))))
    less = run("eval", "--ext", lark, pred, room, "--json")
    a, b = json.loads(full.stdout), json.loads(less.stdout)
    assert a["layout"]["mean"]["avg_f1"] == 1.0
    assert b["layout"]["classes"]["radiator"]["avg_f1"] == 0.0
    assert b["layout"]["mean"]["avg_f1"] < 1.0
    assert b["objects"]["classes"]["desk"]["f1"] == [0.0, 0.0]
    assert b["objects"]["classes"]["chair"]["f1"] == [1.0, 1.0]


def test_stats_and_scan_of_a_synthesized_dataset(tmp_path, monkeypatch):
    data = tmp_path / "data"
    assert run("synth", "--ext", LARK, "--out", data, "--scenes", "1", "-q").exit_code == 0
    r = run("stats", data, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["data"]["scenes"] == 1
    # scan compiles the scene: the manifest names the extension, which is data, so its Python
    # runs only on the user's word.
    r = run("scan", data / "scene_000000", "--out", tmp_path / "scan")
    assert r.exit_code == 1 and "SSLANG_TRUST_PRAGMAS=1" in r.output and "Traceback" not in r.output
    monkeypatch.setenv("SSLANG_TRUST_PRAGMAS", "1")
    r = run("scan", data / "scene_000000", "--out", tmp_path / "scan")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "scan" / "semidense_points.csv.gz").is_file()


def test_predict(tmp_path):
    # A model of the extended language writes the new command, under the grammar, with the
    # extension's "# ext:" pragma; check and eval then read its output like any scene of the language.
    torch = pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    from sslang.neural.checkpoint import save_checkpoint
    from sslang.neural.data import toy_room
    from sslang.neural.model import build_model

    lang = load_language([str(LARK)])
    tok = lang.tokenizer("native")
    torch.manual_seed(0)
    model = build_model("tiny", tok)
    new = [c for c in lang.commands if c not in load_language().commands]
    with torch.no_grad():  # untrained: make it write the new commands and never stop early
        model.decoder.head[-1].bias[tok.stop] = -1e4
        for c in new:
            model.decoder.head[-1].bias[tok.command_token[c]] = 1e3
    ckpt = tmp_path / "radiator.safetensors"
    save_checkpoint(ckpt, model, lang, step=1)
    toy_room(tmp_path / "scan" / "room", 4.0, 3.0, seed=1)
    out = tmp_path / "pred"
    r = run("predict", tmp_path / "scan", "-o", out, "--model", ckpt, "--max-tokens", "400", "-q")
    assert r.exit_code == 0, r.output
    text = (out / "room.txt").read_text()
    assert text.startswith("# ext: ") and "radiator.lark" in text.splitlines()[0]
    assert any(line.startswith(tuple(new)) for line in text.splitlines()), text
    r = run("check", out / "room.txt")  # the pragma selects the language, no --ext
    assert r.exit_code == 0, r.output
    r = run("predict", tmp_path / "scan", "-o", tmp_path / "x.txt", "--model", ckpt, "--ext", "prim")
    assert r.exit_code != 0 and "prim" in r.output  # a language other than the checkpoint's
