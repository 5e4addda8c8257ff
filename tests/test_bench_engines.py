"""A grammar engine the decoding benchmark cannot import fails the run, unless skipped by name."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_decoding", ROOT / "benchmarks" / "bench_decoding.py")
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def test_a_missing_engine_fails_unless_skipped_explicitly(monkeypatch):
    bench = _bench()
    monkeypatch.delenv(bench.SKIP_ENV, raising=False)
    notes: list[dict] = []
    with pytest.raises(RuntimeError, match="SSLANG_BENCH_SKIP=xgrammar"):
        bench._missing("xgrammar", ModuleNotFoundError("No module named 'pydantic'"), notes)
    assert notes == []
    monkeypatch.setenv(bench.SKIP_ENV, "llguidance, xgrammar")
    bench._missing("xgrammar", ModuleNotFoundError("No module named 'pydantic'"), notes)
    assert notes[0]["benchmark"] == "xgrammar" and "skipped" in notes[0]["metric"]
