"""Training runs: bit-identical resume, run-folder refusals, the stairs fine-tune, DDP under torchrun, the CLI."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from click.testing import CliRunner  # noqa: E402
from conftest import tiny_recipe  # noqa: E402

from sslang import load_language  # noqa: E402
from sslang.cli.main import main as cli  # noqa: E402
from sslang.errors import SslangError  # noqa: E402
from sslang.neural.checkpoint import load_checkpoint, read_metadata  # noqa: E402
from sslang.neural.data import toy_room  # noqa: E402
from sslang.neural.train import EntityWeights, RealSlots, recipe_from, train  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STAIRS = ROOT / "examples" / "stairs" / "stairs.lark"


@pytest.fixture(scope="module")
def rooms(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rooms")
    for i, (w, d) in enumerate([(3.0, 4.0), (5.0, 2.5), (6.0, 6.0), (2.0, 3.5)]):
        toy_room(root / "data" / f"room{i}", w, d, door=i % 2 == 0, seed=i)
    return root


def _recipe(rooms: Path, out: Path, **kw):
    return tiny_recipe(rooms, out, **kw)


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path).model.state_dict()


def test_a_killed_and_resumed_run_is_bit_identical(rooms, tmp_path):
    train(_recipe(rooms, tmp_path / "a"), progress=False)
    r = _recipe(rooms, tmp_path / "b")
    train(r, progress=False, stop_after=6)  # killed after step 6; the last checkpoint is step 4
    assert read_metadata(tmp_path / "b" / "state.safetensors")["step"] == 4
    train(r, resume=True, progress=False)
    a, b = _weights(tmp_path / "a" / "model.safetensors"), _weights(tmp_path / "b" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [
        int(line.split('"step": ')[1].split(",")[0].rstrip("}"))
        for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    ]
    assert steps == [2, 4, 6, 8, 10]  # the lines after the checkpoint were rewritten, not doubled


def test_a_stage_stopped_early_keeps_its_schedule(rooms, tmp_path):
    # stop_at ends a run at a step on the schedule of --steps; a resume without it then finishes
    # the very run that was never stopped.
    train(_recipe(rooms, tmp_path / "a"), progress=False)
    r = _recipe(rooms, tmp_path / "b", stop_at=7)
    train(r, progress=False)
    assert read_metadata(tmp_path / "b" / "model.safetensors")["step"] == 7
    train(_recipe(rooms, tmp_path / "b"), resume=True, progress=False)
    a, b = _weights(tmp_path / "a" / "model.safetensors"), _weights(tmp_path / "b" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(SslangError, match="stop_at must be between 0 and steps"):
        _recipe(rooms, tmp_path / "c", stop_at=11)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("steps = 10\nbogus = 3\n", ":2:1: error: unknown recipe key bogus (known: "),
        ('steps = 10\n  lr = "fast"\n', ":2:3: error: lr must be a number, got 'fast' (a string)"),
        ("steps = 10\nbatch_size = 2.5\n", ":2:1: error: batch_size must be an integer, got 2.5 (a number)"),
        ("steps = 0\n", ":1:1: error: steps must be >= 1"),
        ("distance_loss = nan\n", ":1:1: error: distance_loss must be a finite number >= 0 (got nan)"),
        ('data = ["a", 3]\n', ":1:1: error: data must be a list of strings, got ['a', 3] (a list)"),
        ('steps = 5\n[model]\npreset = "huge"\n', ":3:1: error: unknown model preset 'huge'"),
        ("[model]\nd_model = 100\nn_heads = 3\n", ":2:1: error: model config: d_model 100 must be a multiple"),
        (
            '[model]\nposition_moments = "yes"\n',
            ":2:1: error: model config: position_moments must be true or false (got 'yes')",
        ),
        ("[model]\nd_model = 64.0\n", ":2:1: error: model config: d_model must be int (got 64.0)"),
        ("[model]\nn_layers = true\n", ":2:1: error: model config: n_layers must be int (got True)"),
        ("[model]\nrefiner = 30\n", ":2:1: error: model config: refiner must be 0 (none) or a positive multiple of 4"),
        # Each [model] value is checked where it is written, not when torch meets it.
        (
            '[model]\npreset = "tiny"\n\ndropout = 1.5\n',
            ":4:1: error: model config: dropout must be in [0, 1) (got 1.5)",
        ),
        ("[model]\nd_model = -32\n", ":2:1: error: model config: d_model must be at least 1 (got -32)"),
        ("[model]\nstem_kernel = 4\n", ":2:1: error: model config: stem_kernel must be an odd size"),
        ("[model]\nenc_channels = []\n", ":2:1: error: model config: enc_channels must be a list of encoder widths"),
        ("[model]\nenc_channels = 8\n", ":2:1: error: model config: enc_channels must be a list of encoder widths"),
        ("[model]\nextent_m = 0\n", ":2:1: error: model config: extent_m must be a positive length in m (got 0)"),
        ("[model]\nd_modle = 32\n", ":2:1: error: model config: unknown model config keys: d_modle"),
        ("refine_weight = -1.0\n", ":1:1: error: refine_weight must be a finite number >= 0 (got -1.0)"),
        ("steps = [\n", ": error: not a valid recipe ("),
        ("steps = 10\nsteps = 11\n", ":2:11: error: not a valid recipe (Cannot overwrite a value)"),
        ('precision = "fp16"\n', ":1:1: error: precision must be fp32 or bf16 (got 'fp16')"),
    ],
)
def test_a_bad_recipe_file_is_a_located_error_not_a_traceback(tmp_path, text, message):
    from click.testing import CliRunner

    from sslang.cli import main

    f = tmp_path / "recipe.toml"
    f.write_text(text)
    with pytest.raises(SslangError) as e:
        recipe_from(f)
    assert str(e.value).startswith(str(f) + message)
    r = CliRunner().invoke(main, ["train", "--config", str(f), "--out", str(tmp_path / "r")])
    assert r.exit_code == 1
    assert message in r.output and "Traceback" not in r.output
    assert not (tmp_path / "r").exists()


def test_a_flag_overrides_the_file_and_is_not_located_in_it(tmp_path):
    f = tmp_path / "recipe.toml"
    f.write_text('steps = 10\nlr = "fast"\n')
    assert recipe_from(f, {"lr": 1e-3}).lr == 1e-3
    with pytest.raises(SslangError, match=r"^error: steps must be >= 1$"):
        recipe_from(f, {"lr": 1e-3, "steps": 0})


def test_the_distance_term_knows_each_fields_bins():
    tok = load_language().tokenizer("native")
    real = RealSlots(tok)
    a_x = next(f for f in tok.fields["make_wall"] if f.key == "a_x")
    ref = next(f for f in tok.fields["make_door"] if f.key == "wall0_id")
    assert real.select(torch.tensor([a_x.slot, ref.slot])).tolist() == [True, False]
    # All of p on bin 10 and the target on bin 4: E|v - v*| is 6 bins of a_x's resolution.
    logits = torch.full((1, tok.vocab_size), -1e4)
    logits[0, real.offset + 10] = 0.0
    target, slots = torch.tensor([real.offset + 4]), torch.tensor([a_x.slot])
    res = a_x.param.type.resolution
    assert real.expected_distance(logits, target, slots).item() == pytest.approx(6 * res)
    assert real.argmax_error(logits, target, slots).item() == pytest.approx(6 * res)
    # Half on bin 4, half on bin 8: E|v - v*| = 2 bins. Bins past the field's size never count.
    logits[0, real.offset + 10] = -1e4
    logits[0, real.offset + 4] = logits[0, real.offset + 8] = 0.0
    logits[0, real.offset + a_x.size :] = 50.0
    assert real.expected_distance(logits, target, slots).item() == pytest.approx(2 * res, rel=1e-4)


def test_the_distance_of_an_angle_goes_around_the_circle():
    """-π and π are one yaw: no distance. Unsure between quarter turns, a linear distance would
    pull an angle to their median; around the circle a turn is as far as the mid-way between two."""
    import math

    tok = load_language().tokenizer("native")
    real = RealSlots(tok)
    yaw = next(f for f in tok.fields["make_bbox"] if f.key == "angle_z")
    t = yaw.param.type

    def token(v: float) -> int:
        return real.offset + round((v - t.min) / t.resolution)

    def distance(p: dict[float, float], v: float) -> float:
        logits = torch.full((1, tok.vocab_size), -1e4)
        for a, w in p.items():
            logits[0, token(a)] = math.log(w)
        return real.expected_distance(logits, torch.tensor([token(v)]), torch.tensor([yaw.slot])).item()

    assert distance({math.pi: 1.0}, -math.pi) == pytest.approx(0.0, abs=1e-5)
    assert distance({2 * math.pi - 0.5: 1.0}, 0.0) == pytest.approx(0.5, abs=t.resolution)
    # A yaw whose true value is one of the four quarter turns, each as likely: the expected
    # distance of writing a turn is no more than writing a value between two.
    quarters = [0.0, math.pi / 2, math.pi, 3 * math.pi / 2]

    def expected(v: float) -> float:
        return sum(distance({v: 1.0}, q) for q in quarters) / 4

    assert expected(0.0) <= expected(2.15) + 1e-3 and expected(math.pi / 2) <= expected(2.15) + 1e-3
    a_x = next(f for f in tok.fields["make_wall"] if f.key == "a_x")
    assert real.period[a_x.slot] == 0 and real.period[yaw.slot] == pytest.approx(2 * math.pi)


def test_the_distance_term_trains_and_resumes_bit_for_bit(rooms, tmp_path):
    train(_recipe(rooms, tmp_path / "a", distance_loss=1.0), progress=False)
    r = _recipe(rooms, tmp_path / "b", distance_loss=1.0)
    train(r, progress=False, stop_after=6)
    train(r, resume=True, progress=False)
    a, b = _weights(tmp_path / "a" / "model.safetensors"), _weights(tmp_path / "b" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    plain = _weights(_plain_run(rooms, tmp_path))
    assert not all(torch.equal(a[k], plain[k]) for k in a)  # the term changes the gradients
    with pytest.raises(SslangError, match="the ase profile has none"):
        train(_recipe(rooms, tmp_path / "c", distance_loss=1.0, profile="ase"), progress=False)
    assert not (tmp_path / "c").exists()  # refused before its run folder was made


def test_bf16_training_differs_from_fp32_and_resumes_bit_for_bit(rooms, tmp_path):
    train(_recipe(rooms, tmp_path / "a", precision="bf16"), progress=False)
    r = _recipe(rooms, tmp_path / "b", precision="bf16")
    train(r, progress=False, stop_after=6)
    train(r, resume=True, progress=False)
    a, b = _weights(tmp_path / "a" / "model.safetensors"), _weights(tmp_path / "b" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert all(v.dtype == torch.float32 for v in a.values())  # the weights stay float32
    plain = _weights(_plain_run(rooms, tmp_path))
    assert not all(torch.equal(a[k], plain[k]) for k in a)  # the products did run in bfloat16
    assert read_metadata(tmp_path / "a" / "model.safetensors")["train_args"]["precision"] == "bf16"


def test_validation_breaks_the_value_error_down_by_command(rooms, tmp_path):
    import json

    train(_recipe(rooms, tmp_path / "v", val=[str(rooms / "data")], val_every=5, val_scenes=1), progress=False)
    rows = [json.loads(line) for line in (tmp_path / "v" / "metrics.jsonl").read_text().splitlines()]
    v = [r for r in rows if "val_loss" in r][-1]
    by = v["val_value_error_by_command"]
    assert set(by) == {"make_wall", "make_door"}  # the toy rooms have walls and (half of them) a door
    # The commands partition the values: their weighted means are the overall mean.
    total = sum(c["values"] for c in by.values())
    mean = sum(c["mean"] * c["values"] for c in by.values()) / total
    assert mean == pytest.approx(v["val_value_error"]["mean"], rel=1e-5)
    assert all(0.0 <= c["within_10cm"] <= 1.0 and c["values"] > 0 for c in by.values())
    # Per field too: the fields of a command count its values, and each names its constant's error.
    fields = v["val_value_error_by_field"]
    assert {k.split(".")[0] for k in fields} == set(by)
    for cmd, c in by.items():
        assert sum(f["values"] for k, f in fields.items() if k.startswith(cmd + ".")) == c["values"]
    assert {"make_wall.a_x", "make_door.width"} <= set(fields)
    assert all(f["constant"] >= 0 and 0 <= f["within_10cm"] <= 1 for f in fields.values())
    info = CliRunner().invoke(cli, ["model", "info", str(tmp_path / "v" / "model.safetensors")])
    assert info.exit_code == 0, info.output
    door = next(x for x in info.output.splitlines() if x.strip().startswith("make_door"))
    assert f"mean error {by['make_door']['mean']:.3f}" in door
    width = fields["make_door.width"]
    assert f"width        {width['within_10cm']:6.1%} within 10 cm" in info.output
    assert f"(writing the median: {width['constant']:.3f})" in info.output


def _plain_run(rooms: Path, tmp_path: Path) -> Path:
    train(_recipe(rooms, tmp_path / "plain"), progress=False)
    return tmp_path / "plain" / "model.safetensors"


def test_the_run_folder_is_never_overwritten_silently(rooms, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    runner = CliRunner()
    args = ["train", "--config", "tiny", "--data", str(rooms / "data"), "--out", str(out), "--steps", "2", "-q"]
    args += ["--cache-dir", str(rooms / "cache"), "--val-fraction", "0"]
    res = runner.invoke(cli, args)
    assert res.exit_code == 1 and "not empty; use --resume" in res.output
    res = runner.invoke(cli, [*args, "--resume"])
    assert res.exit_code == 1 and "nothing to resume" in res.output
    res = runner.invoke(cli, [*args, "--force"])
    assert res.exit_code == 0, res.output
    assert (out / "notes.txt").read_text() == "mine"  # --force replaces run files only
    info = runner.invoke(cli, ["model", "info", str(out / "model.safetensors")])
    assert info.exit_code == 0
    assert "step         2" in info.output and "make_wall, make_door, make_window, make_bbox" in info.output
    bad = runner.invoke(cli, ["model", "info", str(out / "notes.txt")])
    assert bad.exit_code == 1 and "not a readable safetensors file" in bad.output


def test_a_refused_run_deletes_nothing(rooms, tmp_path):
    # --force clears the last run's files only once the new run is known to start: a run refused for
    # its data leaves the old one as it was; an --ext that names nothing is a usage error.
    runner = CliRunner()
    args = ["train", "--config", "tiny", "--data", str(rooms / "data"), "--cache-dir", str(rooms / "cache"), "-q"]
    run_dir = tmp_path / "run"
    assert runner.invoke(cli, [*args, "--steps", "1", "--out", str(run_dir)]).exit_code == 0
    before = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    res = runner.invoke(cli, [*args, "--steps", "1", "--out", str(run_dir), "--force", "--val-fraction", "0.9"])
    assert res.exit_code == 1 and "no usable training scenes: 4 scene folder(s) found, 4 held out" in res.output
    assert {p.name: p.read_bytes() for p in run_dir.iterdir()} == before
    res = runner.invoke(cli, [*args, "--out", str(tmp_path / "new"), "--ext", "nosuch"])
    assert res.exit_code == 2 and "unknown extension 'nosuch'" in res.output
    for bad, message in (("--steps=-1", "steps must be >= 1"), ("--lr=nan", "lr must be a finite number")):
        res = runner.invoke(cli, [*args, "--out", str(tmp_path / "new"), bad])
        assert res.exit_code == 2 and message in res.output  # a flag's bad value is a usage error
    assert not (tmp_path / "new").exists()


def test_resume_continues_the_recorded_run(rooms, tmp_path):
    # sslang train --data D --out RUN --resume, with none of the first command's flags: the preset and
    # the schedule are the run's, and it ends where the run never stopped would.
    runner = CliRunner()
    common = ["--data", str(rooms / "data"), "--cache-dir", str(rooms / "cache"), "-q"]
    first = ["--config", "tiny", "--steps", "6", "--warmup", "2", "--val-fraction", "0", "--ckpt-every", "2"]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert runner.invoke(cli, ["train", *common, *first, "--out", str(whole)]).exit_code == 0
    res = runner.invoke(cli, ["train", *common, *first, "--stop-at", "4", "--out", str(cut)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(cli, ["train", "--data", str(rooms / "data"), "--out", str(cut), "--resume", "-q"])
    assert res.exit_code == 0, res.output
    assert read_metadata(cut / "model.safetensors")["step"] == 6
    a, b = _weights(whole / "model.safetensors"), _weights(cut / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    # Another model is refused by what differs; a schedule the run is already past is refused.
    res = runner.invoke(cli, ["train", "--config", "small", "--out", str(cut), "--resume", *common])
    assert res.exit_code == 1 and "its run trained another model (" in res.output and "d_model" in res.output
    assert "Traceback" not in res.output
    res = runner.invoke(cli, ["train", "--steps", "3", "--out", str(cut), "--resume", *common])
    assert res.exit_code == 1 and "the run is at step 6, past the 3 asked for" in res.output


def test_fine_tune_on_a_new_command(rooms, tmp_path):
    """The stairs example: a base model, then `--init base --ext stairs.lark --data data-with-stairs`."""
    train(_recipe(rooms, tmp_path / "base", steps=4, augment="none"), progress=False)
    data = tmp_path / "stairs"
    for i, src in enumerate(sorted((rooms / "data").iterdir())):
        shutil.copytree(src, data / src.name)
        f = data / src.name / "ase_scene_language.txt"
        f.write_text(
            f.read_text()
            + f"make_stairs, id=6000, position_x=0.5, position_y=0.5, position_z=0.0, angle_z={0.5 * i!r}, "
            "width=1.0, run=2.4, rise=1.2, steps=8\n"
        )
    res = CliRunner().invoke(
        cli,
        [
            "train",
            "--init",
            str(tmp_path / "base" / "model.safetensors"),
            "--ext",
            str(STAIRS),
            "--data",
            str(data),
            "--out",
            str(tmp_path / "ft"),
            "--steps",
            "4",
            "--batch-size",
            "2",
            "--val-fraction",
            "0.3",
            "--val-scenes",
            "1",
            "--val-every",
            "4",
            "--cache-dir",
            str(rooms / "cache"),
            "--new-weight",
            "5",
            "-q",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "new command(s), not in --init: make_stairs" in res.output
    ck = load_checkpoint(tmp_path / "ft" / "model.safetensors")
    assert "make_stairs" in ck.language.commands
    assert ck.info["init"]["remapped"] is True and ck.info["step"] == 4
    assert ck.info["init"]["new_commands"] == ["make_stairs"] and ck.info["train_args"]["new_weight"] == 5
    info = CliRunner().invoke(cli, ["model", "info", str(tmp_path / "ft" / "model.safetensors")])
    assert "new commands make_stairs (not in --init; their tokens weighed 5 in the loss)" in info.output
    assert ck.info["validation"]["step"] == 4
    assert (tmp_path / "ft" / "curves.png").is_file()
    # The fine-tuned weights load into the stairs language as it is installed (same hash).
    assert load_checkpoint(tmp_path / "ft" / "model.safetensors", load_language([str(STAIRS)])).remapped is False


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_entity_weights_mark_the_new_commands_entities_and_nothing_else(profile):
    """The PART, command and value tokens of each make_stairs, in either profile (in ase a command
    token is also a number: a value equal to it elsewhere is not marked)."""
    from sslang.tokenizer import PART, STOP

    lang = load_language([str(STAIRS)])
    tok = lang.tokenizer(profile)
    scene = lang.read(
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_stairs, id=6000, position_x=1.0, position_y=1.0, position_z=0.0, angle_z=0.0, width=1.0, "
        "run=3.0, rise=2.5, steps=14\n"
        "make_wall, id=1, a_x=4.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=3.0, b_z=0.0, height=2.5, thickness=0.0\n"
    )
    seq = tok.tokenize(scene.canonical(), origin=(0.0, 0.0, 0.0))
    tokens = torch.from_numpy(seq.tokens.astype("int64"))[None]
    w = EntityWeights(tok, ["make_stairs"], 7.0)(tokens)[0].tolist()
    parts = [i for i, t in enumerate(seq.tokens) if t == PART] + [list(seq.tokens).index(STOP)]
    stairs = [(a, b) for a, b in itertools.pairwise(parts) if seq.tokens[a + 1] == tok.command_token["make_stairs"]]
    assert len(stairs) == 1
    a, b = stairs[0]
    assert w[a:b] == [7.0] * (b - a)
    assert w[:a] + w[b:] == [1.0] * (len(w) - (b - a))
    with pytest.raises(SslangError, match="no such command"):
        EntityWeights(tok, ["make_lift"], 2.0)


def test_a_fine_tune_can_switch_on_value_features_and_nothing_else(rooms, tmp_path):
    from sslang.neural.model import VoxelBatch
    from sslang.neural.train import _grown

    train(_recipe(rooms, tmp_path / "base", steps=4), progress=False)
    base = load_checkpoint(tmp_path / "base" / "model.safetensors")
    tok = base.language.tokenizer("native")
    grown = _grown(base.model, recipe_from("tiny", {"model_overrides": {"value_features": True}}), tok).eval()
    vox = VoxelBatch(torch.tensor([[0, 0, 0, 0], [0, 5, 2, 1]]), torch.rand(2, 3), 1)
    toks, slots = torch.randint(0, tok.vocab_size, (1, 30)), torch.randint(0, tok.n_slots, (1, 30))
    with torch.no_grad():  # the new branch starts at zero: the same model at step 0
        assert torch.equal(grown(vox, toks, slots), base.model(vox, toks, slots))
    with pytest.raises(SslangError, match=r"its model has d_model = 32; a fine-tune cannot make it 64.*drop d_model"):
        _grown(base.model, recipe_from("tiny", {"model_overrides": {"d_model": 64}}), tok)
    # From a recipe file, the refusal comes as the recipe is read, located at its [model] table.
    f = tmp_path / "r.toml"
    f.write_text(f'init = "{tmp_path / "base" / "model.safetensors"}"\n\n[model]\npreset = "tiny"\nd_model = 64\n')
    with pytest.raises(SslangError, match=r"r\.toml:3:1: error: --init .*d_model = 32; a fine-tune cannot make it 64"):
        recipe_from(f)

    out = tmp_path / "ft"
    init = str(tmp_path / "base" / "model.safetensors")
    train(_recipe(rooms, out, steps=3, init=init, model_overrides={"value_features": True}), progress=False)
    ft = load_checkpoint(out / "model.safetensors")
    assert ft.model.config.value_features and read_metadata(out / "model.safetensors")["config"]["value_features"]
    assert ft.model.decoder.value_projection.weight.abs().sum() > 0  # it trained
    # Loaded into a language with a new command, the table is rebuilt from that language.
    stairs = load_checkpoint(out / "model.safetensors", load_language([str(STAIRS)]))
    assert stairs.model.decoder.value_block.shape == (stairs.language.tokenizer("native").n_slots,)


def test_a_fine_tune_can_switch_on_position_moments(rooms, tmp_path):
    train(_recipe(rooms, tmp_path / "base", steps=4), progress=False)
    base = str(tmp_path / "base" / "model.safetensors")
    out = tmp_path / "ft"
    train(_recipe(rooms, out, steps=3, init=base, model_overrides={"position_moments": True}), progress=False)
    ft = load_checkpoint(out / "model.safetensors")
    assert ft.model.config.position_moments and ft.model.encoder.positions
    assert all(layer.cross_attn.readout.weight.abs().sum() > 0 for layer in ft.model.decoder.layers)  # it trained
    # It validates and decodes: the moments ride in the memory, through the cache and compaction.
    import json

    val = tmp_path / "val"
    overrides = {"position_moments": True}
    train(
        _recipe(
            rooms,
            val,
            steps=2,
            init=base,
            model_overrides=overrides,
            val=[str(rooms / "data")],
            val_every=2,
            val_scenes=2,
        ),
        progress=False,
    )
    row = [json.loads(line) for line in (val / "metrics.jsonl").read_text().splitlines() if "val_loss" in line][-1]
    assert row["decoded"] == 2 and "make_wall.a_x" in row["val_value_error_by_field"]


def test_a_fine_tune_can_add_decoder_layers_that_start_as_the_identity(rooms, tmp_path):
    from sslang.neural.model import VoxelBatch
    from sslang.neural.train import _grown

    train(_recipe(rooms, tmp_path / "base", steps=4), progress=False)
    base = load_checkpoint(tmp_path / "base" / "model.safetensors")
    tok = base.language.tokenizer("native")
    grown = _grown(base.model, recipe_from("tiny", {"model_overrides": {"n_layers": 4}}), tok).eval()
    assert len(grown.decoder.layers) == 4 and grown.config.n_layers == 4
    # The trained layers are copied, and the new ones come after them, adding nothing yet.
    assert torch.equal(grown.decoder.layers[1].mlp[0].weight, base.model.decoder.layers[1].mlp[0].weight)
    assert grown.decoder.layers[3].cross_attn.out.weight.abs().sum() == 0
    assert grown.decoder.layers[3].cross_attn.kv.weight.abs().sum() > 0  # the rest starts random
    vox = VoxelBatch(torch.tensor([[0, 0, 0, 0], [0, 5, 2, 1]]), torch.rand(2, 3), 1)
    toks, slots = torch.randint(0, tok.vocab_size, (1, 30)), torch.randint(0, tok.n_slots, (1, 30))
    with torch.no_grad():
        assert torch.equal(grown(vox, toks, slots), base.model(vox, toks, slots))
    with pytest.raises(SslangError, match=r"its model has n_layers = 2; a fine-tune cannot make it 1 .*n_layers"):
        _grown(base.model, recipe_from("tiny", {"model_overrides": {"n_layers": 1}}), tok)  # layers are not dropped
    out = tmp_path / "ft"
    init = str(tmp_path / "base" / "model.safetensors")
    train(_recipe(rooms, out, steps=3, init=init, model_overrides={"n_layers": 3}), progress=False)
    ft = load_checkpoint(out / "model.safetensors")
    assert ft.model.config.n_layers == 3 and read_metadata(out / "model.safetensors")["config"]["n_layers"] == 3
    assert ft.model.decoder.layers[2].cross_attn.out.weight.abs().sum() > 0  # the new layer trained


@pytest.mark.parametrize("refiner", [False, True], ids=["model", "with-refiner-and-finder"])
def test_ddp_two_processes_match_one(rooms, tmp_path, refiner):
    config = "tiny"
    if refiner:  # its heads for commands a batch lacks get no gradient, which DDP must not mind
        config = str(tmp_path / "refiner.toml")
        Path(config).write_text('[model]\npreset = "tiny"\nrefiner = 32\nrefiner_neighbours = 8\nfinder = true\n')
    common = ["--config", config, "--data", str(rooms / "data"), "--steps", "3", "--batch-size", "4"]
    common += ["--augment", "none", "--translate", "0", "--val-fraction", "0", "--ckpt-every", "3"]
    # Adam turns float-noise differences of near-zero gradients into steps of up to lr: keep lr moderate.
    common += ["--lr", "1e-3", "--warmup", "3"]
    common += ["--cache-dir", str(rooms / "cache"), "--log-every", "1", "-q"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ddp = subprocess.run(
        [
            *(sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"),
            *("-m", "sslang.neural.train", *common, "--out", str(tmp_path / "ddp")),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    one = _recipe(
        rooms,
        tmp_path / "one",
        steps=3,
        batch_size=4,
        augment="none",
        translate=0.0,
        ckpt_every=3,
        lr=1e-3,
        log_every=1,
    )
    if refiner:
        one = dataclasses.replace(one, model_overrides={"refiner": 32, "refiner_neighbours": 8, "finder": True})
    single = train(one, progress=False)
    assert single["step"] == 3
    a, b = _weights(tmp_path / "ddp" / "model.safetensors"), _weights(tmp_path / "one" / "model.safetensors")
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    # The refiner's gathers and smooth-L1 add near-zero gradients to the encoder's, which Adam turns
    # into float-noise steps of up to lr (7.5e-6 measured); the objective itself is the same.
    assert worst < (2e-5 if refiner else 1e-6)
    # Step 1's objective, before any update, is the same to float rounding.
    first = [json.loads((tmp_path / r / "metrics.jsonl").read_text().splitlines()[0]) for r in ("ddp", "one")]
    assert first[0]["step"] == first[1]["step"] == 1
    assert abs(first[0]["loss"] - first[1]["loss"]) < 1e-6 * abs(first[1]["loss"])
