"""The decoder's KV cache: cached steps equal the full sequence, and greedy decoding agrees."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from sslang import load_language  # noqa: E402
from sslang.automaton import build_automaton  # noqa: E402
from sslang.decoding import decode  # noqa: E402
from sslang.neural.decoder import Decoder  # noqa: E402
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
