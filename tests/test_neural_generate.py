"""Generation through ``SceneScriptModel.generate`` and ``Predictor``: origin-aware masks, prefix
completion, and beam search with the reordered KV cache (on an untrained tiny model)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from sslang import load_language  # noqa: E402
from sslang.automaton import build_automaton  # noqa: E402
from sslang.decoding import Sampling  # noqa: E402
from sslang.neural.inference import Predictor, voxel_batch  # noqa: E402
from sslang.neural.model import build_model  # noqa: E402
from sslang.neural.quantize import quantize_int8  # noqa: E402
from sslang.voxels import voxelize  # noqa: E402

WALLS = """\
make_wall, id=0, a_x=10.0, a_y=20.0, a_z=0.0, b_x=14.0, b_y=20.0, b_z=0.0, height=2.5, thickness=0.0
make_wall, id=1, a_x=14.0, a_y=20.0, a_z=0.0, b_x=14.0, b_y=23.0, b_z=0.0, height=2.5, thickness=0.0
"""


@pytest.fixture(scope="module")
def lang():
    return load_language()


@pytest.fixture(scope="module")
def model(lang):
    torch.manual_seed(0)
    return build_model("tiny", lang.tokenizer("native")).eval()


@pytest.fixture(scope="module")
def restless(lang):
    """An untrained model that never stops before the grammar makes it: long, busy sequences."""
    torch.manual_seed(0)
    m = build_model("tiny", lang.tokenizer("native")).eval()
    m.decoder.head[-1].bias.data[lang.tokenizer("native").stop] = -1e4
    return m


def _clouds(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    return [rng.uniform([10.0, 20.0, 0.0], [14.0 + i, 23.0, 2.5], size=(400, 3)) for i in range(n)]


def test_beam_search_with_the_cache_equals_recomputing_the_prefix(lang, restless):
    model = restless
    auto = build_automaton(lang, "native")
    voxels = [voxelize(c) for c in _clouds(2)]
    batch = voxel_batch(voxels)
    origins = [v.origin for v in voxels]
    cached = model.generate(batch, auto, max_length=60, beam=3, origins=origins)
    full = model.generate(batch, auto, max_length=60, beam=3, origins=origins, use_cache=False)
    for a, b in zip(cached.tokens, full.tokens, strict=True):
        assert a.tolist() == b.tolist()
        assert auto.accepts(a, 60) and len(a) > 40
    np.testing.assert_allclose(cached.logprob, full.logprob, rtol=1e-4, atol=1e-4)
    for lp, toks in zip(cached.logprob, cached.token_logprobs, strict=True):
        assert lp == pytest.approx(float(toks.astype(np.float64).sum()), abs=1e-3)
    # The beams were really reordered: a different sequence than greedy decoding's.
    greedy = model.generate(batch, auto, max_length=60, origins=origins)
    assert any(a.tolist() != b.tolist() for a, b in zip(cached.tokens, greedy.tokens, strict=True))


def test_prefix_completion_keeps_the_walls_and_stays_in_the_grammar(lang, model):
    walls = lang.read(WALLS)
    predictor = Predictor(model, lang)
    assert len(predictor.predict(_clouds(1), max_tokens=80)[0].scene) < 2  # alone, it writes (almost) nothing
    for beam in (1, 2):
        preds = predictor.predict(_clouds(2), prefix=walls, max_tokens=80, beam=beam)
        for p in preds:
            assert p.prefix_entities == 2
            assert predictor.automaton.accepts(p.tokens, 80)
            kept = p.scene.of("make_wall")[:2]
            for got, want in zip(kept, walls.of("make_wall"), strict=True):
                for key in ("a_x", "a_y", "b_x", "b_y", "height"):
                    assert abs(got[key] - want[key]) <= 0.026, (key, got[key], want[key])
            lang.read(p.scene.write())  # shifted back to world coordinates, still inside every range


def test_the_mask_follows_the_origin(lang, restless):
    # A cloud near the top of the declared x range ([-50, 50] m), and a model that never stops early
    # and samples hot: its coordinates are all over the place, yet every one must stay inside the
    # range once shifted back (the mask knows the origin), so the written scene reads back.
    auto = build_automaton(lang, "native")
    v = voxelize(np.random.default_rng(1).uniform([45.05, 0.0, 0.0], [48.0, 3.0, 2.5], size=(300, 3)))
    for seed in range(3):
        out = restless.generate(
            voxel_batch([v]), auto, max_length=120, origins=[v.origin], sampling=Sampling(temperature=3.0), seed=seed
        )
        assert out.origins[0] == pytest.approx(tuple(v.origin))
        assert len(out.scenes[0]) > 5
        lang.read(out.scenes[0].write())


@torch.no_grad()
def test_finished_scenes_leave_the_batch_and_change_nothing(lang, restless):
    from sslang.decoding import decode

    auto = build_automaton(lang, "native")
    voxels = [voxelize(c) for c in _clouds(4)]
    memory, mask = restless.encode(voxel_batch(voxels))
    rows_seen: list[int] = []
    inner = restless.step_function(memory, mask)

    def step(tokens, slots, cache):
        rows_seen.append(tokens.shape[0])
        return inner(tokens, slots, cache)

    kw = {"max_length": [24, 48, 80, 120], "origin": [tuple(v.origin) for v in voxels], "check_every": 8}
    compacted = decode(step, auto, 4, compact=True, **kw)
    plain = decode(restless.step_function(memory, mask), auto, 4, **kw)
    assert rows_seen[0] == 4 and rows_seen[-1] == 1 and sorted(rows_seen, reverse=True) == rows_seen
    for a, b in zip(compacted.tokens, plain.tokens, strict=True):
        assert a.tolist() == b.tolist()
    lengths = [len(t) for t in plain.tokens]  # the restless model runs to near each cap
    assert sorted(lengths) == lengths and all(c - 12 < n <= c for n, c in zip(lengths, kw["max_length"], strict=True))
    for a, b in zip(compacted.token_logprobs, plain.token_logprobs, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_compaction_cuts_a_plain_tensor_cache_to_the_open_rows(lang):
    """A step function whose cache is a tensor of row identities: after compaction each row must still
    see its own identity, or its scores (and tokens) would be another row's."""
    from sslang.decoding import decode

    auto = build_automaton(lang, "native")
    v = auto.vocab_size

    def step(tokens, slots, cache):
        ids = torch.arange(tokens.shape[0]) if cache is None else cache
        g = [torch.Generator().manual_seed(int(i) * 1000 + tokens.shape[1]) for i in ids]
        return torch.stack([torch.randn(v, generator=x) for x in g]), ids

    kw = {"max_length": [20, 40, 60], "sampling": Sampling(temperature=1.0), "seed": 2, "check_every": 4}
    a, b = decode(step, auto, 3, compact=True, **kw), decode(step, auto, 3, **kw)
    assert [t.tolist() for t in a.tokens] == [t.tolist() for t in b.tokens]


