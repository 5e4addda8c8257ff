"""Shared fixtures: the languages under test and the real files beside the project."""

from __future__ import annotations

from pathlib import Path

import pytest

from sslang import load_language

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
FIXTURES = SHARED / "fixtures"
ALL_EXTENSIONS = ("prim", "curved_wall", "wall_prim", "door_state", "pillar")


def real_files() -> list[Path]:
    """The real ASE ground truth and released-model outputs (empty when ../shared is absent)."""
    if not FIXTURES.is_dir():
        return []
    return sorted([*FIXTURES.glob("ase/*/ase_scene_language.txt"), *FIXTURES.glob("released_model_outputs/*.txt")])


needs_fixtures = pytest.mark.skipif(not FIXTURES.is_dir(), reason="../shared/fixtures is absent")


@pytest.fixture(scope="session")
def base():
    return load_language()


@pytest.fixture(scope="session")
def full():
    return load_language(ALL_EXTENSIONS)
