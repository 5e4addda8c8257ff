"""The decoder's KV cache: cached steps equal the full sequence, and greedy decoding agrees."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from sslang import load_language  # noqa: E402
from sslang.automaton import build_automaton  # noqa: E402
from sslang.decoding import decode  # noqa: E402
from sslang.neural.decoder import Decoder, _layer_norm, _linear  # noqa: E402
from sslang.neural.model import PRESETS, VoxelBatch, build_model  # noqa: E402


def test_cached_steps_equal_full_sequence():
    torch.manual_seed(0)
    dec = Decoder(vocab_size=50, n_slots=9, d_model=32, n_layers=3, n_heads=4, max_length=64).eval()
    mem = torch.randn(3, 11, 32)
    mask = torch.ones(3, 11, dtype=torch.bool)
    mask[1, 6:] = False  # a shorter scene
    tok = torch.randint(0, 50, (3, 20))
    slot = torch.randint(0, 9, (3, 20))
    with torch.no_grad():
        full = dec(tok, slot, mem, mask)
        cache = dec.new_cache(mem, mask)
        pieces = []
        t = 0
        for n in (1, 1, 3, 1, 5, 1, 1, 7):  # one position at a time, and runs of forced tokens
            pieces.append(dec.step(tok[:, t : t + n], slot[:, t : t + n], cache))
            t += n
    assert t == 20 and cache.length == 20
    assert torch.allclose(torch.cat(pieces, 1), full, atol=1e-5)
    # Padded memory tokens are ignored: changing them changes nothing.
    mem2 = mem.clone()
    mem2[1, 6:] = 100.0
    with torch.no_grad():
        assert torch.allclose(dec(tok, slot, mem2, mask), full, atol=1e-5)


def test_greedy_decoding_with_and_without_cache_is_identical():
    torch.manual_seed(1)
    lang = load_language()
    model = build_model(PRESETS["tiny"], lang.tokenizer("native")).eval()
    coords = torch.tensor([[b, x, y, 0] for b in range(4) for x in range(3 + b) for y in range(3)])
    voxels = VoxelBatch(coords, torch.rand(len(coords), 3), 4)
    auto = build_automaton(lang, "native")
    with torch.no_grad():
        memory, mask = model.encode(voxels)
        a = decode(model.step_function(memory, mask, use_cache=True), auto, 4, max_length=120)
        b = decode(model.step_function(memory, mask, use_cache=False), auto, 4, max_length=120)
    assert [t.tolist() for t in a.tokens] == [t.tolist() for t in b.tokens]
    assert all(len(t) > 2 for t in a.tokens)  # something was decoded, not just START STOP
    for s in a.scenes:  # grammar-constrained: every scene reads back
        assert lang.read(s.write()) == s


def test_cache_buffers_grow_and_reorder_without_changing_the_logits():
    # Past the first buffer (64 positions) and its doubling, then rows reordered and dropped (beam
    # search, compaction): every step still equals the full sequence of the rows it holds.
    torch.manual_seed(2)
    dec = Decoder(vocab_size=30, n_slots=5, d_model=16, n_layers=2, n_heads=2, max_length=400).eval()
    mem = torch.randn(3, 7, 16)
    mask = torch.ones(3, 7, dtype=torch.bool)
    mask[2, 4:] = False
    tok = torch.randint(0, 30, (3, 300))
    slot = torch.randint(0, 5, (3, 300))
    with torch.no_grad():
        full = dec(tok, slot, mem, mask)
        cache = dec.new_cache(mem, mask)
        got = torch.cat([dec.step(tok[:, t : t + 1], slot[:, t : t + 1], cache) for t in range(150)], 1)
        assert torch.allclose(got, full[:, :150], atol=1e-5)
        assert cache.buffers[0][0].shape[2] >= 150 and cache.self_kv[0][0].shape[2] == 150
        rows = torch.tensor([2, 0])  # row 1 finished; the others swap places
        cache.reorder(rows)
        rest = torch.cat([dec.step(tok[rows, t : t + 1], slot[rows, t : t + 1], cache) for t in range(150, 300)], 1)
    assert torch.allclose(rest, dec(tok[rows], slot[rows], mem[rows], mask[rows])[:, 150:], atol=1e-5)


def test_row_cache_rows_at_their_own_positions_equal_each_sequence_alone():
    # Continuous batching: rows start at different steps, a finished row is refilled with a new
    # scene (another memory size) and later dropped; each row's logits are its sequence's own.
    torch.manual_seed(3)
    dec = Decoder(vocab_size=30, n_slots=5, d_model=16, n_layers=2, n_heads=2, max_length=200).eval()
    mems = [torch.randn(m, 16) for m in (5, 9, 3, 7)]
    seqs = [torch.randint(0, 30, (n,)) for n in (90, 40, 70, 20)]
    slots = [torch.randint(0, 5, (len(s),)) for s in seqs]
    want = [
        dec(s[None], sl[None], m[None], torch.ones(1, len(m), dtype=torch.bool))[0]
        for s, sl, m in zip(seqs, slots, mems, strict=True)
    ]
    cache = dec.new_row_cache(2)
    where = {0: 0, 1: 1}  # row -> sequence
    pos = {0: 0, 1: 0}
    dec.admit(cache, 0, mems[0])
    got = {i: [] for i in range(4)}
    with torch.no_grad():
        dec.admit(cache, 1, mems[1])
        queue = [2, 3]
        while where:
            rows = sorted(where)
            tok = torch.stack([seqs[where[r]][pos[r]] for r in rows])
            sl = torch.stack([slots[where[r]][pos[r]] for r in rows])
            out = dec.step_rows(tok, sl, cache)
            for j, r in enumerate(rows):
                got[where[r]].append(out[j])
                pos[r] += 1
            done = [r for r in rows if pos[r] == len(seqs[where[r]])]
            for r in done:
                if queue:
                    where[r], pos[r] = queue.pop(0), 0
                    dec.admit(cache, r, mems[where[r]])
                else:
                    del where[r]
            if done and not queue and len(where) < len(rows):
                keep = [r for r in rows if r in where]
                cache.keep(torch.tensor([rows.index(r) for r in keep], dtype=torch.long))
                where = {i: where[r] for i, r in enumerate(keep)}
                pos = {i: pos[r] for i, r in enumerate(keep)}
    for i in range(4):
        assert torch.allclose(torch.stack(got[i]), want[i], atol=1e-5), i


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_the_value_table_gives_every_real_field_of_every_extension_its_number(profile):
    from sslang import available_extensions
    from sslang.neural.decoder import value_table

    tok = load_language(tuple(available_extensions())).tokenizer(profile)
    table = value_table(tok)
    seen = set()
    for fields in tok.fields.values():
        for f in fields:
            first, size, lo, step, block = table[f.slot].tolist()
            if f.kind != "real":
                assert block == -1
                continue
            t = f.param.type
            assert (first, size, lo, step) == (f.first_token, f.size, t.min, t.resolution)
            assert block == ("xyz".index(t.axis) if t.axis else 3)
            seen.add(block)
    assert seen == {0, 1, 2, 3}
    assert table[tok.stop_slot, 4] == -1


def _value_decoder(seed: int = 0):
    from sslang.neural.decoder import value_table

    tok = load_language().tokenizer("native")
    torch.manual_seed(seed)
    dec = Decoder(tok.vocab_size, tok.n_slots, 32, 2, 4, 64, values=value_table(tok), fourier_bands=4).eval()
    return tok, dec


def test_value_features_are_the_fourier_features_of_each_tokens_number_on_its_axis():
    from sslang.neural.encoder import fourier_features

    tok, dec = _value_decoder()
    f = {(c, x.key): x for c, fs in tok.fields.items() for x in fs}
    py, width = f["make_door", "position_y"], f["make_door", "width"]
    # position_y = -50 + 1203 * 0.05 = 10.15 m; width = 0 + 45 * 0.02 = 0.9 m; then a command token.
    tokens = torch.tensor([py.first_token + 1203, width.first_token + 45, tok.stop])
    slots = torch.tensor([py.slot, width.slot, tok.stop_slot])
    got = dec.value_features(tokens, slots).view(3, 4, 9)
    want = fourier_features(torch.tensor([[10.15 / 25.6], [0.9 / 25.6]]), 4)
    assert torch.allclose(got[0, 1], want[0], atol=1e-5) and torch.allclose(got[1, 3], want[1], atol=1e-5)
    assert got[0, [0, 2, 3]].abs().sum() == 0 and got[1, :3].abs().sum() == 0  # only on its own axis
    assert got[2].abs().sum() == 0  # no number: nothing added
    # A token outside its field's values (a slot shown a command token) adds nothing either.
    assert dec.value_features(torch.tensor([tok.stop]), torch.tensor([py.slot])).abs().sum() == 0


def test_value_features_start_at_zero_and_keep_the_cache_exact_once_trained():
    tok, dec = _value_decoder()
    plain = Decoder(tok.vocab_size, tok.n_slots, 32, 2, 4, 64).eval()
    missing, unexpected = dec.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and sorted(missing) == ["value_projection.bias", "value_projection.weight"]
    mem, mask = torch.randn(2, 7, 32), torch.ones(2, 7, dtype=torch.bool)
    tok_ids = torch.randint(0, tok.vocab_size, (2, 12))
    slots = torch.randint(0, tok.n_slots, (2, 12))
    with torch.no_grad():
        assert torch.equal(dec(tok_ids, slots, mem, mask), plain(tok_ids, slots, mem, mask))
        torch.nn.init.normal_(dec.value_projection.weight)  # as after training
        full = dec(tok_ids, slots, mem, mask)
        assert not torch.allclose(full, plain(tok_ids, slots, mem, mask))
        cache = dec.new_cache(mem, mask)
        steps = torch.cat([dec.step(tok_ids[:, i : i + 1], slots[:, i : i + 1], cache) for i in range(12)], 1)
        rows = dec.new_row_cache(2)
        for r in range(2):
            dec.admit(rows, r, mem[r])
        per_row = torch.stack([dec.step_rows(tok_ids[:, i], slots[:, i], rows) for i in range(12)], 1)
    assert torch.allclose(steps, full, atol=1e-5) and torch.allclose(per_row, full, atol=1e-5)


def _moment_memory(b: int, m: int, d: int) -> torch.Tensor:
    p = torch.rand(b, m, 3) * torch.tensor([6.0, 4.0, 3.0])
    return torch.cat([torch.randn(b, m, d), p, p * p, p[..., :1] * p[..., 1:2]], -1)


def test_moment_features_are_the_weighted_centroid_spread_and_correlation():
    from sslang.neural.decoder import moment_features

    torch.manual_seed(3)
    p, w = torch.rand(50, 3) * 4, torch.softmax(torch.randn(50), 0)  # an attention's weights
    m = (w[:, None] * torch.cat([p, p * p, p[:, :1] * p[:, 1:2]], 1)).sum(0)
    mean = (w[:, None] * p).sum(0)
    var = (w[:, None] * (p - mean) ** 2).sum(0)
    cov = (w * (p[:, 0] - mean[0]) * (p[:, 1] - mean[1])).sum()
    got = moment_features(m)
    assert torch.allclose(got[:3], mean / 10, atol=1e-5)
    assert torch.allclose(got[3:6], var.sqrt(), atol=1e-3) and torch.allclose(got[6], var[:2].sum().sqrt(), atol=1e-3)
    assert torch.allclose(got[7], cov / var[:2].sqrt().prod(), atol=1e-3)


def test_position_moments_start_at_zero_and_keep_the_cache_exact_once_trained():
    torch.manual_seed(5)
    dec = Decoder(40, 6, 32, 2, 4, 64, position_moments=True).eval()
    plain = Decoder(40, 6, 32, 2, 4, 64).eval()
    missing, unexpected = dec.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and sorted(missing) == [
        f"layers.{i}.cross_attn.readout.{w}" for i in (0, 1) for w in ("bias", "weight")
    ]
    mem, mask = _moment_memory(2, 9, 32), torch.ones(2, 9, dtype=torch.bool)
    mask[1, 6:] = False  # padding: its moments must not count
    tok_ids, slots = torch.randint(0, 40, (2, 12)), torch.randint(0, 6, (2, 12))
    with torch.no_grad():
        assert torch.allclose(dec(tok_ids, slots, mem, mask), plain(tok_ids, slots, mem[..., :32], mask), atol=1e-6)
        for layer in dec.layers:
            torch.nn.init.normal_(layer.cross_attn.readout.weight)  # as after training
        full = dec(tok_ids, slots, mem, mask)
        assert not torch.allclose(full, plain(tok_ids, slots, mem[..., :32], mask), atol=1e-3)
        moved = mem.clone()
        moved[1, 6:, 32:] += 100.0  # the padded tokens' positions change nothing
        assert torch.allclose(dec(tok_ids, slots, moved, mask), full, atol=1e-5)
        cache = dec.new_cache(mem, mask)
        steps = torch.cat([dec.step(tok_ids[:, i : i + 1], slots[:, i : i + 1], cache) for i in range(12)], 1)
        rows = dec.new_row_cache(2)
        for r in range(2):
            dec.admit(rows, r, mem[r][mask[r]])
        per_row = torch.stack([dec.step_rows(tok_ids[:, i], slots[:, i], rows) for i in range(12)], 1)
    assert torch.allclose(steps, full, atol=1e-5) and torch.allclose(per_row, full, atol=1e-5)


def test_layers_called_as_functions_keep_dropout_in_training_and_contiguous_memory():
    # The decoder calls its linear layers and norms as functions (a decode step is mostly call
    # overhead at the shipped size): dropout must still act in training and only there, and the
    # memory keys and values, computed once per scene, are contiguous (attention over strided
    # views took twice as long a step).
    torch.manual_seed(0)
    dec = Decoder(vocab_size=20, n_slots=6, d_model=16, n_layers=2, n_heads=2, max_length=16, dropout=0.5)
    mem, mask = torch.randn(2, 5, 16), torch.ones(2, 5, dtype=torch.bool)
    tok, slot = torch.randint(0, 20, (2, 7)), torch.randint(0, 6, (2, 7))
    dec.train()
    assert not torch.equal(dec(tok, slot, mem, mask), dec(tok, slot, mem, mask))
    dec.eval()
    assert torch.equal(dec(tok, slot, mem, mask), dec(tok, slot, mem, mask))
    layer = dec.layers[0]
    ref = layer.mlp(layer.norm3(mem))  # the modules themselves
    up, act, down = layer.mlp
    assert torch.allclose(_linear(down, act(_linear(up, _layer_norm(layer.norm3, mem)))), ref, atol=1e-6)
    cache = dec.new_cache(mem, mask)
    assert all(k.is_contiguous() and v.is_contiguous() for k, v in cache.memory_kv)
