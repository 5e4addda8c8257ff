"""The refiner (neural/refine.py): what it refines follows from the declarations, its targets undo
its training draws, it is equivariant to the frame, it trains alone or with the model, it rides in
checkpoints (by command name) and predict uses it."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import tiny_recipe  # noqa: E402

from sslang import load_language  # noqa: E402
from sslang.errors import SslangError  # noqa: E402
from sslang.neural import refine as R  # noqa: E402
from sslang.neural.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from sslang.neural.data import toy_room  # noqa: E402
from sslang.neural.inference import Predictor  # noqa: E402
from sslang.neural.model import PRESETS, build_model  # noqa: E402
from sslang.neural.train import _grown, recipe_from, train  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STAIRS = ROOT / "examples" / "stairs" / "stairs.lark"
SCENE = (
    "make_wall, id=0, a_x=1.0, a_y=1.0, a_z=0.0, b_x=1.0, b_y=5.0, b_z=0.0, height=2.5, thickness=0.0\n"
    "make_wall, id=1, a_x=1.0, a_y=1.0, a_z=0.0, b_x=5.0, b_y=1.0, b_z=0.0, height=2.5, thickness=0.0\n"
    "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, position_y=3.0, position_z=1.0, "
    "width=0.9, height=2.0\n"
    "make_window, id=2000, wall0_id=1, wall1_id=-1, position_x=3.0, position_y=1.0, position_z=1.5, "
    "width=1.2, height=0.8\n"
    "make_bbox, id=3000, class=table, position_x=3.0, position_y=3.0, position_z=0.4, angle_z=0.5, scale_x=1.2, "
    "scale_y=0.8, scale_z=0.8\n"
)


def test_what_is_refined_follows_from_the_declarations(tmp_path):
    table = {r.command: r for r in R.refinables(load_language())}
    assert set(table) == {"make_wall", "make_door", "make_window", "make_bbox"}
    wall = table["make_wall"]  # two points: a segment, refined at its endpoints in the world's frame
    assert wall.segment and wall.points == (("a_x", "a_y", "a_z"), ("b_x", "b_y", "b_z")) and wall.sizes == ()
    assert wall.outputs == ("x", "y", "z")
    assert table["make_window"].host == ("wall0_id", "make_wall") and table["make_window"].yaw is None
    assert table["make_bbox"].yaw == "angle_z" and table["make_bbox"].host is None
    assert table["make_bbox"].sizes == ("scale_x", "scale_y", "scale_z")
    assert table["make_door"].outputs == ("along", "across", "up", "width", "height")
    # A user's command: one point and a size is refined in the world's frame; no size, not at all.
    lark = tmp_path / "marks.lark"
    lark.write_text(
        'make_pillar: "make_pillar" arg{"id", ident{"5000"}} arg{"c_x", coord_x} arg{"c_y", coord_y} '
        'arg{"c_z", coord_z} arg{"radius", length}\n'
        'make_mark: "make_mark" arg{"id", ident{"6000"}} arg{"m_x", coord_x} arg{"m_y", coord_y} '
        'arg{"m_z", coord_z}\n'
        "%extend command: make_pillar | make_mark\n"
    )
    lang = load_language([str(lark)])
    mine = {r.command: r for r in R.refinables(lang)}
    assert mine["make_pillar"] == R.Refinable("make_pillar", (("c_x", "c_y", "c_z"),), ("radius",))
    assert "make_mark" not in mine
    # A Bezier wall's control points need not lie on the scan: not refined.
    assert "make_curved_wall" not in {r.command for r in R.refinables(load_language(["curved_wall"]))}
    # A wall-attached cuboid whose sizes run along the world's axes is read in the world's frame.
    prim = {r.command: r for r in R.refinables(load_language(["wall_prim"]))}["make_wall_prim"]
    assert prim.host is None and prim.yaw is None and prim.sizes == ("size_x", "size_y", "size_z")


def test_the_targets_undo_the_training_draws():
    lang = load_language()
    scene = lang.read(SCENE)
    origin = (0.5, 0.25, -0.1)
    ex = R.examples_from_scene(scene, lang, origin, np.random.default_rng(3))
    # The walls' endpoints first, one example for the corner both walls share; then each opening and box.
    assert ex.uses == [((0, 0), (1, 0)), ((0, 1),), ((1, 1),), ((2, 0),), ((3, 0),), ((4, 0),)]
    # The frames: endpoints in the world's; the door's wall runs along +y, the window's along +x;
    # the box's is its own yaw turned by a draw, and its last target turns it back.
    assert np.allclose(ex.angle.numpy()[:5], [0.0, 0.0, 0.0, math.pi / 2, 0.0], atol=1e-6)
    turn = float(ex.target[5, -1])
    assert abs(turn) > 0.01 and math.isclose(float(ex.angle[5]) + turn, 0.5, abs_tol=1e-6)
    assert not ex.valid[:5, -1].any() and ex.valid[5, -1]  # only the box turns
    truth = R.examples_from_scene(scene, lang, origin)
    assert not torch.allclose(ex.anchor, truth.anchor)  # drawn off
    # A refiner that answers its targets puts everything back where it was, from wherever it was drawn.
    moved = _moved(scene, lang, ex, origin)
    assert moved != scene
    restored = R.refine_scene(moved, lang, ex.target, ex)
    for a, b in zip(restored, scene, strict=True):
        assert a.command == b.command
        fa = [float(v) for v in a.values if isinstance(v, float)]
        fb = [float(v) for v in b.values if isinstance(v, float)]
        assert np.allclose(fa, fb, atol=1e-4)
    # Corrections and sizes: 3 for an endpoint, 5 for a door or a window, 6 and the turn for a box.
    assert ex.valid.sum(1).tolist() == [3, 3, 3, 5, 5, 7]
    # Without draws, nothing to turn.
    assert torch.all(truth.target[:, -1] == 0) and torch.allclose(truth.angle[5], torch.tensor(0.5))


def test_openings_are_attached_to_their_nearest_wall():
    lang = load_language()
    scene = lang.read(SCENE)
    assert R.rehost(scene, lang) == scene  # each opening names its nearest wall already
    # The door stands on wall 0 (x = 1) but names wall 1 (y = 1, 2 m off): it moves to wall 0; the
    # box has no host; a given prefix stays as it is.
    wrong = lang.read(SCENE.replace("make_door, id=1000, wall0_id=0", "make_door, id=1000, wall0_id=1"))
    fixed = R.rehost(wrong, lang)
    assert fixed[2]["wall0_id"] == 0 and list(fixed)[3:] == list(wrong)[3:]
    assert R.rehost(wrong, lang, keep=3)[2]["wall0_id"] == 1
    # Naming the far wall first and the near one second, the two swap; wall 1 is 2 m off the door,
    # not the other side of a partition, so the door names none second.
    pair = lang.read(SCENE.replace("wall0_id=0, wall1_id=-1, position_x=1.0", "wall0_id=1, wall1_id=0, position_x=1.0"))
    door = R.rehost(pair, lang)[2]
    assert (door["wall0_id"], door["wall1_id"]) == (0, -1)
    # Through a partition (wall 2, 0.15 m behind wall 0), the swap keeps both walls.
    behind = "make_wall, id=2, a_x=0.85, a_y=1.0, a_z=0.0, b_x=0.85, b_y=5.0, b_z=0.0, height=2.5, thickness=0.0\n"
    pair = lang.read(
        behind + SCENE.replace("wall0_id=0, wall1_id=-1, position_x=1.0", "wall0_id=2, wall1_id=0, position_x=1.0")
    )
    door = R.rehost(pair, lang)[3]
    assert (door["wall0_id"], door["wall1_id"]) == (0, 2)


def _moved(scene, lang, ex, origin):
    """``scene`` with every refined point where the draws put it (what a decoder might write)."""
    table = R.refinables(lang)
    entities = list(scene)
    for j, used in enumerate(ex.uses):
        r = table[int(ex.command[j])]
        p = ex.anchor[j].double().numpy() + np.asarray(origin)
        for k, point in used:
            entities[k] = entities[k].replace(**{key: float(v) for key, v in zip(r.points[point], p, strict=True)})
            if r.turns:  # and its yaw the frame's
                entities[k] = entities[k].replace(**{r.yaw: round(float(ex.angle[j]), 4)})
    return scene.replace(entities)


def test_the_refiner_sees_the_scan_in_the_entitys_frame():
    torch.manual_seed(0)
    lang = load_language()
    ref = R.Refiner(16, R.refinables(lang), hidden=32, neighbours=8).eval()
    scene = lang.read(SCENE)
    ex = R.examples_from_scene(scene, lang)
    memory = torch.randn(1, 40, 16)
    centres = torch.rand(1, 40, 3) * 6
    mask = torch.ones(1, 40, dtype=torch.bool)
    out = ref(memory, mask, centres, ex)
    # 3 corrections and 3 sizes, then the turn's 12 logits and 12 residuals; unused columns are 0.
    assert out.shape == (6, 6 + 2 * R.TURN_BINS) and ref.n_turn == 2 * R.TURN_BINS
    assert torch.all(out[:3, 3:] == 0) and torch.all(out[3:5, 5:] == 0) and torch.all(out[5, 6:] != 0)
    # Turn the whole scene, scan and entities together, about z: the answers are the same.
    yaw = 0.7
    c, s = math.cos(yaw), math.sin(yaw)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    turned = dataclasses.replace(ex, anchor=ex.anchor @ rot.T, angle=ex.angle + yaw)
    again = ref(memory, mask, centres @ rot.T, turned)
    assert torch.allclose(again[:, :6], out[:, :6], atol=1e-4)
    # But the box's yaw is read in the world's frame: which way it faces is what the scan shows.
    assert not torch.allclose(again[5, 6:], out[5, 6:], atol=1e-4)
    # Tokens beyond a scene's mask are never read.
    wider = torch.cat([memory, torch.randn(1, 5, 16) * 100], 1)
    where = torch.cat([centres, ex.anchor[3:4, None, :].expand(1, 5, 3)], 1)
    keep = torch.cat([mask, torch.zeros(1, 5, dtype=torch.bool)], 1)
    assert torch.allclose(ref(wider, keep, where, ex), out, atol=1e-6)
    # Errors per output, beside a refiner that learned nothing.
    errors = R.refine_errors(ex.target, ex, R.refinables(lang))
    assert errors["make_bbox.scale_z"] == {"median": 0.0, "constant": 0.0, "values": 1}
    assert errors["make_bbox.yaw"] == {"median": 0.0, "constant": 0.0, "values": 1}
    # An untrained turn head reads no turn; a trained one, the likeliest bin's centre and residual.
    assert torch.all(R.answers(ref, out, ex)[:, -1] == 0)
    ref.turned_make_bbox.fill_(1.0)
    out = out.detach()
    # A trained one: around the likeliest bin, its and its neighbours' centres plus residuals,
    # weighed by their probabilities; on two bins' edge, the edge.
    p = out[5, 6 : 6 + R.TURN_BINS].softmax(0)
    k = int(p.argmax())
    x = y = 0.0
    for j in (k - 1, k, k + 1):
        a = (j % R.TURN_BINS) * 2 * math.pi / R.TURN_BINS + float(out[5, 6 + R.TURN_BINS + j % R.TURN_BINS])
        x, y = x + float(p[j % R.TURN_BINS]) * math.cos(a), y + float(p[j % R.TURN_BINS]) * math.sin(a)
    got = float(R.answers(ref, out, ex)[5, -1])  # the turn from the box's written 0.5 rad to it
    assert math.isclose(math.remainder(got + 0.5 - math.atan2(y, x), 2 * math.pi), 0.0, abs_tol=1e-5)
    assert -math.pi <= got < math.pi
    edge = out.clone()
    edge[5, 6:] = 0.0
    edge[5, 6 + 5] = edge[5, 6 + 6] = 10.0  # bins 150° and 180°, residuals 0
    assert math.isclose(float(R.answers(ref, edge, ex)[5, -1]), math.radians(165) - 0.5, abs_tol=1e-4)


def test_a_turn_is_learned_and_written():
    """The turn's loss is least at the true yaw's bin and residual (the box's 0.5 rad, whatever
    frame the draw gave it), and refine_scene turns the yaw, written in [0, 2π)."""
    lang = load_language()
    scene = lang.read(SCENE)
    ex = R.examples_from_scene(scene, lang, rng=np.random.default_rng(5))
    ref = R.Refiner(16, R.refinables(lang), hidden=32)
    width = 2 * math.pi / R.TURN_BINS
    k = round(0.5 / width) % R.TURN_BINS
    n = ref.n_out

    def pred(bin_: int, residual: float) -> torch.Tensor:
        p = torch.zeros(len(ex), n + ref.n_turn)
        p[:, :n] = ex.target[:, :n]
        p[5, n + bin_] = 20.0
        p[5, n + R.TURN_BINS + bin_] = residual
        return p

    right = 0.5 - k * width
    best = float(ref.loss(pred(k, right), ex))
    assert best < 1e-3
    assert float(ref.loss(pred((k + 3) % R.TURN_BINS, right), ex)) > 10
    assert float(ref.loss(pred(k, right + 0.2), ex)) > best + 0.1
    # A trained head's turn, written: the frame's yaw turned back to the box's 0.5 rad.
    ref.turned_make_bbox.fill_(1.0)
    answered = R.answers(ref, pred(k, right), ex)
    moved = scene.replace([*list(scene)[:4], scene[4].replace(angle_z=round(float(ex.angle[5]), 4))])
    assert math.isclose(R.refine_scene(moved, lang, answered, ex)[4]["angle_z"], 0.5, abs_tol=2e-4)
    # A turned yaw is written in [0, 2π).
    full = 2 * math.pi
    for yaw, turn, want in ((6.2, 0.5, 6.7 - full), (0.2, -0.5, full - 0.3), (-3.0, 0.5, full - 2.5)):
        at = scene.replace([*list(scene)[:4], scene[4].replace(angle_z=yaw)])
        ex0 = R.examples_from_scene(at, lang)
        a = ex0.target.clone()
        a[5, -1] = turn
        assert math.isclose(R.refine_scene(at, lang, a, ex0)[4]["angle_z"], want, abs_tol=1e-4)


@pytest.fixture(scope="module")
def rooms(door_rooms) -> Path:
    return door_rooms


def _recipe(rooms: Path, out: Path, **kw):
    return tiny_recipe(rooms, out, **{"steps": 6, "warmup": 2, "ckpt_every": 3, "translate": 0.5, **kw})


def test_a_fine_tune_adds_a_refiner_and_trains_it_alone(rooms, tmp_path):
    train(_recipe(rooms, tmp_path / "base", steps=3), progress=False)
    base = load_checkpoint(tmp_path / "base" / "model.safetensors")
    assert base.model.refiner is None
    grown = _grown(
        base.model, recipe_from("tiny", {"model_overrides": {"refiner": 32}}), base.language.tokenizer("native")
    )
    assert grown.refiner is not None and "refiner" in grown.parameter_counts()
    out = tmp_path / "ref"
    init = str(tmp_path / "base" / "model.safetensors")
    overrides = {"refiner": 32, "refiner_neighbours": 8}
    validated = {"val": [str(rooms / "data")], "val_every": 6, "val_scenes": 2}
    res = train(
        _recipe(rooms, out, init=init, model_overrides=overrides, refiner_only=True, **validated), progress=False
    )
    ft = load_checkpoint(out / "model.safetensors")
    # The encoder and decoder are the base's, bit for bit; the refiner trained.
    for k, v in base.model.state_dict().items():
        assert torch.equal(ft.model.state_dict()[k], v), k
    assert ft.model.refiner is not None and ft.model.config.refiner == 32
    # The rooms have walls and doors but no window or box: only those heads trained, and only they apply.
    assert ft.model.refiner.is_trained("make_door") and not ft.model.refiner.is_trained("make_window")
    assert ft.model.refiner.is_trained("make_wall")
    fresh = _grown(base.model, recipe_from("tiny", {"model_overrides": overrides}), base.language.tokenizer("native"))
    assert not torch.equal(ft.model.refiner.heads["make_door"][2].weight, fresh.refiner.heads["make_door"][2].weight)
    errors = res["val_refine_error"]
    assert errors["make_door.width"]["values"] == 4 and "constant" in errors["make_door.along"]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert any("val_refine_error" in r for r in rows) and rows[-1]["decoded"] == 2
    # Without a refiner, refiner_only is refused, saying what to set.
    with pytest.raises(SslangError, match=r"refiner_only .* has none: set \[model\] refiner"):
        train(_recipe(rooms, tmp_path / "no", refiner_only=True), progress=False)


def test_the_refiner_trains_with_the_model_and_predict_uses_it(rooms, tmp_path):
    out = tmp_path / "joint"
    train(_recipe(rooms, out, model_overrides={"refiner": 32, "refiner_neighbours": 8}), progress=False)
    ck = load_checkpoint(out / "model.safetensors")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(math.isfinite(r["loss"]) for r in rows if "loss" in r)
    from sslang.ase import load_scene_folder

    clouds = [load_scene_folder(rooms / "data" / f"room{i}").points.xyz for i in range(3)]
    plain = Predictor(ck.model, ck.language, refine=False)
    refined = Predictor(ck.model, ck.language)
    assert refined.refine and not plain.refine
    a = plain.predict(clouds, max_tokens=200, batch_size=1)
    b = refined.predict(clouds, max_tokens=200, batch_size=1)
    c = dict(refined.predict_stream(iter(clouds), max_tokens=200, batch_size=2))
    for k in range(3):
        assert [e.command for e in a[k].scene] == [e.command for e in b[k].scene]
        assert b[k].scene == c[k].scene  # the batched stream refines the same way
        assert _meetings(a[k].scene) == _meetings(b[k].scene)  # walls that met still meet
        assert np.array_equal(a[k].tokens, b[k].tokens)  # refining changes no decoded token
    # A prefix's own entities are the user's: they stay as given.
    lang = ck.language
    known = lang.read(
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=3.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.5, position_y=0.0, position_z=1.0, "
        "width=0.9, height=2.0\n"
    )
    [p] = refined.predict([clouds[0]], max_tokens=200, prefix=known)
    [q] = plain.predict([clouds[0]], max_tokens=200, prefix=known)
    assert p.prefix_entities == 2 and list(p.scene)[:2] == list(q.scene)[:2]
    assert {e.command for e in list(p.scene)[:2]} == {"make_wall", "make_door"}


def _meetings(scene) -> set[tuple[int, int, int, int]]:
    """Which wall endpoints coincide: (wall, end, wall, end) for every pair at one point."""
    walls = [e for e in scene if e.command == "make_wall"]
    ends = [(i, j, tuple(w[f"{p}_{a}"] for a in "xyz")) for i, w in enumerate(walls) for j, p in enumerate("ab")]
    return {(i, j, k, m) for i, j, p in ends for k, m, q in ends if (i, j) < (k, m) and p == q}


def test_a_refiner_loads_into_a_language_with_a_new_command_by_name(tmp_path):
    lang = load_language()
    model = build_model(dataclasses.replace(PRESETS["tiny"], refiner=32), lang.tokenizer("native"))
    model.refiner.trained_make_door.fill_(1.0)
    path = tmp_path / "m.safetensors"
    save_checkpoint(path, model, lang)
    back = load_checkpoint(path)
    assert all(torch.equal(v, back.model.state_dict()[k]) for k, v in model.state_dict().items())
    lark = tmp_path / "pillar.lark"
    lark.write_text(
        'make_pillar: "make_pillar" arg{"id", ident{"5000"}} arg{"c_x", coord_x} arg{"c_y", coord_y} '
        'arg{"c_z", coord_z} arg{"radius", length}\n'
        "%extend command: make_pillar\n"
    )
    wider = load_language([str(lark)])
    moved = load_checkpoint(path, wider)
    r = moved.model.refiner
    assert set(r.heads) == {"make_wall", "make_door", "make_window", "make_bbox", "make_pillar"}
    assert torch.equal(r.heads["make_door"][0].weight, model.refiner.heads["make_door"][0].weight)
    mean = torch.stack([model.refiner.queries[k] for k in ("make_wall", "make_door", "make_window", "make_bbox")]).mean(
        0
    )
    assert torch.allclose(r.queries["make_pillar"], mean)
    assert r.is_trained("make_door") and not r.is_trained("make_pillar") and not r.is_trained("make_bbox")
    # A file from before the refiner read yaws (no turn heads) loads, its turn untrained and unused.
    state = {k: v for k, v in model.state_dict().items() if ".turns." not in k and "turned_" not in k}
    older = build_model(dataclasses.replace(PRESETS["tiny"], refiner=32), lang.tokenizer("native"))
    older.load_state_dict(older.refiner.complete_state(state), strict=True)
    assert older.refiner.turning == ["make_bbox"] and not older.refiner.is_turned("make_bbox")
    # A new command with a yaw gets a turn head of its own, fresh and untrained.
    stairs = load_checkpoint(path, load_language([str(STAIRS)])).model.refiner
    assert stairs.turning == ["make_bbox", "make_stairs"] and not stairs.is_turned("make_stairs")


def test_training_the_refiner_alone_resumes_bit_for_bit(rooms, tmp_path):
    train(_recipe(rooms, tmp_path / "base", steps=2), progress=False)
    init = str(tmp_path / "base" / "model.safetensors")
    kw = {"init": init, "model_overrides": {"refiner": 32, "refiner_neighbours": 8}, "refiner_only": True}
    train(_recipe(rooms, tmp_path / "whole", **kw), progress=False)
    train(_recipe(rooms, tmp_path / "cut", **kw), progress=False, stop_after=4)
    train(_recipe(rooms, tmp_path / "cut", **kw), progress=False, resume=True)
    a = load_checkpoint(tmp_path / "whole" / "model.safetensors").model.state_dict()
    b = load_checkpoint(tmp_path / "cut" / "model.safetensors").model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows = [json.loads(line) for line in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()]
    assert "refine_loss" in rows[0] and "ce" not in rows[0] and "entities_per_s" in rows[0]


def test_predict_refines_unless_told_not_to(tmp_path):
    from click.testing import CliRunner

    from sslang.cli import main

    lang = load_language()
    tok = lang.tokenizer("native")
    torch.manual_seed(0)
    model = build_model(dataclasses.replace(PRESETS["tiny"], refiner=32, refiner_neighbours=8), tok)
    with torch.no_grad():
        model.decoder.head[-1].bias[tok.stop] = -1e4  # untrained: write entities until the cap
    model.refiner.trained_make_bbox.fill_(1.0)  # as if trained (this untrained decoder writes boxes)
    ckpt = tmp_path / "tiny.safetensors"
    save_checkpoint(ckpt, model, lang, step=1)
    toy_room(tmp_path / "rooms" / "a", 4.0, 3.0, door=True, seed=1)
    texts = {}
    for flag in ([], ["--no-refine"]):
        out = tmp_path / f"p{len(flag)}.txt"
        args = ["predict", tmp_path / "rooms" / "a", "-o", out, "--model", ckpt, "--max-tokens", "300", "-q", *flag]
        r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
        assert r.exit_code == 0, r.output
        texts[bool(flag)] = out.read_text()
        assert len(lang.read_file(out)) > 0  # refined or not, a valid scene
    assert texts[False].startswith("# predicted by sslang predict: tiny.safetensors (step 1), greedy, refined\n")
    assert "refined" not in texts[True].splitlines()[0]
    plain, refined = lang.read(texts[True]), lang.read(texts[False])
    assert [e.command for e in plain] == [e.command for e in refined]
    changed = [a.command for a, b in zip(plain, refined, strict=True) if a != b]
    assert changed and set(changed) == {"make_bbox"}
    # Their yaws stay: the turn's head never trained.
    assert all(a["angle_z"] == b["angle_z"] for a, b in zip(plain, refined, strict=True) if a.command == "make_bbox")


def test_model_info_says_a_yaws_error_in_degrees(tmp_path):
    from click.testing import CliRunner

    from sslang.cli import main

    lang = load_language()
    model = build_model(dataclasses.replace(PRESETS["tiny"], refiner=32), lang.tokenizer("native"))
    errors = {
        "make_bbox.width": {"median": 0.021, "constant": 0.3, "values": 5},
        "make_bbox.yaw": {"median": math.radians(1.5), "constant": math.radians(90.0), "values": 5},
    }
    path = save_checkpoint(tmp_path / "m.safetensors", model, lang, step=3, validation={"val_refine_error": errors})
    r = CliRunner().invoke(main, ["model", "info", str(path)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "make_bbox.yaw          1.5° (unturned: 90.0°; 5 values)" in r.output
    assert "make_bbox.width        0.021 m" in r.output
