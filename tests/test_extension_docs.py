"""The extension API reference (docs/extending.md) is generated from the docstrings and is current."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _generator():
    spec = importlib.util.spec_from_file_location("generate_extending", ROOT / "docs" / "generate_extending.py")
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def test_docs_extending_is_generated_from_the_current_docstrings():
    text = _generator().build()
    assert (ROOT / "docs" / "extending.md").read_text(encoding="utf-8") == text, (
        "docs/extending.md is stale: run python docs/generate_extending.py"
    )


def test_the_reference_covers_the_whole_extension_api():
    text = (ROOT / "docs" / "extending.md").read_text(encoding="utf-8")
    for name in (
        "Context.entity",
        "Context.wall_frame",
        "Context.warn",
        "ctx.options",
        "box(",
        "cylinder(",
        "prism(",
        "yaw_matrix(",
        "COLOR",
        "Sampler",
        "Draft.add",
        "Draft.id_of",
        "`Wall`",
        "`Opening`",
        "`Room`",
        "not a position along its wall",
        "METRIC",
        "`Metric`",
        "same stem",
        "7000",
        "import radiator_shapes",
        "--ext path/to/x.lark",
    ):
        assert name in text, name
