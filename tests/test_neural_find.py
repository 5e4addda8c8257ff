"""The finder (neural/find.py): what it searches for follows from the declarations, its anchors label
what is along each wall, it adds what the decoder missed where nothing stands, it trains (alone or
in a fine-tune that switches it on) and predict uses it."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import fine_tune_switching_on  # noqa: E402

from sslang import load_language  # noqa: E402
from sslang.neural import find as F  # noqa: E402
from sslang.neural import refine as R  # noqa: E402
from sslang.neural.inference import Predictor  # noqa: E402

WALLS = (
    "make_wall, id=0, a_x=1.0, a_y=1.0, a_z=0.0, b_x=1.0, b_y=5.0, b_z=0.0, height=2.5, thickness=0.0\n"
    "make_wall, id=1, a_x=1.0, a_y=1.0, a_z=0.0, b_x=5.0, b_y=1.0, b_z=0.0, height=2.5, thickness=0.0\n"
)
DOOR = (
    "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, position_y=3.0, position_z=1.0, "
    "width=0.9, height=2.0\n"
)
WINDOW = (
    "make_window, id=2000, wall0_id=1, wall1_id=-1, position_x=3.0, position_y=1.0, position_z=1.5, "
    "width=1.2, height=0.8\n"
)
BOX = (
    "make_bbox, id=3000, class=table, position_x=3.0, position_y=3.0, position_z=0.4, angle_z=0.5, scale_x=1.2, "
    "scale_y=0.8, scale_z=0.8\n"
)


def test_what_is_searched_for_follows_from_the_declarations(tmp_path):
    assert [r.command for r in F.findables(load_language())] == ["make_door", "make_window"]
    # A user's command on a wall is found when the finder can write all of it: an optional depth is
    # fine, a required reference to a door (with no "none") is not; a box (its own yaw) is not on a wall.
    lark = tmp_path / "niches.lark"
    lark.write_text(
        'make_niche: "make_niche" arg{"id", ident{"7000"}} arg{"wall0_id", ref{"make_wall"}} '
        'arg{"position_x", coord_x} arg{"position_y", coord_y} arg{"position_z", coord_z} '
        'arg{"width", length} opt{"depth", length, "0.2"}\n'
        'make_vent: "make_vent" arg{"id", ident{"7100"}} arg{"wall0_id", ref{"make_wall"}} '
        'arg{"door_id", ref{"make_door"}} arg{"position_x", coord_x} arg{"position_y", coord_y} '
        'arg{"position_z", coord_z} arg{"width", length}\n'
        "%extend command: make_niche | make_vent\n"
    )
    found = [r.command for r in F.findables(load_language([str(lark)]))]
    assert "make_niche" in found and "make_vent" not in found and "make_bbox" not in found


def test_the_anchors_label_what_is_along_each_wall():
    lang = load_language()
    scene = lang.read(WALLS + DOOR + WINDOW + BOX)
    origin = np.array([0.5, 0.25, -0.1])
    door = np.array([1.0, 3.0, 1.0]) - origin
    window = np.array([3.0, 1.0, 1.5]) - origin
    table = R.refinables(lang)
    ex = F.find_examples(scene, lang, origin, np.random.default_rng(4), limit=1000)
    assert len(ex) > 10 and set(ex.target[:, 0].tolist()) == {0.0, 1.0}
    for j in range(len(ex)):
        command = table[int(ex.command[j])].command
        wall = ex.uses[j][0][0]
        u = np.array([math.cos(float(ex.angle[j])), math.sin(float(ex.angle[j])), 0.0])
        a = ex.anchor[j].double().numpy()
        centre = door if command == "make_door" else window
        on_this_wall = (command == "make_door") == (wall == 0)
        along = float((centre - a) @ u)
        if ex.target[j, 0] > 0.5:
            # A positive anchor: its opening is on its wall, near it, and the targets lead to its centre.
            assert on_this_wall and abs(along) <= F.RADIUS + 1e-6
            assert ex.valid[j].all()
            assert abs(float(ex.target[j, 1]) - along) < 1e-5
            assert abs(a[2] + float(ex.target[j, 2]) - centre[2]) < 1e-5
        else:
            assert not ex.valid[j, 1:].any()
            assert not on_this_wall or abs(along) >= F.GAP - 1e-6
    # A budget per scene, at most half of it positive.
    small = F.find_examples(scene, lang, origin, np.random.default_rng(4), limit=8)
    assert len(small) == 8 and 1 <= int(small.target[:, 0].sum()) <= 4
    # At inference: one anchor every SPACING along each wall, HEIGHT above its base, for each command.
    run = F.find_examples(scene, lang, origin)
    assert len(run) == 2 * 2 * int(4.0 / F.SPACING)
    assert torch.allclose(run.anchor[:, 2], torch.full((len(run),), F.HEIGHT + 0.1))
    assert not run.target.any()


def _refiner(lang, found=True):
    ref = R.Refiner(16, R.refinables(lang), hidden=32, neighbours=8, find=["make_door", "make_window"]).eval()
    for c in ("make_door", "make_window"):
        getattr(ref, f"trained_{c}").fill_(1.0)
        getattr(ref, f"found_{c}").fill_(float(found))
    return ref


def _peaks_at(points, command, lang, width=0.05, logit=4.0):
    """A stand-in for Refiner.find: a peak of ``logit`` at anchors within ``width`` (m, model frame)
    of ``points`` for ``command``, -10 elsewhere; offsets zero."""
    index = [r.command for r in R.refinables(lang)].index(command)

    def find(memory, mask, positions, ex):
        out = torch.zeros((len(ex), 3))
        out[:, 0] = -10.0
        for p in points:
            near = ((ex.anchor[:, :2] - torch.tensor(p[:2])).norm(dim=1) < width) & (ex.command == index)
            out[near, 0] = logit
        return out

    return find


def test_the_finder_adds_what_the_decoder_missed_where_nothing_stands():
    lang = load_language()
    decoded = lang.read(WALLS + DOOR + BOX)  # the decoder missed the window
    origin = [0.0, 0.0, 0.0]
    memory, mask, centres = torch.randn(1, 20, 16), torch.ones(1, 20, dtype=torch.bool), torch.rand(1, 20, 3) * 5
    ref = _refiner(lang)
    lps = [np.array([-1.0, -2.0, -3.0, -4.0])]
    # Anchors stand every SPACING from SPACING / 2 along each wall (both walls start at 1.0).
    x = 1.0 + F.SPACING / 2 + F.SPACING * round((2.0 - F.SPACING / 2) / F.SPACING)
    # A window where none is (on wall 1, near x = 3), and a window peak right at the decoded door.
    ref.find = _peaks_at([(x, 1.0), (1.0, x)], "make_window", lang)
    [scene], [lp] = F.find_scenes(ref, [decoded], lps, lang, memory, mask, centres, [origin], drop=0.0)
    assert [e.command for e in scene] == ["make_wall", "make_wall", "make_door", "make_window", "make_bbox"]
    w = scene[3]
    assert (w.id, w["wall0_id"], w["wall1_id"]) == (2000, 1, -1)
    assert abs(w["position_x"] - x) < 1e-6 and abs(w["position_y"] - 1.0) < 1e-6
    assert abs(w["position_z"] - F.HEIGHT) < 1e-6
    assert lp.tolist()[:3] == [-1.0, -2.0, -3.0] and lp[4] == -4.0
    assert abs(lp[3] - math.log(1 / (1 + math.exp(-4.0)))) < 1e-9
    # Below the threshold, nothing is added; nor by a finder that never trained.
    ref.find = _peaks_at([(x, 1.0)], "make_window", lang, logit=-1.0)
    assert F.find_scenes(ref, [decoded], lps, lang, memory, mask, centres, [origin], drop=0.0)[0] == [decoded]
    untrained = _refiner(lang, found=False)
    untrained.find = _peaks_at([(x, 1.0)], "make_window", lang)
    assert F.find_scenes(untrained, [decoded], lps, lang, memory, mask, centres, [origin], drop=0.0)[0] == [decoded]
    # A given prefix stays first: what is found comes after it.
    ref.find = _peaks_at([(x, 1.0)], "make_window", lang)
    [kept], _ = F.find_scenes(ref, [decoded], lps, lang, memory, mask, centres, [origin], keep=[4], drop=0.0)
    assert list(kept)[:4] == list(decoded) and kept[4].command == "make_window"
    # The next free id follows the decoder's own.
    two = lang.read(WALLS + DOOR + WINDOW.replace("position_x=3.0", "position_x=4.5"))
    ref.find = _peaks_at([(x, 1.0)], "make_window", lang)
    [more], _ = F.find_scenes(ref, [two], [np.zeros(4)], lang, memory, mask, centres, [origin], drop=0.0)
    assert [e.id for e in more if e.command == "make_window"] == [2000, 2001]
    # With drop, a decoded opening the finder does not see along its wall goes; one it sees stays.
    ref.find = _peaks_at([(x, 1.0)], "make_window", lang)
    [fewer], [lp] = F.find_scenes(ref, [decoded], lps, lang, memory, mask, centres, [origin], drop=0.5)
    assert [e.command for e in fewer] == ["make_wall", "make_wall", "make_window", "make_bbox"]
    assert lp.tolist()[:2] == [-1.0, -2.0] and lp[3] == -4.0
    ref.find = _peaks_at([(x, 1.0)], "make_window", lang)
    seen = _peaks_at([(1.0, 3.0)], "make_door", lang, width=F.RADIUS)
    both = ref.find
    ref.find = lambda *a: torch.maximum(both(*a), seen(*a))
    [same], _ = F.find_scenes(ref, [decoded], lps, lang, memory, mask, centres, [origin], drop=0.5)
    assert [e.command for e in same].count("make_door") == 1
    # A repeat of a decoded opening goes (the one the finder sees less), and so does one off every wall.
    twice = lang.read(WALLS + DOOR + DOOR.replace("id=1000", "id=1001").replace("position_y=3.0", "position_y=3.2"))
    ref.find = _peaks_at([(1.0, 3.0)], "make_door", lang, width=F.RADIUS)
    [once], [lp] = F.find_scenes(ref, [twice], [np.zeros(4)], lang, memory, mask, centres, [origin], drop=0.5)
    assert [e.id for e in once if e.command == "make_door"] == [1000] and len(lp) == 3
    adrift = lang.read(WALLS + DOOR.replace("position_x=1.0", "position_x=2.0"))  # 1 m off wall 0
    ref.find = _peaks_at([(1.0, 3.0)], "make_door", lang, width=F.RADIUS, logit=0.0)  # seen, not found
    [gone], _ = F.find_scenes(ref, [adrift], [np.zeros(3)], lang, memory, mask, centres, [origin], drop=0.5)
    assert [e.command for e in gone] == ["make_wall", "make_wall"]
    # ... and one on its wall's line past its end (wall 0 ends at y = 5): on no wall, nothing to cut.
    # (No anchor stands there, so the finder cannot say; it is gone all the same.)
    ref.find = _peaks_at([], "make_door", lang)
    past = lang.read(WALLS + DOOR.replace("position_y=3.0", "position_y=5.6"))
    [beyond], _ = F.find_scenes(ref, [past], [np.zeros(3)], lang, memory, mask, centres, [origin], drop=0.5)
    assert [e.command for e in beyond] == ["make_wall", "make_wall"]
    ref.find = _peaks_at([(1.0, 4.95)], "make_door", lang, width=F.RADIUS)  # it sees one near the end
    end = lang.read(WALLS + DOOR.replace("position_y=3.0", "position_y=4.95"))  # near its end, still on it
    [kept_near_end], _ = F.find_scenes(ref, [end], [np.zeros(3)], lang, memory, mask, centres, [origin], drop=0.5)
    assert [e.command for e in kept_near_end] == ["make_wall", "make_wall", "make_door"]
    # ... and a given one stays whatever the finder says.
    ref.find = _peaks_at([], "make_door", lang)
    [given], _ = F.find_scenes(ref, [decoded], lps, lang, memory, mask, centres, [origin], keep=[3], drop=0.5)
    assert list(given) == list(decoded)
    # The finder on real tensors: one output row per anchor, finite.
    real = _refiner(lang)
    ex = F.find_examples(decoded, lang, origin)
    out = real.find(memory, mask, centres, ex)
    assert out.shape == (len(ex), 3) and torch.isfinite(out).all()


@pytest.fixture(scope="module")
def rooms(door_rooms) -> Path:
    return door_rooms


def test_a_fine_tune_switches_the_finder_on_and_predict_uses_it(rooms, tmp_path):
    base, ck, res = fine_tune_switching_on(rooms, tmp_path, {"finder": True})
    assert not base.model.config.finder and not base.model.refiner.finding
    r = ck.model.refiner
    # The rooms have doors and no window: both finders trained (the window's on negatives only), but
    # the window's refiner head never did, so only doors are searched for.
    assert ck.model.config.finder and r.is_found("make_door") and r.is_found("make_window")
    assert r.is_trained("make_door") and not r.is_trained("make_window")
    for k, v in base.model.state_dict().items():  # the encoder and decoder stay the base's
        if not k.startswith("refiner."):
            assert torch.equal(ck.model.state_dict()[k], v), k
    door = res["val_find"]["make_door"]
    assert 0.0 < door["positive"] <= 0.5 and door["anchors"] > 0 and math.isfinite(door["along_anchor"])
    rows = [json.loads(line) for line in (tmp_path / "tuned" / "metrics.jsonl").read_text().splitlines()]
    assert all(math.isfinite(row["loss"]) for row in rows if "loss" in row)
    from sslang.ase import load_scene_folder

    clouds = [load_scene_folder(rooms / "data" / f"room{i}").points.xyz for i in range(3)]
    finding = Predictor(ck.model, ck.language)
    plain = Predictor(ck.model, ck.language, find=False)
    assert finding.find and not plain.find
    a = finding.predict(clouds, max_tokens=200, batch_size=1)
    b = dict(finding.predict_stream(iter(clouds), max_tokens=200, batch_size=2))
    c = plain.predict(clouds, max_tokens=200, batch_size=1)
    for k in range(3):
        assert a[k].scene == b[k].scene and len(a[k].entity_logprobs) == len(a[k].scene)
        # The finder only adds: every decoded entity is still there, in order.
        decoded = [e.command for e in c[k].scene]
        it = iter(e.command for e in a[k].scene)
        assert all(cmd in it for cmd in decoded)
        for cmd in ("make_wall", "make_window", "make_bbox"):  # only doors can have been added
            assert sum(e.command == cmd for e in a[k].scene) == decoded.count(cmd)
