"""The language hash covers the extension modules' source: an edited sampler is a new language,
and ``synth`` refuses to resume a dataset made with the old one."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from sslang import load_language
from sslang.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXT_DIR = ROOT / "tests" / "extensions"


def run(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture()
def ext(tmp_path) -> Path:
    folder = tmp_path / "ext"
    folder.mkdir()
    for f in EXT_DIR.glob("radiator*"):
        shutil.copy(f, folder / f.name)
    return folder


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


def test_the_hash_changes_with_the_module_and_its_helpers_not_only_the_lark(ext):
    lark = str(ext / "radiator.lark")
    first = load_language([lark]).hash
    assert load_language([lark]).hash == first  # stable
    _edit(ext / "radiator.py", "width=0.8,", "width=0.9,")
    second = load_language([lark]).hash
    assert second != first
    _edit(ext / "radiator_shapes.py", "inset: float = 0.05", "inset: float = 0.06")
    assert load_language([lark]).hash not in (first, second)


def test_bundled_extension_hashes_cover_their_modules():
    from sslang.catalog import base_fragments, extension_fragment
    from sslang.declarations import Fragment
    from sslang.language import build_language

    frag = extension_fragment("pillar")
    same_text_no_module = Fragment(frag.name, frag.text, frag.extension, "")
    a = build_language([*base_fragments(), frag], ("pillar",))
    b = build_language([*base_fragments(), same_text_no_module], ("pillar",))
    assert a.hash != b.hash


def test_synth_refuses_to_resume_after_the_sampler_changed(ext, tmp_path):
    out = tmp_path / "data"
    lark = ext / "radiator.lark"
    assert run("synth", "--ext", lark, "--out", out, "--scenes", "1", "--no-points", "-q").exit_code == 0
    before = json.loads((out / "manifest.json").read_text())
    _edit(ext / "radiator.py", "width=0.8,", "width=0.9,")
    r = run("synth", "--ext", lark, "--out", out, "--scenes", "2", "--no-points", "-q")
    assert r.exit_code == 1
    assert "the language changed since this dataset was started" in r.stderr
    assert "module source" in r.stderr and "mix scenes of the old and new samplers" in r.stderr
    assert not (out / "scene_000001").exists()
    assert json.loads((out / "manifest.json").read_text()) == before
    # Restored, the run resumes.
    _edit(ext / "radiator.py", "width=0.9,", "width=0.8,")
    r = run("synth", "--ext", lark, "--out", out, "--scenes", "2", "--no-points", "-q")
    assert r.exit_code == 0, r.output
    assert (out / "scene_000001" / "scene.json").is_file()


def test_an_edited_module_or_helper_runs_its_new_code_in_the_same_process(ext):
    lark = str(ext / "radiator.lark")
    first = dict(load_language([lark]).extension_modules())["radiator"]
    assert first.leg_offsets(4, 1.0, 1.0)[0] == (-0.45, -0.45)
    _edit(ext / "radiator_shapes.py", "inset: float = 0.05", "inset: float = 0.25")  # same size, same second
    again = dict(load_language([lark]).extension_modules())["radiator"]
    assert again.leg_offsets(4, 1.0, 1.0)[0] == (-0.25, -0.25)
    assert not (ext / "__pycache__").exists()  # no cached bytecode beside a user's files
