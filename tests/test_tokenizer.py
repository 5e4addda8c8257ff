"""Tokenizer profiles: native round trips, ase bit-exactness against a reference of the release, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import needs_fixtures, real_files

from sslang import Scene, TokenizeError, load_language
from sslang.values import Real

HERE = Path(__file__).resolve().parent
GOLDEN = sorted((HERE / "golden").glob("*.ssl"))


def _golden_scenes():
    for p in GOLDEN:
        text = p.read_text()
        ext = next((ln.split(":", 1)[1].split() for ln in text.splitlines() if ln.startswith("# ext:")), [])
        yield p.stem, load_language(ext).read(text, p.name)


def assert_close(a: Scene, b: Scene, tol_of) -> None:
    """Same commands and values, each real within ``tol_of(param)``; ids and references exactly."""
    assert [e.command for e in a] == [e.command for e in b]
    for x, y in zip(a, b, strict=True):
        for p, u, v in zip(x.decl.params, x.values, y.values, strict=True):
            if isinstance(p.type, Real):
                assert abs(u - v) <= tol_of(p) + 1e-9, (x, p.key, u, v)
            else:
                assert u == v, (x, p.key, u, v)


# -- native ----------------------------------------------------------------


@pytest.mark.parametrize(("name", "scene"), list(_golden_scenes()))
def test_native_round_trips_within_half_a_resolution(name, scene):
    tok = scene.language.tokenizer("native")
    seq = tok.tokenize(scene)
    back = tok.detokenize(seq.tokens)
    ordered = scene.replace(tok.ordered(scene))
    assert_close(back, ordered, lambda p: p.type.resolution / 2)
    assert np.array_equal(tok.tokenize(back).tokens, seq.tokens)
    assert np.array_equal(tok.tokenize(back).slots, seq.slots)


@needs_fixtures
@pytest.mark.parametrize("path", real_files(), ids=lambda p: p.name)
def test_native_round_trips_real_files(path):
    lang = load_language()
    scene = lang.read_file(path)
    tok = lang.tokenizer("native")
    seq = tok.tokenize(scene)
    assert len(seq) <= 2048 and seq.tokens.max() < tok.vocab_size
    assert_close(tok.detokenize(seq.tokens), scene.replace(tok.ordered(scene)), lambda p: p.type.resolution / 2)


def test_native_structure_and_slots(full):
    tok = full.tokenizer("native")
    assert tok.vocab_size <= 2048 and (tok.pad, tok.start, tok.part, tok.stop, tok.none) == (0, 1, 2, 3, 4)
    assert list(tok.command_token) == list(full.order)
    # one slot per command token and per tokenized parameter, ids are never tokenized
    names = tok.slot_names
    assert names[:4] == ["PAD", "START", "PART", "STOP"]
    assert "make_wall.id" not in names and "make_wall.a_x" in names and "make_door.wall1_id" in names
    assert len(set(names)) == len(names) == tok.n_slots
    text = (HERE / "golden" / "all_extensions.ssl").read_text()
    seq = tok.tokenize(full.read(text))
    assert [names[s] for s in seq.slots[:4]] == ["START", "PART", "make_wall", "make_wall.a_x"]
    assert names[seq.slots[-1]] == "STOP"


def test_native_references_are_ordinals_of_emitted_entities(base):
    text = (
        "make_window, id=2000, wall0_id=7, wall1_id=-1, position_x=1.0, position_y=0.0, position_z=1.5, "
        "width=1.0, height=1.0\n"
        "make_wall, id=5, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_wall, id=7, a_x=4.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=3.0, b_z=0.0, height=2.5, thickness=0.0\n"
    )
    tok = base.tokenizer("native")
    seq = tok.tokenize(base.read(text))
    window = tok.fields["make_window"]
    first = 1 + 2 * tok.entity_length("make_wall") + 1  # START, two walls, PART, then the command
    assert seq.tokens[first] == tok.command_token["make_window"]
    assert seq.tokens[first + 1] == window[0].first_token + 1  # the second wall emitted (id 7)
    assert seq.tokens[first + 2] == tok.none
    back = tok.detokenize(seq.tokens)
    assert [e.id for e in back] == [0, 1, 2000] and back[2]["wall0_id"] == 1  # ids renumbered, reference kept


def test_native_errors_name_the_entity(base):
    tok = base.tokenizer("native")
    scene = base.read(
        "make_wall, id=4, a_x=40.0, a_y=0.0, a_z=0.0, b_x=45.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0"
    )
    with pytest.raises(TokenizeError, match=r"make_wall 4 \(line 1\): a_x=40.0 does not fit .* origin shift"):
        tok.tokenize(scene, origin=(-20.0, 0.0, 0.0))
    box = base.read(
        "make_bbox, id=3000, class=spaceship, position_x=1.0, position_y=2.0, position_z=0.5, "
        "angle_z=0.0, scale_x=1.0, scale_y=1.0, scale_z=1.0"
    )
    with pytest.raises(TokenizeError, match="class 'spaceship' is not in the object_class vocabulary"):
        tok.tokenize(box)


def test_too_many_tokens_is_an_error_not_a_truncation(base):
    line = "make_wall, id={i}, a_x=0.0, a_y=0.0, a_z=0.0, b_x=1.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0"
    scene = base.read("\n".join(line.format(i=i) for i in range(205)))
    with pytest.raises(TokenizeError, match="needs 2052 tokens; the native profile's limit is 2048"):
        base.tokenizer("native").tokenize(scene)
    assert len(base.tokenizer("native").tokenize(scene.replace(scene.entities[:204]))) == 2042


@pytest.mark.parametrize(
    ("tokens", "message"),
    [
        ([2, 3], "starts with START"),
        ([1, 2, 5], "needs 8 value tokens"),
        ([1, 9], "expected PART"),
        ([1, 2, 99], "expected a command token"),
        ([1, 2, 5, 2, 20, 20, 20, 20, 20, 20, 20, 3], "position 3: parameter a_x of make_wall expects"),
        ([1, 2, 6, 13, 4, 20, 20, 20, 20, 20, 3], "position 3: make_door.wall0_id names make_wall #4, but only 0"),
        ([1, 3, 7], "must be PAD"),
        ([1], "no STOP"),
    ],
)
def test_invalid_token_sequences_are_explained(base, tokens, message):
    with pytest.raises(TokenizeError, match=message):
        base.tokenizer("native").detokenize(tokens)


def test_batch_api_pads(base):
    scenes = [s for _, s in _golden_scenes() if s.language is base]
    tok = base.tokenizer("native")
    toks, slots, lengths = tok.tokenize_batch(scenes)
    assert toks.shape == slots.shape == (len(scenes), lengths.max())
    for row, s, n in zip(toks, scenes, lengths, strict=True):
        assert np.array_equal(row[:n], tok.tokenize(s).tokens) and (row[n:] == tok.pad).all()
    again = tok.detokenize_batch(toks)
    assert [len(s) for s in again] == [len(s) for s in scenes]


# -- ase ---------------------------------------------------------------------

torch = pytest.importorskip("torch")

# The release's normalization table and arithmetic, written from its description (and
# its tensors) independently of sslang's implementation: walls translate and normalize
# float32 tensors; doors, windows and boxes translate in float32 then normalize
# Python floats; heights, widths, scales and angles are never translated.
REF_RANGES = {
    "world": (0.0, 32.0),
    "width": (0.0, 25.6),
    "height": (0.0, 25.6),
    "scale": (0.0, 20.0),
    "angle": (-6.2832, 6.2832),
}
REF_PARAMS = {
    "make_wall": [
        ("a_x", "world"),
        ("a_y", "world"),
        ("a_z", "world"),
        ("b_x", "world"),
        ("b_y", "world"),
        ("b_z", "world"),
        ("height", "height"),
        ("thickness", "height"),
    ],
    "make_door": [
        ("position_x", "world"),
        ("position_y", "world"),
        ("position_z", "world"),
        ("width", "width"),
        ("height", "height"),
    ],
    "make_bbox": [
        ("class", "bbox_classes"),
        ("position_x", "world"),
        ("position_y", "world"),
        ("position_z", "world"),
        ("angle_z", "angle"),
        ("scale_x", "scale"),
        ("scale_y", "scale"),
        ("scale_z", "scale"),
    ],
}
REF_PARAMS["make_window"] = REF_PARAMS["make_door"]
REF_CMD = {"make_wall": 1, "make_door": 2, "make_window": 3, "make_bbox": 4}


def reference_ase_tokens(scene: Scene, origin, classes) -> list[int]:
    translation = -torch.as_tensor(origin, dtype=torch.float32)
    ents = []
    for e in scene:
        p = dict(e.params)
        if e.command == "make_wall":
            a = torch.as_tensor([p["a_x"], p["a_y"], p["a_z"]]).float() + translation
            b = torch.as_tensor([p["b_x"], p["b_y"], p["b_z"]]).float() + translation
            # lex-sort the corners by (z, y, x)
            if (b[2].item(), b[1].item(), b[0].item()) < (a[2].item(), a[1].item(), a[0].item()):
                a, b = b, a
            p.update(a_x=a[0], a_y=a[1], a_z=a[2], b_x=b[0], b_y=b[1], b_z=b[2])
        else:
            c = torch.as_tensor([p["position_x"], p["position_y"], p["position_z"]]).float() + translation
            p.update(position_x=float(c[0]), position_y=float(c[1]), position_z=float(c[2]))
        ents.append((e.command, p))

    def key(item):
        cmd, p = item
        f = lambda k: float(p[k])  # noqa: E731
        if cmd == "make_wall":
            return (REF_CMD[cmd], f("a_z"), f("a_y"), f("a_x"), f("b_z"), f("b_y"), f("b_x"))
        if cmd == "make_bbox":
            return (REF_CMD[cmd], f("position_y"), f("position_x"))
        return (REF_CMD[cmd], f("position_z"), f("position_y"), f("position_x"))

    out = [1]
    for cmd, p in sorted(ents, key=key):  # sorted() is stable, like np.lexsort
        out += [2, REF_CMD[cmd] + 6]
        for k, norm in REF_PARAMS[cmd]:
            if norm == "bbox_classes":
                out.append(classes.index(p[k]) + 6)
                continue
            lo, hi = REF_RANGES[norm]
            q = int((p[k] - lo) / (hi - lo) * 640)
            assert 0 <= q < 640
            out.append(q + 6)
    return [*out, 3]


def _ase_scenes():
    for name, scene in _golden_scenes():
        if scene.language is load_language():
            yield name, scene
    for path in real_files():
        yield path.name, load_language().read_file(path)


@pytest.mark.parametrize(("name", "scene"), list(_ase_scenes()))
def test_ase_tokens_match_the_release_reference(name, scene):
    tok = scene.language.tokenizer("ase")
    origin = tok.default_origin(scene)
    try:
        expected = reference_ase_tokens(scene, origin, list(tok.classes))
    except AssertionError:  # the release overflows (e.g. a height of exactly 25.6 m): so must we
        with pytest.raises(TokenizeError, match="outside the ase range"):
            tok.tokenize(scene, origin=origin)
        return
    assert tok.tokenize(scene, origin=origin).tokens.tolist() == expected


def test_ase_fixed_ids_and_types(base):
    tok = base.tokenizer("ase")
    assert tok.vocab_size == 646
    assert tok.command_token == {"make_wall": 7, "make_door": 8, "make_window": 9, "make_bbox": 10}
    assert {c: tok.entity_length(c) for c in tok.command_token} == {
        "make_wall": 10,
        "make_door": 7,
        "make_window": 7,
        "make_bbox": 10,
    }
    names = tok.slot_names
    assert len(names) == 42 and names[:7] == ["PAD", "START", "STOP", "PART", "NOT_USED", "NOT_USED_1", "COMMAND"]
    assert names.index("MAKE_WALL_ID") == 7 and names.index("MAKE_WALL_A_X") == 8
    assert names.index("MAKE_DOOR_WALL0_ID") == 17 and names.index("MAKE_BBOX_SCALE_Z") == 40
    assert names[41] == "NUM"
    seq = tok.tokenize(base.read((HERE / "golden" / "base.ssl").read_text()))
    assert [names[s] for s in seq.slots[:5]] == ["START", "PART", "COMMAND", "MAKE_WALL_A_X", "MAKE_WALL_A_Y"]
    assert names[seq.slots[-1]] == "STOP" and names[seq.slots[1]] == "PART"


def test_ase_extension_commands_and_types_come_after(full):
    tok = full.tokenizer("ase")
    assert [tok.command_token[c] for c in ("make_prim", "make_curved_wall", "make_wall_prim", "make_pillar")] == [
        11,
        12,
        13,
        14,
    ]
    names = tok.slot_names
    assert names[:42] == load_language().tokenizer("ase").slot_names  # the release's types are kept as they are
    assert names[42:45] == ["MAKE_DOOR_OPEN_DEGREE", "MAKE_DOOR_HINGE_SIDE", "MAKE_DOOR_OPEN_DIRECTION"]
    assert names.index("MAKE_PRIM_CLASS") > 41


def test_ase_decodes_at_the_lower_bin_edge_and_shifts_back(base):
    tok = base.tokenizer("ase")
    scene = base.read((HERE / "golden" / "base.ssl").read_text())
    origin = (-1.0, -2.0, 0.0)
    back = tok.detokenize(tok.tokenize(scene, origin=origin).tokens, origin=origin)
    ordered = scene.replace(tok.canonical(scene))
    assert [e.command for e in back] == [e.command for e in ordered]
    widths = {"coordinate": 32 / 640, "length": 25.6 / 640, "size": 20 / 640, "angle": 12.5664 / 640}
    for x, y in zip(back, ordered, strict=True):
        for p, u, v in zip(x.decl.params, x.values, y.values, strict=True):
            if isinstance(p.type, Real):
                w = widths["coordinate" if p.type.axis else p.type.name]
                assert -1e-5 <= v - u < w + 1e-5  # truncation: the decoded value is at or below
    # Openings name their nearest wall, in both wall0_id and wall1_id, as the release does.
    door = back.find("make_door", 1000)
    assert door["wall0_id"] == door["wall1_id"]


def test_ase_out_of_range_is_an_error(base):
    scene = base.read(
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=40.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0"
    )
    with pytest.raises(TokenizeError, match=r"b_x=40.0 is outside the ase range \[0, 32\]"):
        base.tokenizer("ase").tokenize(scene)


def test_ase_yaw_canonicalization_is_the_release_fold(base):
    tok = load_language().tokenizer("ase", canonicalize=True)
    box = base.read(
        "make_bbox, id=3000, class=bed, position_x=1.0, position_y=2.0, position_z=0.5, "
        "angle_z=2.0, scale_x=2.0, scale_y=1.0, scale_z=1.0"
    )
    (e,) = tok.canonical(box)
    assert e["angle_z"] == pytest.approx(2.0 - np.pi)  # folded by pi into [-pi, 0)
    square = box[0].replace(scale_y=2.0)
    (e,) = tok.canonical(box.replace([square]))
    assert -np.pi <= e["angle_z"] < -np.pi / 2  # folded by pi/2


def test_ase_value_less_than_a_bin_below_the_range_is_bin_0_as_in_the_release(base):
    # Real walls can sit a little outside their cloud's minimum corner: the release's int()
    # truncates (x - lo) / (hi - lo) * 640 toward zero, so -0.2 of a bin is bin 0, not an error.
    scene = base.read(
        "make_wall, id=0, a_x=0.0, a_y=1.0, a_z=0.0, b_x=4.0, b_y=1.0, b_z=0.0, height=2.5, thickness=0.0"
    )
    tok = base.tokenizer("ase")
    origin = (0.01, 0.0, 0.0)  # a_x lands at -0.01 m, a fifth of a 5 cm bin below 0
    seq = tok.tokenize(scene, origin=origin)
    assert seq.tokens.tolist() == reference_ase_tokens(scene, origin, list(tok.classes))
    assert seq.tokens[3] == 6  # a_x: bin 0
    # A full bin below is a negative bin in the release (a helper token id: garbage): an error here.
    with pytest.raises(TokenizeError, match=r"a_x=0.0 is outside the ase range \[0, 32\] after the origin shift"):
        tok.tokenize(scene, origin=(0.06, 0.0, 0.0))
