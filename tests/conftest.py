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


@pytest.fixture(scope="module")
def door_rooms(tmp_path_factory) -> Path:
    """Four toy rooms with a door each, under ``data/`` (their cache goes in ``cache/``)."""
    from sslang.neural.data import toy_room

    root = tmp_path_factory.mktemp("rooms")
    for i, (w, d) in enumerate([(3.0, 4.0), (5.0, 2.5), (6.0, 6.0), (2.0, 3.5)]):
        toy_room(root / "data" / f"room{i}", w, d, door=True, seed=i)
    return root


def tiny_recipe(rooms: Path, out: Path, **kw):
    """A ``tiny`` training recipe on the toy rooms under ``rooms/data`` (cached in ``rooms/cache``):
    10 steps of 2 scenes, any yaw, no validation; ``kw`` overrides any key."""
    from sslang.neural.train import recipe_from

    base = {
        "data": [str(rooms / "data")],
        "out": str(out),
        "steps": 10,
        "batch_size": 2,
        "lr": 5e-3,
        "warmup": 3,
        "augment": "any",
        "translate": 0.3,
        "val_fraction": 0.0,
        "log_every": 2,
        "ckpt_every": 4,
        "cache_dir": str(rooms / "cache"),
    }
    base.update(kw)
    return recipe_from("tiny", base)


def fine_tune_switching_on(rooms: Path, tmp_path: Path, switch: dict, **kw):
    """A ``tiny`` base with a refiner (6 steps on the toy rooms), then a fine-tune of the refiner
    alone from it with ``switch`` added to its ``[model]`` (validated on the rooms at its end; ``kw``
    overrides any key): (the base's checkpoint, the fine-tune's, the fine-tune's result)."""
    from sslang.neural.checkpoint import load_checkpoint
    from sslang.neural.train import train

    steps = {"steps": 6, "warmup": 2, "ckpt_every": 3, "translate": 0.5}
    refiner = {"refiner": 32, "refiner_neighbours": 8}
    train(tiny_recipe(rooms, tmp_path / "base", model_overrides=refiner, **steps), progress=False)
    validated = {"val": [str(rooms / "data")], "val_every": 6, "val_scenes": 2}
    recipe = {
        "init": str(tmp_path / "base" / "model.safetensors"),
        "model_overrides": {**refiner, **switch},
        "refiner_only": True,
        **steps,
        **validated,
        **kw,
    }
    result = train(tiny_recipe(rooms, tmp_path / "tuned", **recipe), progress=False)
    base = load_checkpoint(tmp_path / "base" / "model.safetensors")
    return base, load_checkpoint(tmp_path / "tuned" / "model.safetensors"), result