@pytest.mark.parametrize("sampling", [Sampling(temperature=0.0), Sampling(temperature=1.0)])
def test_continuous_batching_gives_each_cloud_what_it_decodes_alone(lang, model, sampling):
    # The RowCache pads memories to the widest scene and keeps each row at its own position; a
    # cloud's result is still the one it gets alone (batch 1, decode's KV cache), sample included.
    p = Predictor(model, lang)
    clouds = _clouds(7)
    alone = [p.predict([c], sampling=sampling, max_tokens=80, seed=5 + k)[0] for k, c in enumerate(clouds)]
    streamed = p.predict(clouds, sampling=sampling, max_tokens=80, seed=5, batch_size=3)  # continuous
    if not sampling.greedy:  # rows end at different steps, and are refilled at different steps
        assert len({len(a.tokens) for a in alone}) > 1
    for a, b in zip(alone, streamed, strict=True):
        assert a.tokens.tolist() == b.tokens.tolist()
        np.testing.assert_allclose(a.token_logprobs, b.token_logprobs, atol=1e-4)
        assert a.scene == b.scene and a.origin.tolist() == b.origin.tolist() and a.voxels == b.voxels
    if sampling.greedy:  # and fixed batches of 3 (a sample's draw depends on the batching)
        fixed = p.predict(clouds, sampling=sampling, max_tokens=80, batch_size=3, continuous=False)
        assert [f.tokens.tolist() for f in fixed] == [a.tokens.tolist() for a in alone]
        assert [f.scene for f in fixed] == [a.scene for a in alone]


