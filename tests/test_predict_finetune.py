""" "Teach it a new command", at tiny size: fine-tune a base-language checkpoint on scenes with the
examples/stairs extension, then predict with it (the real fine-tune is a figure in the README)."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from sslang import load_language
from sslang.cli import main
from sslang.errors import SslangError

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from sslang.neural.checkpoint import load_checkpoint, read_metadata, save_checkpoint  # noqa: E402
from sslang.neural.data import toy_room  # noqa: E402
from sslang.neural.model import build_model  # noqa: E402
from sslang.neural.train import recipe_from, train  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STAIRS = ROOT / "examples" / "stairs" / "stairs.lark"
FLIGHT = (
    "make_stairs, id=6000, position_x=1.0, position_y=1.5, position_z=0.0, angle_z=0.0, width=1.0, run=2.5, "
    "rise=2.5, steps=14\n"
)


def test_finetune_a_new_command_then_predict_it(tmp_path):
    lang = load_language([str(STAIRS)])
    assert "make_stairs" in lang.commands
    data = tmp_path / "data"
    for k in range(3):
        folder = toy_room(data / f"scene_{k}", 4.0 + k, 3.0, door=True, seed=k, language=lang)
        with open(folder / "ase_scene_language.txt", "a") as fh:
            fh.write(FLIGHT)
    base = load_language()
    torch.manual_seed(0)
    init = save_checkpoint(tmp_path / "base.safetensors", build_model("tiny", base.tokenizer("native")), base, step=5)
    run_dir = tmp_path / "run"
    recipe = recipe_from(
        overrides={
            "data": [str(data)],
            "out": str(run_dir),
            "ext": [str(STAIRS)],
            "model": "tiny",
            "init": str(init),
            "steps": 2,
            "batch_size": 2,
            "warmup": 1,
            "val_every": 100,
            "val_scenes": 1,
            "val_fraction": 0.01,  # one scene held out (the lowest name hash)
            "ckpt_every": 100,
            "cache_dir": str(tmp_path / "cache"),
            # A refiner: the flight's point, sizes and yaw get heads of their own with no code.
            "model_overrides": {"refiner": 32, "refiner_neighbours": 8},
        }
    )
    train(recipe, progress=False)
    tuned = run_dir / "model.safetensors"
    meta = read_metadata(tuned)
    assert meta["language"]["hash"] == lang.hash  # the checkpoint now speaks the extended language
    assert "cmd:make_stairs" in meta["vocabulary"]["tokens"]
    refiner = load_checkpoint(tuned).model.refiner
    assert refiner.is_trained("make_stairs") and refiner.is_turned("make_stairs")
    assert not refiner.is_turned("make_bbox")  # no boxes in the data: its turn is never applied

    out = tmp_path / "pred.txt"
    r = CliRunner().invoke(
        main,
        ["predict", str(data / "scene_0"), "-o", str(out), "--model", str(tuned), "--max-tokens", "80", "-q"],
        catch_exceptions=False,
    )
    assert r.exit_code == 0, r.output
    text = out.read_text()
    assert text.startswith(f"# ext: {STAIRS.resolve()}\n")  # the pragma names the extension file
    r = CliRunner().invoke(main, ["check", str(out)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    # --ext naming the same extension is the model's language; without it, predict still knows it
    r = CliRunner().invoke(
        main,
        [
            "predict",
            str(data / "scene_1"),
            "-o",
            "-",
            "--model",
            str(tuned),
            "--ext",
            str(STAIRS),
            "-q",
            "--max-tokens",
            "40",
        ],
        catch_exceptions=False,
    )
    assert r.exit_code == 0, r.output

    # A second fine-tune from it must keep make_stairs: leaving out its extension is refused before
    # the run folder is made, naming the extension and its file.
    again = dict(recipe.as_dict(), init=str(tuned), out=str(tmp_path / "again"), ext=[])
    with pytest.raises(SslangError, match=r"trained with the extension\(s\) stairs \(.*stairs\.lark\): select"):
        train(recipe_from(overrides=again), progress=False)
    assert not (tmp_path / "again").exists()
