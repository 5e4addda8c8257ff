"""The tiny model learns: it overfits 4 scenes, and constrained greedy decoding then writes them back."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from sslang import load_language  # noqa: E402
from sslang.neural.data import SceneDataset, collate, find_scene_folders, toy_room  # noqa: E402
from sslang.neural.inference import Predictor  # noqa: E402
from sslang.neural.model import PRESETS, build_model  # noqa: E402
from sslang.neural.train import recipe_from, train  # noqa: E402

ROOMS = [(3.0, 4.0, False), (5.0, 2.5, True), (6.0, 6.0, False), (2.0, 3.5, True)]


def test_presets_have_the_documented_sizes():
    tok = load_language().tokenizer("native")
    paper = build_model(PRESETS["paper"], tok).parameter_counts()
    small = build_model(PRESETS["small"], tok).parameter_counts()
    assert 18e6 < paper["encoder"] < 24e6  # the paper's ≈20M encoder
    assert 25e6 < paper["decoder"] < 45e6  # d=512, 8 layers (≈35M in the paper)
    assert 1e6 < small["total"] < 3.5e6  # the CPU model


def test_tiny_overfits_four_scenes(tmp_path):
    for i, (w, d, door) in enumerate(ROOMS):
        toy_room(tmp_path / "data" / f"room{i}", w, d, door=door, seed=i)
    recipe = recipe_from(
        "tiny",
        {
            "data": [str(tmp_path / "data")],
            "out": str(tmp_path / "run"),
            "steps": 200,
            "batch_size": 4,
            "lr": 5e-3,
            "warmup": 10,
            "augment": "none",
            "translate": 0.0,
            "val_fraction": 0.0,
            "log_every": 10,
            "ckpt_every": 1000,
            "cache_dir": str(tmp_path / "cache"),
        },
    )
    result = train(recipe, progress=False)
    assert result["step"] == 200
    assert result["loss"] < 0.1

    predictor = Predictor.from_checkpoint(tmp_path / "run" / "model.safetensors")
    lang = predictor.language
    ds = SceneDataset(find_scene_folders([tmp_path / "data"]), lang, cache_dir=tmp_path / "cache")
    batch = collate([ds[i] for i in range(len(ds))])
    out = predictor.model.generate(batch.voxels, lang, max_length=80)
    for got, want, n in zip(out.tokens, batch.tokens, batch.lengths, strict=True):
        assert got.tolist() == want[:n].tolist()
    # The same through the point-cloud API, in world coordinates.
    from sslang.ase import load_scene_folder

    folders = find_scene_folders([tmp_path / "data"])
    preds = predictor.predict([load_scene_folder(f).points.xyz for f in folders], max_tokens=80)
    for f, p in zip(folders, preds, strict=True):
        truth = lang.read_file(f / "ase_scene_language.txt").canonical()  # the order it was trained on
        assert len(p.scene) == len(truth) == len(p.entity_logprobs)
        for a, b in zip(p.scene.of("make_wall"), truth.of("make_wall"), strict=True):
            assert abs(a["b_x"] - b["b_x"]) <= 0.026 and abs(a["b_y"] - b["b_y"]) <= 0.026


def test_scene_folders_are_found_through_links(tmp_path):
    """A subset of a dataset made of links to its scenes is a dataset; a link back up is not walked
    twice (each real scene folder once); a folder with no scene is an error naming it."""
    from sslang.errors import SslangError

    data = tmp_path / "data"
    for k in range(3):
        toy_room(data / f"scene_{k}", 4.0, 3.0, seed=k)
    subset = tmp_path / "subset"
    subset.mkdir()
    for k in (0, 2):
        (subset / f"scene_{k}").symlink_to(data / f"scene_{k}", target_is_directory=True)
    assert find_scene_folders([subset]) == [subset / "scene_0", subset / "scene_2"]
    (subset / "up").symlink_to(tmp_path, target_is_directory=True)  # a cycle, and the third scene
    found = find_scene_folders([subset])
    assert len(found) == 3 and {p.resolve() for p in found} == {(data / f"scene_{k}").resolve() for k in range(3)}
    (tmp_path / "empty").mkdir()
    with pytest.raises(SslangError, match="empty: no scene folders"):
        find_scene_folders([tmp_path / "empty"])
