"""The fuzz harness (:mod:`fuzz_cases`): mutated real files through every subcommand, in process.

The default suite runs ``SSLANG_FUZZ_CASES`` cases (300) in blocks; ``-m slow`` runs
``SSLANG_FUZZ_SLOW_CASES`` (100000) from case 1,000,000 on, so that the two never repeat each
other. A failure names its case number: ``run_case(case(N))`` reproduces it anywhere.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fuzz_cases import Case, case, run_case, seeds

DEFAULT_CASES = int(os.environ.get("SSLANG_FUZZ_CASES", "300"))
SLOW_CASES = int(os.environ.get("SSLANG_FUZZ_SLOW_CASES", "100000"))
BLOCK = 50


def _run_block(first: int, count: int, tmp_path: Path) -> None:
    pool = seeds()
    failures = []
    for k in range(first, first + count):
        c = case(k, pool)
        problems = run_case(c, tmp_path)
        if problems:
            (tmp_path / f"case_{k}.ssl").write_bytes(c.data)
            failures.append(f"case {k} (from {c.seed_name}, --ext {c.exts}):\n" + "\n".join(problems))
    assert not failures, f"{len(failures)} of {count} cases broke a promise:\n\n" + "\n\n".join(failures[:5])


@pytest.mark.parametrize("first", range(0, DEFAULT_CASES, BLOCK))
def test_fuzz(first: int, tmp_path: Path) -> None:
    _run_block(first, min(BLOCK, DEFAULT_CASES - first), tmp_path)


@pytest.mark.slow
def test_fuzz_long(tmp_path: Path) -> None:
    start = time.perf_counter()
    pool = seeds()
    failures: list[str] = []
    for k in range(1_000_000, 1_000_000 + SLOW_CASES):
        c = case(k, pool)
        problems = run_case(c, tmp_path)
        if problems:
            (tmp_path / f"case_{k}.ssl").write_bytes(c.data)
            failures.append(f"case {k}: " + "\n".join(problems))
        if (k + 1) % 1000 == 0:
            done, seconds = k + 1 - 1_000_000, time.perf_counter() - start
            print(f"fuzz: {done} cases, {seconds:.0f} s, {len(failures)} failing", flush=True)
    seconds = time.perf_counter() - start
    print(f"\nfuzz: {SLOW_CASES} cases in {seconds:.0f} s, {len(failures)} failing")
    assert not failures, "\n\n".join(failures[:5])


def test_cases_are_reproducible() -> None:
    pool = seeds()
    assert case(12345, pool).data == case(12345, pool).data
    assert len({case(k, pool).data for k in range(40)}) > 30  # the mutations differ


# -- the harness finds what it promises to find -----------------------------------------------


def test_harness_reports_a_traceback(monkeypatch, tmp_path: Path) -> None:
    from sslang.mesh import compiler

    def boom(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(compiler, "compile_scene", boom)
    problems = run_case(Case(0, "room", ROOM.read_bytes(), (), heavy=False), tmp_path)
    assert any("traceback" in p and "boom" in p for p in problems)


def test_harness_reports_an_open_mesh(monkeypatch, tmp_path: Path) -> None:
    from sslang.mesh import export

    real = export.to_trimesh_scene

    def open_meshes(model):
        scene = real(model)
        for g in scene.geometry.values():
            g.faces = g.faces[:-1]  # one triangle missing: not closed
        return scene

    monkeypatch.setattr(export, "to_trimesh_scene", open_meshes)
    problems = run_case(Case(0, "room", ROOM.read_bytes(), (), heavy=False), tmp_path)
    assert any("not watertight once read back" in p for p in problems)


ROOM = Path(__file__).resolve().parents[2] / "examples" / "room.ssl"


def test_harness_reports_an_unlocated_error(monkeypatch, tmp_path: Path) -> None:
    import click

    from sslang.cli import language as cli_language

    def unlocated(*args, **kwargs):
        click.echo("scene.ssl: error: something", err=True)
        raise SystemExit(1)

    monkeypatch.setattr(cli_language, "check_path", unlocated)
    problems = run_case(Case(0, "room", ROOM.read_bytes(), (), heavy=False), tmp_path)
    assert any("an error without FILE:LINE:COL" in p for p in problems)


def test_harness_reports_a_silent_drop(monkeypatch, tmp_path: Path) -> None:
    from sslang.mesh import compiler

    real = compiler.compile_scene

    def drop_one(scene, options=None):
        model = real(scene, options)
        model.nodes.pop(next(iter(model.nodes)))
        return model

    monkeypatch.setattr(compiler, "compile_scene", drop_one)
    problems = run_case(Case(0, "room", ROOM.read_bytes(), (), heavy=False), tmp_path)
    assert any("compile dropped wall_0 (line 2) without a warning" in p for p in problems)
