"""Checkpoints that know their language: round trip, refusals, remapping into an extended language."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from sslang import load_language  # noqa: E402
from sslang.declarations import Fragment  # noqa: E402
from sslang.language import build_language  # noqa: E402
from sslang.neural.checkpoint import (  # noqa: E402
    CheckpointError,
    load_checkpoint,
    read_metadata,
    save_checkpoint,
    vocabulary_tables,
)
from sslang.neural.model import VoxelBatch, build_model  # noqa: E402

STAIRS = Path(__file__).resolve().parents[1] / "examples" / "stairs" / "stairs.lark"


def _save(tmp_path: Path, exts=(), name="m.safetensors") -> tuple[Path, object]:
    torch.manual_seed(0)
    lang = load_language(exts)
    model = build_model("tiny", lang.tokenizer("native"))
    with torch.no_grad():  # distinct rows, so that a wrong remap cannot pass
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    path = save_checkpoint(tmp_path / name, model, lang, "native", step=7, train_args={"lr": 0.1})
    return path, model


def test_round_trip(tmp_path):
    path, model = _save(tmp_path)
    ck = load_checkpoint(path)
    assert ck.info["step"] == 7 and ck.info["train_args"] == {"lr": 0.1} and not ck.remapped
    assert ck.language.hash == load_language().hash
    for k, v in model.state_dict().items():
        assert torch.equal(v, ck.model.state_dict()[k]), k
    meta = read_metadata(path)
    assert meta["language"]["fragments"][0]["text"] == load_language().fragments[0].text
    assert meta["vocabulary"]["slots"][5]["name"] == "make_wall.a_x"
    assert meta["parameters"]["total"] == sum(p.numel() for p in model.parameters())
    voxels = VoxelBatch(torch.tensor([[0, 1, 2, 3], [0, 2, 2, 3]]), torch.rand(2, 3), 1)
    tokens, slots = torch.tensor([[1, 2, 5]]), torch.tensor([[1, 2, 4]])
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(voxels, tokens, slots), ck.model(voxels, tokens, slots))


def test_a_corrupted_file_is_refused(tmp_path):
    path, _ = _save(tmp_path)
    data = bytearray(path.read_bytes())
    data[-100] ^= 0xFF  # a weight byte
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(bad)
    short = tmp_path / "short.safetensors"
    short.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(CheckpointError, match=r"short\.safetensors"):
        load_checkpoint(short)
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_checkpoint(tmp_path / "junk.safetensors")


def test_another_profile_is_refused(tmp_path):
    path, _ = _save(tmp_path)
    with pytest.raises(CheckpointError, match="native tokenizer profile, not ase"):
        load_checkpoint(path, profile="ase")


def test_loading_into_an_extended_language_keeps_every_old_row(tmp_path):
    path, model = _save(tmp_path)
    old = vocabulary_tables(load_language().tokenizer("native"))
    lang = load_language([str(STAIRS)])
    new = vocabulary_tables(lang.tokenizer("native"))
    assert new["tokens"].index("value:0") == old["tokens"].index("value:0") + 1  # value ids shifted
    ck = load_checkpoint(path, lang)
    assert ck.remapped and ck.language is lang
    sd_old, sd_new = model.state_dict(), ck.model.state_dict()
    for key in ("decoder.token_embedding.weight", "decoder.head.4.weight", "decoder.head.4.bias"):
        for i, name in enumerate(old["tokens"]):
            assert torch.equal(sd_new[key][new["tokens"].index(name)], sd_old[key][i]), (key, name)
    slot_names = [s["name"] for s in new["slots"]]
    for i, s in enumerate(old["slots"]):
        j = slot_names.index(s["name"])
        assert torch.equal(sd_new["decoder.slot_embedding.weight"][j], sd_old["decoder.slot_embedding.weight"][i])
    # A new command token starts at the mean of the old command tokens.
    cmds = [i for i, t in enumerate(old["tokens"]) if t.startswith("cmd:")]
    mean = sd_old["decoder.token_embedding.weight"][cmds].mean(0)
    assert torch.allclose(sd_new["decoder.token_embedding.weight"][new["tokens"].index("cmd:make_stairs")], mean)
    # A new slot starts at the mean of the old slots of its parameter name and type (position_x:
    # the doors', windows' and boxes'), else of its type (angle_z: the boxes' yaw), else of its kind.
    emb_old, emb_new = sd_old["decoder.slot_embedding.weight"], sd_new["decoder.slot_embedding.weight"]
    old_names = [s["name"] for s in old["slots"]]

    def started(name: str) -> torch.Tensor:
        return emb_new[slot_names.index(name)]

    like = [old_names.index(f"{c}.position_x") for c in ("make_door", "make_window", "make_bbox")]
    assert torch.allclose(started("make_stairs.position_x"), emb_old[like].mean(0))
    assert torch.allclose(started("make_stairs.angle_z"), emb_old[old_names.index("make_bbox.angle_z")])
    new_fields = [s["name"] for s in new["slots"] if s["name"].startswith("make_stairs.")]
    assert len(new_fields) == 8
    starts = torch.stack([started(n) for n in new_fields])
    assert len({tuple(r.tolist()) for r in starts}) >= 6  # not one mean for all of them
    # Everything else is unchanged.
    for k, v in sd_old.items():
        if "embedding" not in k and "head.4" not in k:
            assert torch.equal(v, sd_new[k]), k


def test_a_removed_command_is_refused(tmp_path):
    path, _ = _save(tmp_path, exts=["pillar"])
    with pytest.raises(CheckpointError, match="command make_pillar was removed"):
        load_checkpoint(path, load_language())


def test_a_changed_range_is_refused(tmp_path):
    path, _ = _save(tmp_path)
    base = load_language()
    narrow = Fragment("narrow.lark", '%override length: real{"m", "0.0", "12.8", "0.02"}\n', "narrow")
    lang = build_language([*base.fragments, narrow], ("narrow",))
    with pytest.raises(CheckpointError, match=r"make_wall\.height changed: real \[0\.0, 25\.6\]"):
        load_checkpoint(path, lang)