def test_int8_weights_write_the_same_scene_drafted_batched_or_alone(lang, restless):
    # an int8 row's product must not depend on the rows beside it (see sslang.neural.quantize)
    import copy

    int8 = copy.deepcopy(restless)
    quantize_int8(int8.decoder)
    auto = build_automaton(lang, "native")
    voxels = [voxelize(c) for c in _clouds(2)]
    alone = [int8.generate(voxel_batch([v]), auto, max_length=70, origins=[v.origin], draft=0) for v in voxels]
    for v, a in zip(voxels, alone, strict=True):
        drafted = int8.generate(voxel_batch([v]), auto, max_length=70, origins=[v.origin])
        assert drafted.tokens[0].tolist() == a.tokens[0].tolist() and drafted.model_calls < a.model_calls
    both = int8.generate(voxel_batch(voxels), auto, max_length=70, origins=[v.origin for v in voxels])
    assert [t.tolist() for t in both.tokens] == [a.tokens[0].tolist() for a in alone]


@pytest.mark.parametrize("sampling", [Sampling(temperature=0.0), Sampling(temperature=1.0, top_p=0.9)])
@pytest.mark.parametrize("use_cache", [True, False])
def test_drafted_generation_writes_what_plain_generation_writes(lang, restless, sampling, use_cache):
    # The KV cache is rewound past each rejected draft: a stale key would change later logits.
    auto = build_automaton(lang, "native")
    for cloud, cap in zip(_clouds(2), (50, 90), strict=True):
        v = voxelize(cloud)
        kw = dict(max_length=cap, origins=[v.origin], sampling=sampling, seed=4, use_cache=use_cache)
        plain = restless.generate(voxel_batch([v]), auto, draft=0, **kw)
        out = restless.generate(voxel_batch([v]), auto, **kw)  # the default draft
        assert out.tokens[0].tolist() == plain.tokens[0].tolist()
        np.testing.assert_allclose(out.token_logprobs[0], plain.token_logprobs[0], atol=1e-4)
        assert out.model_calls < plain.model_calls


@torch.no_grad()
def test_drafts_in_a_batch_rewind_every_row_and_survive_compaction(lang, restless):
    from sslang.decoding import decode

    auto = build_automaton(lang, "native")
    voxels = [voxelize(c) for c in _clouds(3)]
    memory, mask = restless.encode(voxel_batch(voxels))
    kw = {"max_length": [30, 60, 90], "origin": [tuple(v.origin) for v in voxels]}
    plain = decode(restless.step_function(memory, mask), auto, 3, **kw)
    out = decode(restless.step_function(memory, mask), auto, 3, draft=4, compact=True, **kw)
    for a, b in zip(out.tokens, plain.tokens, strict=True):
        assert a.tolist() == b.tolist()
    for a, b in zip(out.token_logprobs, plain.token_logprobs, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_the_cached_step_rewinds_and_refuses_to_rewind_forward(lang, model):
    voxels = voxel_batch([voxelize(_clouds(1)[0])])
    memory, mask = model.encode(voxels)
    step = model.step_function(memory, mask)
    tokens = torch.tensor([[1, 2, 5, 900, 901, 902]])
    slots = torch.tensor([[1, 2, 4, 5, 6, 7]])
    with torch.no_grad():
        full, cache = step.verify(tokens, slots, None, 6)
        cache = step.rewind(cache, 3)
        again, cache = step.verify(tokens, slots, cache, 3)
    torch.testing.assert_close(again, full[:, 3:], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="cannot rewind a cache of 6 positions to 7"):
        step.rewind(cache, 7)
