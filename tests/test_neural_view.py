"""The refiner's view (neural/view.py): which commands it serves follows from the declarations, its
picture shows the scan in the opening's frame, switching it on changes nothing until it has trained,
and a fine-tune that switches it on trains it and predict uses it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import fine_tune_switching_on  # noqa: E402

from sslang import load_language  # noqa: E402
from sslang.neural import refine as R  # noqa: E402
from sslang.neural import view as V  # noqa: E402
from sslang.neural.inference import Predictor  # noqa: E402


def test_what_is_viewed_follows_from_the_declarations(tmp_path):
    assert V.viewables(R.refinables(load_language())) == {
        "make_wall": V.PLAN,  # its endpoints, from above
        "make_door": V.ELEVATION,  # on its wall
        "make_window": V.ELEVATION,
    }  # a box (its own yaw, no wall) is not viewed
    lark = tmp_path / "niches.lark"
    lark.write_text(
        'make_niche: "make_niche" arg{"id", ident{"7000"}} arg{"wall0_id", ref{"make_wall"}} '
        'arg{"position_x", coord_x} arg{"position_y", coord_y} arg{"position_z", coord_z} '
        'arg{"width", length} opt{"depth", length, "0.2"}\n'
        "%extend command: make_niche\n"
    )
    assert V.viewables(R.refinables(load_language([str(lark)])))["make_niche"] == V.ELEVATION


def _wall_with_hole(yaw: float = 0.0) -> tuple[torch.Tensor, np.ndarray]:
    """Voxel centres on a 6 m wall along x (rotated by ``yaw`` about the origin), 5 cm apart, with a
    hole 1.0-2.0 m along and 1.0-2.0 m up, and a column of points 20 cm behind it; and the hole's
    centre (rotated)."""
    a, z = np.meshgrid(np.arange(-3.0, 3.0, 0.05) + 0.025, np.arange(0.0, 2.5, 0.05) + 0.025, indexing="ij")
    hole = (a > 1.0) & (a < 2.0) & (z > 1.0) & (z < 2.0)
    a, z = a[~hole], z[~hole]
    pts = [np.stack([a, np.zeros_like(a), z], 1), np.array([[-1.0 + 0.025, -0.2, 1.225]])]
    xyz = np.concatenate(pts)
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return torch.tensor(xyz @ rot.T, dtype=torch.float32), rot @ np.array([1.5, 0.0, 1.5])


def test_the_picture_shows_the_wall_in_the_openings_frame():
    xyz, centre = _wall_with_hole()
    owner = torch.zeros(len(xyz), dtype=torch.long)
    anchor = torch.tensor(centre[None], dtype=torch.float32)
    [img] = V.rasterise(xyz, owner, torch.zeros(1, dtype=torch.long), anchor, torch.zeros(1))
    right, on, left = img  # bands across, in the frame: b < -0.1 m (right of the wall's direction), on it, left
    assert float(left.sum()) == 0.0 and float(right.sum()) > 0.0
    # Columns are 5 cm along from -3.2 m, rows 5 cm up from -1.6 m about the anchor (1.5, 0, 1.5).
    col = lambda along: int((along - 1.5 + V.ELEVATION.half_cols) / V.PIXEL)  # noqa: E731
    row = lambda up: int((up - 1.5 + V.ELEVATION.half_rows) / V.PIXEL)  # noqa: E731
    assert float(on[row(1.1) : row(1.9), col(1.1) : col(1.9)].sum()) == 0.0  # the hole
    assert float(on[row(1.1) : row(1.9), col(0.5) : col(0.9)].min()) > 0.0  # the wall beside it
    assert float(on[row(2.6) :, :].sum()) == 0.0  # above the wall
    assert float(right[row(1.225), col(-0.975)]) > 0.0  # the point behind, where it is
    # The same wall turned by any yaw, read in its own frame, gives the same picture.
    for yaw in (0.7, math.pi / 2, -2.0):
        turned, c2 = _wall_with_hole(yaw)
        [again] = V.rasterise(
            turned,
            owner,
            torch.zeros(1, dtype=torch.long),
            torch.tensor(c2[None], dtype=torch.float32),
            torch.tensor([yaw]),
        )
        assert float((again - img).abs().sum()) <= 0.02 * float(img.sum()), yaw  # pixel edges may round
    # Each example reads its own scene only.
    two = V.rasterise(
        torch.cat([xyz, xyz + 100.0]),
        torch.cat([owner, owner + 1]),
        torch.tensor([1, 0]),
        torch.cat([anchor + 100.0, anchor]),
        torch.zeros(2),
    )
    assert torch.equal(two[0], img) and torch.equal(two[1], img)
    # Many anchors of one scene (rasterised a few at a time) get what each gets alone.
    gen = torch.Generator().manual_seed(0)
    many = torch.rand(40, 3, generator=gen) * torch.tensor([6.0, 0.4, 2.5]) - torch.tensor([3.0, 0.2, 0.0])
    yaws = torch.rand(40, generator=gen) * 6.0
    together = V.rasterise(xyz, owner, torch.zeros(40, dtype=torch.long), many, yaws)
    for k in (0, 17, 39):
        alone = V.rasterise(xyz, owner, torch.zeros(1, dtype=torch.long), many[k : k + 1], yaws[k : k + 1])
        assert torch.equal(together[k], alone[0]), k


def test_a_walls_end_is_seen_from_above():
    # Two walls meeting at (2, 1), 2.5 m high: one along x from (0, 1), one along y up to (2, 3).
    t = np.arange(0.0, 2.0, 0.05) + 0.025
    z = np.arange(0.0, 2.5, 0.05) + 0.025
    tt, zz = np.meshgrid(t, z, indexing="ij")
    one = np.stack([tt.ravel(), np.full(tt.size, 1.025), zz.ravel()], 1)
    two = np.stack([np.full(tt.size, 2.025), 1.0 + tt.ravel(), zz.ravel()], 1)
    xyz = torch.tensor(np.concatenate([one, two]), dtype=torch.float32)
    [img] = V.rasterise(
        xyz,
        torch.zeros(len(xyz), dtype=torch.long),
        torch.zeros(1, dtype=torch.long),
        torch.tensor([[2.0, 1.0, 0.0]]),
        torch.zeros(1),
        V.PLAN,
    )
    assert img.shape == V.PLAN.shape == (3, 64, 64)
    px = lambda v: int((v + 1.6) / V.PIXEL)  # noqa: E731  (metres from the endpoint → pixel)
    low, middle, top = img
    for band in (low, middle, top):  # every band of height sees both walls, and nothing elsewhere
        occupied = set(map(tuple, (band > 0).nonzero().tolist()))
        assert (px(0.025), px(-1.0)) in occupied and (px(1.0), px(0.025)) in occupied
        assert all(r == px(0.025) or c == px(0.025) for r, c in occupied)
    # Row r, column c of a band: y, x about the endpoint; the first wall runs left of it (x < 2).
    assert float(middle[px(0.025), : px(0.0)].min()) > 0.0 and float(middle[px(0.025), px(0.1) :].sum()) == 0.0


def test_switching_the_view_on_changes_nothing_until_it_has_trained():
    lang = load_language()
    table = R.refinables(lang)
    torch.manual_seed(0)
    plain = R.Refiner(16, table, hidden=32, neighbours=8).eval()
    viewing = R.Refiner(16, table, hidden=32, neighbours=8, view=V.viewables(table)).eval()
    state = viewing.complete_state({"refiner." + k: v for k, v in plain.state_dict().items()})
    viewing.load_state_dict({k[len("refiner.") :]: v for k, v in state.items()})
    assert not viewing.is_viewed("make_door")
    scene = lang.read(
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\n"
        "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, position_y=0.0, position_z=1.0, "
        "width=0.9, height=2.0\n"
    )
    ex = R.examples_from_scene(scene, lang)
    memory, mask, centres = torch.randn(1, 10, 16), torch.ones(1, 10, dtype=torch.bool), torch.rand(1, 10, 3) * 4
    xyz, _ = _wall_with_hole()
    voxels = (xyz, torch.zeros(len(xyz), dtype=torch.long))
    with torch.no_grad():
        assert torch.equal(plain(memory, mask, centres, ex), viewing(memory, mask, centres, ex, voxels))
        # Marked trained, its zero last layer still adds nothing: the view starts from the refiner.
        viewing.viewed_make_door.fill_(1.0)
        assert torch.allclose(plain(memory, mask, centres, ex), viewing(memory, mask, centres, ex, voxels))
    # In training the view's heads get a gradient (their last layer first, as it starts at zero).
    viewing.train()
    out = viewing(memory, mask, centres, ex, voxels)
    out.sum().backward()
    assert float(viewing.view_heads["make_door"][-1].weight.grad.abs().sum()) > 0.0


@pytest.fixture(scope="module")
def rooms(door_rooms) -> Path:
    return door_rooms


def test_a_fine_tune_switches_the_view_on_and_predict_uses_it(rooms, tmp_path):
    base, ck, _ = fine_tune_switching_on(rooms, tmp_path, {"view": True}, lr=1e-2)
    assert not base.model.config.view and not base.model.refiner.viewing
    r = ck.model.refiner
    # The rooms have doors and no window: the door's view head trained, the window's never ran.
    assert ck.model.config.view and r.is_viewed("make_door") and not r.is_viewed("make_window")
    assert float(r.view_heads["make_door"][-1].weight.detach().abs().sum()) > 0.0
    for k, v in base.model.state_dict().items():  # the encoder and decoder stay the base's
        if not k.startswith("refiner."):
            assert torch.equal(ck.model.state_dict()[k], v), k
    from sslang.ase import load_scene_folder

    clouds = [load_scene_folder(rooms / "data" / f"room{i}").points.xyz for i in range(3)]
    pr = Predictor(ck.model, ck.language)
    a = pr.predict(clouds, max_tokens=200, batch_size=1)
    b = dict(pr.predict_stream(iter(clouds), max_tokens=200, batch_size=2))
    c = pr.predict(clouds, max_tokens=200, batch_size=3)
    for k in range(3):
        assert a[k].scene == b[k].scene == c[k].scene
