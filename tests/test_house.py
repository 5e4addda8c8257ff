"""The house: the README's examples run from the repository root, and the import contracts
cover every module of the language core."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# A regular install puts sslang in site-packages; started in the repository root, Python finds the
# checkout's sslang/ first. Dropping the editable finder and any path to the checkout but ''
# reproduces that: only the checkout's own folders can answer `import sslang.grammar`.
_CHECKOUT_ONLY = """
import sys
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
sys.path[:] = [""] + [p for p in sys.path if p and not p.startswith({root!r})]
import sslang
assert sslang.__file__.startswith({root!r}), sslang.__file__
"""


def _readme_example() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    return next(b for b in blocks if "load_language" in b and "examples/apartment.ssl" in b)


def _run(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_readme_example_runs_from_the_repository_root():
    r = _run(_CHECKOUT_ONLY.format(root=str(ROOT)) + _readme_example(), ROOT)
    assert r.returncode == 0, r.stderr
    assert "make_door, id=1000" in r.stdout


def test_readme_example_runs_from_anywhere_else(tmp_path):
    (tmp_path / "examples").symlink_to(ROOT / "examples")  # the example reads a relative path
    r = _run(_readme_example(), tmp_path)
    assert r.returncode == 0, r.stderr
    assert "make_door, id=1000" in r.stdout


@pytest.mark.parametrize("name", ["grammar", "extensions", "neural"])
def test_installed_subpackages_resolve_to_the_top_level_folders(name):
    # sslang/<name> in the checkout is a symlink to <name>/, the folder setuptools installs.
    link = ROOT / "sslang" / name
    assert link.is_symlink() and link.resolve() == (ROOT / name).resolve()


def _contracts() -> list[dict]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["importlinter"]["contracts"]


def test_every_core_module_is_in_the_core_contract():
    # A new module at the top of sslang/ is core, and must be held to "the core imports no wing".
    core = next(c for c in _contracts() if c["name"].startswith("The language core"))
    modules = {f"sslang.{p.stem}" for p in (ROOT / "sslang").glob("*.py") if not p.stem.startswith("__")}
    assert modules == set(core["source_modules"])


def test_every_wing_is_layered():
    layers = next(c for c in _contracts() if c["type"] == "layers")["layers"]
    named = {m.strip() for layer in layers for m in layer.split("|")}
    wings = {f"sslang.{p.name}" for p in (ROOT / "sslang").iterdir() if (p / "__init__.py").is_file()}
    assert wings - {"sslang.grammar", "sslang.extensions"} == named
