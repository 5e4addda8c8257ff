"""A scene file never runs code: a ``# ext:`` comment may load declarations, not import Python.

The extension in each test writes a marker file when its module is imported, so the tests see
whether the code ran, not only what was printed.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from sslang import load_language
from sslang.cli import main
from sslang.language import ExtensionCodeRefused, read_scene_file

ROOT = Path(__file__).resolve().parents[1]
STAIRS = (ROOT / "examples" / "stairs" / "stairs.lark").read_text()
SCENE = (
    "# ext: stairs.lark\n"
    "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=6.0, b_y=0.0, b_z=0.0, height=3.0, thickness=0.0\n"
    "make_stairs, id=6000, position_x=1.5, position_y=2.0, position_z=0.0, angle_z=0.0, width=1.0, run=4.0, "
    "rise=2.7, steps=15\n"
)


def run(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture()
def untrusted(tmp_path) -> Path:
    """A folder as a stranger would send it: a scene, a .lark, and a .py that leaves a trace."""
    (tmp_path / "stairs.lark").write_text(STAIRS)
    stairs_py = (ROOT / "examples" / "stairs" / "stairs.py").read_text()
    marker = tmp_path / "RAN"
    head = "from __future__ import annotations\n"
    trace = f"{head}import pathlib\npathlib.Path({str(marker)!r}).write_text('x')\n"
    (tmp_path / "stairs.py").write_text(stairs_py.replace(head, trace, 1))
    (tmp_path / "scene.ssl").write_text(SCENE)
    return tmp_path


def ran(folder: Path) -> bool:
    return (folder / "RAN").exists()


@pytest.mark.parametrize(
    "args",
    [
        ["compile", "{scene}", "-o", "{out}.glb"],
        ["render", "{scene}", "-o", "{out}.png", "--view", "3d"],
        ["render", "{scene}", "-o", "{out}.png"],
        ["eval", "{scene}", "{scene}"],
    ],
    ids=["compile", "render-3d", "render-plan", "eval"],
)
def test_a_pragma_never_imports_the_python_beside_the_lark(untrusted, args):
    argv = [a.format(scene=untrusted / "scene.ssl", out=untrusted / "out") for a in args]
    r = run(*argv)
    assert r.exit_code == 1, r.output
    assert not ran(untrusted)
    # It says what would have run and how to allow it.
    assert str((untrusted / "stairs.py").resolve()) in r.stderr
    assert f"--ext {(untrusted / 'stairs.lark').resolve()}" in r.stderr
    assert "Traceback" not in r.output
    assert not list(untrusted.glob("out.*"))


def test_check_fmt_and_tokenize_read_the_declarations_without_running_code(untrusted):
    scene = untrusted / "scene.ssl"
    assert run("check", scene).exit_code == 0
    assert run("fmt", scene).exit_code == 0
    r = run("tokenize", scene, "--json")
    assert r.exit_code == 0, r.output
    assert len(json.loads(r.stdout)["tokens"]) > 20
    assert not ran(untrusted)


def test_ext_path_is_the_users_word(untrusted):
    r = run("compile", "--ext", untrusted / "stairs.lark", untrusted / "scene.ssl", "-o", untrusted / "out.glb")
    assert r.exit_code == 0, r.output
    assert ran(untrusted)


def test_the_documented_opt_in_lets_pragmas_run_code(untrusted, monkeypatch):
    monkeypatch.setenv("SSLANG_TRUST_PRAGMAS", "1")
    r = run("compile", untrusted / "scene.ssl", "-o", untrusted / "out.glb")
    assert r.exit_code == 0, r.output
    assert ran(untrusted)


def test_the_library_refuses_too(untrusted, monkeypatch):
    monkeypatch.delenv("SSLANG_TRUST_PRAGMAS", raising=False)
    from sslang.mesh.compiler import compile_scene

    scene = read_scene_file(untrusted / "scene.ssl")
    assert scene.language.untrusted == {"stairs"}
    with pytest.raises(ExtensionCodeRefused, match="data never runs code"):
        compile_scene(scene)
    assert not ran(untrusted)
    # Named by the program itself, the path is trusted.
    assert load_language([str(untrusted / "stairs.lark")]).untrusted == frozenset()


def test_a_dataset_manifest_naming_a_path_does_not_run_it(untrusted, tmp_path):
    data = tmp_path / "data"
    r = run("synth", "--ext", untrusted / "stairs.lark", "--out", data, "--scenes", "1", "--no-points", "-q")
    assert r.exit_code == 0, r.output
    (untrusted / "RAN").unlink()
    r = run("render", data / "scene_000000", "-o", tmp_path / "p.png")
    assert r.exit_code == 1 and "SSLANG_TRUST_PRAGMAS" in r.stderr
    assert not ran(untrusted)
    r = run("render", "--ext", untrusted / "stairs.lark", data / "scene_000000", "-o", tmp_path / "p.png")
    assert r.exit_code == 0, r.output


def test_synth_runs_only_what_ext_names(untrusted, tmp_path):
    # synth takes no scene files: its extensions come from --ext only, and that is the user's word.
    r = run("synth", "--ext", untrusted / "stairs.lark", "--out", tmp_path / "d", "--scenes", "1", "--no-points", "-q")
    assert r.exit_code == 0, r.output
    assert ran(untrusted)
