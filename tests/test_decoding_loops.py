"""Decoding for real model loops: origins, bad logits at the step, prefixes, beam search, the Hugging
Face adapter, and property tests that prefix completion and beam search stay inside the grammar."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

from strategies import scenes  # noqa: E402

from sslang import Scene, load_language  # noqa: E402
from sslang.automaton import Automaton, DecodeError, build_automaton  # noqa: E402
from sslang.decoding import GREEDY, Sampling, beam_search, decode, filter_logits  # noqa: E402
from sslang.hf import SceneLogitsProcessor  # noqa: E402

FULL = load_language(("prim", "curved_wall", "wall_prim", "door_state", "pillar"))


class Bigram:
    """Logits from the last token, its slot and the position: a deterministic stand-in model whose
    cache is the [B, t] tokens it has seen (so a wrong reorder of the cache is caught)."""

    def __init__(self, vocab: int, seed: int = 0, scale: float = 3.0, bias: dict[int, float] | None = None):
        g = torch.Generator().manual_seed(seed)
        self.by_token = torch.randn(vocab, vocab, generator=g) * scale
        self.by_position = torch.randn(4096, vocab, generator=g)
        self.bias = torch.zeros(vocab)
        for k, v in (bias or {}).items():
            self.bias[k] = v
        self.calls = 0

    def logits(self, tokens, slots):
        t = tokens.shape[1]
        return self.by_token[tokens[:, -1]] + self.by_position[t] + slots[:, -1:].float() * 0.01 + self.bias

    def __call__(self, tokens, slots, cache):
        if cache is not None:  # what it saw is a prefix of what it is shown now, row by row
            assert torch.equal(cache, tokens[:, : cache.shape[1]])
        self.calls += 1
        return self.logits(tokens, slots), tokens.clone()


def read_back(auto: Automaton, out, caps) -> None:
    """Every decoded sequence is accepted within its cap and its scene is read back by the reader."""
    for i, seq in enumerate(out.tokens):
        assert auto.accepts(seq, int(np.broadcast_to(caps, (len(out.tokens),))[i]))
        scene = out.scenes[i]
        assert auto.language.read(scene.write()) == scene
        assert len(out.entity_logprobs[i]) == len(scene)


# -- origins --------------------------------------------------------------------------------------


@pytest.mark.parametrize("profile", ["native", "ase"])
@pytest.mark.parametrize("side", ["high", "low"])
def test_decoded_scenes_with_an_origin_are_read_back(profile: str, side: str) -> None:
    """Regression: with origin (0.05, 0, 0) the mask allowed a native position_x of 50.05."""
    auto = build_automaton(FULL, profile)
    lo, hi = auto.axis_fields[0].first_token, auto.axis_fields[0].first_token + auto.axis_fields[0].size
    ids = range(hi - 30, hi) if side == "high" else range(lo, lo + 30)  # the edges of the coordinate tokens
    step = Bigram(auto.vocab_size, seed=1, scale=0.5, bias={k: 12.0 for k in ids} | {auto.tokenizer.part: 6.0})
    origins = [(0.05, 0.0, 0.0), (-0.05, 0.5, -1.0), (40.0, -60.0, 1.0), (30.0, 20.0, -49.0)]
    out = decode(step, auto, 4, max_length=160, origin=origins, sampling=Sampling(1.0), seed=2)
    read_back(auto, out, 160)
    assert out.origins == origins
    assert sum(len(s) for s in out.scenes) >= 8


# -- bad logits -----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["all -inf", "nan allowed", "+inf disallowed", "+inf allowed"])
@pytest.mark.parametrize("sampling", [GREEDY, Sampling(top_p=0.9)], ids=["greedy", "top-p"])
def test_bad_logits_raise_at_the_step(kind: str, sampling: Sampling) -> None:
    """Regression: such a row emitted an illegal token and failed only after the loop."""
    auto = build_automaton(FULL, "native")
    tok = auto.tokenizer
    inner = Bigram(auto.vocab_size)

    def step(tokens, slots, cache):
        logits, cache = inner(tokens, slots, cache)
        if inner.calls == 3:
            allowed = torch.from_numpy(mask_of(auto, tokens[1].tolist(), 100))
            if kind == "all -inf":
                logits[1, allowed] = float("-inf")
            elif kind == "nan allowed":
                logits[1, int(allowed.nonzero()[0, 0])] = float("nan")
            elif kind == "+inf disallowed":
                logits[1, int((~allowed).nonzero()[-1, 0])] = float("inf")
            else:
                logits[1, int(allowed.nonzero()[0, 0])] = float("inf")
        return logits, cache

    with pytest.raises(DecodeError, match=r"step \d+: row 1 \(state \d+: .*\): .*; the grammar allows"):
        decode(step, auto, 3, max_length=100, sampling=sampling, prefix=[tok.start, tok.part])
    assert inner.calls == 3  # raised at that step, before its token was consumed


def mask_of(auto: Automaton, tokens: list[int], cap: int) -> np.ndarray:
    return auto.start(1, cap, backend="numpy", prefix=tokens).mask()[0]


def test_beam_search_raises_on_bad_logits_too() -> None:
    auto = build_automaton(FULL, "ase")
    inner = Bigram(auto.vocab_size)

    def step(tokens, slots, cache):
        logits, cache = inner(tokens, slots, cache)
        if inner.calls == 2:
            logits[4] = float("nan")
        return logits, cache

    with pytest.raises(DecodeError, match=r"row 4 .*logit NaN"):
        decode(step, auto, 2, max_length=60, beam=3)


# -- prefixes -------------------------------------------------------------------------------------


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_known_walls_condition_the_rest(profile: str) -> None:
    """Given a scene's walls, the decoder predicts the rest after them."""
    auto = build_automaton(FULL, profile)
    tok = auto.tokenizer
    room = FULL.read((_examples() / "apartment.ssl").read_text(encoding="utf-8"))
    walls = Scene([e for e in room.entities if e.decl.name == "make_wall"], FULL)
    origin = tok.default_origin(room) if profile == "ase" else (0.05, 0.0, 0.0)
    given_tokens = auto.prefix_tokens(walls, origin)
    # A model that wants doors, windows and boxes after the walls.
    bias = {tok.part: 4.0, tok.stop: -4.0} | {
        tok.command_token[c]: 8.0 for c in ("make_door", "make_window", "make_bbox")
    }
    step = Bigram(auto.vocab_size, seed=4, bias=bias)
    cap = len(given_tokens) + 120
    out = decode(step, auto, 3, max_length=cap, prefix=walls, origin=origin, sampling=Sampling(1.0), seed=5)
    read_back(auto, out, cap)
    for seq, scene, k, lp in zip(out.tokens, out.scenes, out.prefix_entities, out.token_logprobs, strict=True):
        assert seq[: len(given_tokens)].tolist() == given_tokens
        assert (lp[: len(given_tokens)] == 0).all()
        assert k == len(walls)
        assert [e.decl.name for e in scene.entities[:k]] == ["make_wall"] * k
    pairs = zip(out.scenes, out.prefix_entities, strict=True)
    assert any(e.decl.name != "make_wall" for sc, k in pairs for e in sc.entities[k:])
    if profile == "native":  # the walls come back as they were (to the tokenizer's resolution)
        back = [tuple(e.values) for e in out.scenes[0].entities[: len(walls)]]
        assert back == [tuple(e.values) for e in walls.entities]


def _examples():
    from pathlib import Path

    return Path(__file__).resolve().parents[1] / "examples"


def test_a_prefix_may_end_inside_an_entity_and_per_row() -> None:
    auto = build_automaton(FULL, "native")
    tok = auto.tokenizer
    mid = [tok.start, tok.part, tok.command_token["make_wall"], tok.value_offset + 1000]
    done = [tok.start, tok.stop]
    step = Bigram(auto.vocab_size, seed=6)
    out = decode(step, auto, 3, max_length=[60, 60, 90], prefix=[mid, done, None], sampling=Sampling(1.0), seed=1)
    read_back(auto, out, [60, 60, 90])
    assert out.tokens[0][:4].tolist() == mid and out.scenes[0].entities[0]["a_x"] == 0.0
    assert out.tokens[1].tolist() == done and len(out.scenes[1]) == 0
    assert out.prefix_entities == [1, 0, 0]


def test_forced_prefix_tokens_skip_the_model_without_changing_outputs() -> None:
    auto = build_automaton(FULL, "native")
    room = FULL.read((_examples() / "room.ssl").read_text(encoding="utf-8"))
    runs = []
    for skip in (True, False):
        step = Bigram(auto.vocab_size, seed=8)
        out = decode(
            step, auto, 2, max_length=300, prefix=room, sampling=Sampling(0.8, top_k=20), seed=3, skip_forced=skip
        )
        runs.append(out)
    a, b = runs
    assert all((x == y).all() for x, y in zip(a.tokens, b.tokens, strict=True))
    assert np.array_equal(a.logprob, b.logprob)
    assert a.model_calls < b.model_calls


# -- beam search ----------------------------------------------------------------------------------


def rescore(auto: Automaton, step: Bigram, seq: np.ndarray, cap: int) -> float:
    """The masked log-probability of a sequence, teacher-forced through the model one token at a time."""
    total = 0.0
    for t in range(1, len(seq)):
        b = auto.start(1, cap, backend="torch", prefix=seq[:t].tolist())
        tokens = torch.as_tensor(seq[:t]).unsqueeze(0)
        slots = torch.as_tensor(auto.slot[auto.trace(seq[:t].tolist(), cap)]).long().unsqueeze(0)
        lp = torch.log_softmax(b.apply(step.logits(tokens, slots)).float(), dim=-1)[0, int(seq[t])]
        total += float(lp) if int(b.forced()[0]) < 0 else 0.0
    return total


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_beam_search_scores_are_the_sequences_log_probabilities(profile: str) -> None:
    auto = build_automaton(FULL, profile)
    step = Bigram(auto.vocab_size, seed=9, scale=1.0, bias={auto.tokenizer.part: 2.5})
    caps = np.array([40, 70, 25])
    out = beam_search(step, auto, 3, 4, max_length=caps)  # the cache check in Bigram sees every reorder
    read_back(auto, out, caps)
    for i, seq in enumerate(out.tokens):
        assert np.isclose(out.logprob[i], rescore(auto, step, seq, int(caps[i])), atol=1e-3)
        assert np.isclose(out.logprob[i], out.token_logprobs[i].sum(), atol=1e-4)
    greedy = decode(
        Bigram(auto.vocab_size, seed=9, scale=1.0, bias={auto.tokenizer.part: 2.5}), auto, 3, max_length=caps
    )
    one = decode(step, auto, 3, max_length=caps, beam=1)
    assert all((x == y).all() for x, y in zip(greedy.tokens, one.tokens, strict=True))
    skipped = beam_search(
        Bigram(auto.vocab_size, seed=9, scale=1.0, bias={auto.tokenizer.part: 2.5}),
        auto,
        3,
        4,
        max_length=caps,
        skip_forced=False,
    )
    assert all((x == y).all() for x, y in zip(out.tokens, skipped.tokens, strict=True))


def test_beam_search_argument_checks() -> None:
    auto = build_automaton(FULL, "native")
    with pytest.raises(ValueError, match="GREEDY"):
        decode(Bigram(auto.vocab_size), auto, 1, beam=2, sampling=Sampling(top_p=0.5))
    with pytest.raises(ValueError, match="beam must be >= 1"):
        decode(Bigram(auto.vocab_size), auto, 1, beam=0)


# -- property tests: prefix completion and beam search stay inside the grammar ----------------------


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), beam=st.integers(1, 3), seed=st.integers(0, 2**16))
def test_prefix_completion_and_beams_stay_in_the_grammar(data, beam: int, seed: int) -> None:
    auto = build_automaton(FULL, "native")
    tok = auto.tokenizer
    scene = data.draw(scenes(FULL, max_per_command=1, grid=True))
    full = tok.tokenize(scene).tokens.tolist()
    k = data.draw(st.integers(1, len(full) - 1))
    prefix = full[:k]
    cap = len(full) + data.draw(st.integers(0, 40))
    step = Bigram(auto.vocab_size, seed=seed, scale=2.0)
    sampling = GREEDY if beam > 1 else data.draw(st.sampled_from([GREEDY, Sampling(1.5), Sampling(0.7, top_p=0.5)]))
    out = decode(step, auto, 2, max_length=cap, prefix=prefix, beam=beam, sampling=sampling, seed=seed)
    for seq, sc in zip(out.tokens, out.scenes, strict=True):
        assert seq[:k].tolist() == prefix
        assert auto.accepts(seq, cap)
        assert FULL.read(sc.write()) == sc
        assert tok.tokenize(sc).tokens.tolist() == seq.tolist()  # canonical: it tokenizes back the same


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**16), beam=st.integers(1, 3), n=st.integers(1, 60), ox=st.floats(-20, 20))
def test_ase_prefix_completion_with_an_origin_stays_in_the_grammar(seed: int, beam: int, n: int, ox: float) -> None:
    auto = build_automaton(FULL, "ase")
    origin = (ox, -ox, 0.5)
    rng = np.random.default_rng(seed)
    b = auto.start(1, 200, backend="numpy", origin=origin)
    prefix = [auto.tokenizer.start]
    while len(prefix) < n and not b.finished[0]:
        t = int(np.where(b.mask()[0], rng.random(auto.vocab_size), -1.0).argmax())
        prefix.append(t)
        b.advance(np.array([t]))
    out = decode(Bigram(auto.vocab_size, seed=seed), auto, 2, max_length=200, prefix=prefix, origin=origin, beam=beam)
    read_back(auto, out, 200)
    assert all(seq[: len(prefix)].tolist() == prefix for seq in out.tokens)


# -- the Hugging Face adapter ---------------------------------------------------------------------


def hf_generate(model: Bigram, proc: SceneLogitsProcessor, ids: torch.Tensor, new: int, *, prompt: int = 0):
    """What transformers' greedy generate does with a logits processor: model on (ids, slots), the
    processor on (input_ids, scores), argmax, PAD after EOS (STOP)."""
    stop, pad = proc.automaton.tokenizer.stop, proc.automaton.tokenizer.pad
    done = torch.zeros(ids.shape[0], dtype=torch.bool)
    for _ in range(new):
        slots = proc.slots(ids)
        scores = proc(ids, model.logits(ids[:, prompt:], slots[:, prompt:]))
        nxt = scores.argmax(dim=-1).masked_fill(done, pad)
        done |= nxt == stop
        ids = torch.cat([ids, nxt.unsqueeze(1)], dim=1)
        if done.all():
            break
    return ids


@pytest.mark.parametrize("profile", ["native", "ase"])
@pytest.mark.parametrize("prompt", [0, 3])
def test_hf_adapter_gives_the_tokens_of_decode(profile: str, prompt: int) -> None:
    auto = build_automaton(FULL, profile)
    cap = 90
    origin = (0.05, 0.0, 0.0) if profile == "native" else (10.0, -40.0, 0.0)
    want = decode(Bigram(auto.vocab_size, seed=11), auto, 4, max_length=cap, origin=origin)
    proc = SceneLogitsProcessor(auto, max_length=cap, origin=origin, prompt_length=prompt)
    start = torch.cat([torch.full((4, prompt), 7), torch.full((4, 1), auto.tokenizer.start)], dim=1)
    ids = hf_generate(Bigram(auto.vocab_size, seed=11), proc, start, cap - 1, prompt=prompt)
    for row, seq in zip(ids[:, prompt:].tolist(), want.tokens, strict=True):
        assert row[: len(seq)] == seq.tolist()
        assert all(t == auto.tokenizer.pad for t in row[len(seq) :])
    slots = proc.slots(ids)[:, prompt:]
    for row, sl in zip(slots.tolist(), want.slots, strict=True):
        assert row[: len(sl)] == sl.tolist()


def test_hf_adapter_follows_reordered_rows_and_rejects_illegal_tokens() -> None:
    """Beam search reorders rows between calls: each row's mask is that of its own tokens."""
    auto = build_automaton(FULL, "native")
    rng = np.random.default_rng(2)
    proc = SceneLogitsProcessor(auto, max_length=80, sampling=Sampling(top_k=5))
    ids = torch.full((5, 1), auto.tokenizer.start)
    for t in range(40):
        scores = proc(ids, torch.from_numpy(rng.normal(size=(5, auto.vocab_size)).astype(np.float32)))
        for row, s in zip(ids.tolist(), scores, strict=True):
            m = mask_of(auto, row, 80)
            assert (torch.isfinite(s).numpy() <= m).all() and torch.isfinite(s).sum() <= 5
        nxt = torch.distributions.Categorical(logits=scores).sample()
        ids = torch.cat([ids, nxt.unsqueeze(1)], dim=1)
        if t % 5 == 2:
            ids = ids[torch.from_numpy(rng.integers(0, 5, 5))]
    tok = auto.tokenizer
    fresh = SceneLogitsProcessor(auto, max_length=80)
    fresh(torch.tensor([[tok.start, tok.part]] * 2), torch.zeros(2, auto.vocab_size))
    with pytest.raises(DecodeError, match=r"row 1, position 2: after PART a command token is expected"):
        fresh(
            torch.tensor([[tok.start, tok.part, tok.command_token["make_wall"]], [tok.start, tok.part, tok.start]]),
            torch.zeros(2, auto.vocab_size),
        )
    with pytest.raises(DecodeError, match="every row starts with START"):
        SceneLogitsProcessor(auto)(torch.tensor([[tok.part]]), torch.zeros(1, auto.vocab_size))


def test_filter_logits_matches_choose() -> None:
    """Sampling from softmax(filter_logits(z)) picks among what choose can pick."""
    from sslang.decoding import choose

    g = torch.Generator().manual_seed(0)
    z = torch.randn(64, 50, generator=g) * 3
    z[:, ::3] = float("-inf")
    for s in (Sampling(0.5), Sampling(top_k=4), Sampling(1.2, top_p=0.3), Sampling(2.0, 7, 0.8), GREEDY):
        kept = torch.isfinite(filter_logits(z, s))
        for _ in range(5):
            pick = choose(z, s, torch.rand(64, generator=g))
            assert kept.gather(1, pick.unsqueeze(1)).all()


# -- continuous batching --------------------------------------------------------------------------


class BigramRows:
    """Bigrams as a RowModel: each row at its own position, with its scene's own Bigram (the payload;
    none: ``default``), so a row that attends to the wrong scene or position is caught."""

    def __init__(self, default: Bigram, rows: int):
        self.default, self.pos = default, torch.zeros(rows, dtype=torch.long)
        self.models: list = [default] * rows
        self.admitted: list = []

    def admit(self, row, payload):
        self.pos[row] = 0
        self.models[row] = payload if isinstance(payload, Bigram) else self.default
        self.admitted.append(payload)

    def keep(self, rows):
        self.pos = self.pos[rows]
        self.models = [self.models[int(i)] for i in rows]

    def step(self, tokens, slots):
        assert len(tokens) == len(self.pos)
        self.pos += 1  # each row has now seen pos tokens: these are the logits of position pos
        return torch.stack(
            [
                m.by_token[t] + m.by_position[p] + s.float() * 0.01 + m.bias
                for m, t, s, p in zip(self.models, tokens, slots, self.pos, strict=True)
            ]
        )


@pytest.mark.parametrize("sampling", [GREEDY, Sampling(temperature=1.0, top_p=0.9)])
@pytest.mark.parametrize("rows", [1, 3, 8])
def test_decode_stream_gives_each_scene_what_it_decodes_alone(sampling: Sampling, rows: int) -> None:
    # Continuous batching changes when a scene runs, never what it writes: each result is the
    # scene decoded alone by decode() with its own seed, whatever the rows and the order.
    from sslang.decoding import StreamItem, decode_stream

    auto = build_automaton(load_language(), "native")
    models = [Bigram(auto.vocab_size, seed=k, bias={auto.tokenizer.stop: -1.0}) for k in range(7)]
    items = [StreamItem(payload=m, seed=100 + k, origin=(0.5 * k, 0.0, 0.0)) for k, m in enumerate(models)]
    got = dict(decode_stream(BigramRows(models[0], rows), auto, items, rows, max_length=90, sampling=sampling))
    assert sorted(got) == list(range(7))
    lengths = set()
    for k, item in enumerate(items):
        alone = decode(item.payload, auto, 1, max_length=90, sampling=sampling, seed=item.seed, origin=item.origin)
        assert got[k].tokens[0].tolist() == alone.tokens[0].tolist()
        assert np.allclose(got[k].token_logprobs[0], alone.token_logprobs[0], atol=1e-5)
        assert got[k].scenes[0] == alone.scenes[0] and got[k].origins == alone.origins
        lengths.add(len(alone.tokens[0]))
    assert len(lengths) > 2  # scenes of different lengths: rows were refilled at different steps


def test_decode_stream_draws_items_only_as_rows_free_up_and_keeps_prefixes() -> None:
    from sslang.decoding import StreamItem, decode_stream

    auto = build_automaton(load_language(), "native")
    model = Bigram(auto.vocab_size, seed=5, bias={auto.tokenizer.stop: -1.0})
    walls = load_language().read(
        "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0"
    )
    pulled: list[int] = []

    def items():
        for k in range(6):
            pulled.append(k)
            yield StreamItem(payload=k, prefix=walls if k % 2 else None, seed=k)

    rows = BigramRows(model, 2)
    seen = []
    for k, out in decode_stream(rows, auto, items(), 2, max_length=120):
        # at most the two running and the one just drawn into the freed row
        assert len(pulled) <= len(seen) + 3
        seen.append(k)
        read_back(auto, out, 120)
        if k % 2:
            assert out.prefix_entities == [1] and out.scenes[0][0] == walls[0]
    assert sorted(seen) == list(range(6)) and rows.admitted == list(range(6))
    assert list(decode_stream(BigramRows(model, 2), auto, [], 2)) == []


def test_decode_stream_raises_at_the_step_on_bad_logits() -> None:
    from sslang.decoding import StreamItem, decode_stream

    auto = build_automaton(load_language(), "native")

    class Broken(BigramRows):
        def step(self, tokens, slots):
            out = super().step(tokens, slots)
            if int(self.pos.max()) >= 5:
                out[0] = float("nan")
            return out

    with pytest.raises(DecodeError, match=r"step \d+: .*row 0"):
        list(decode_stream(Broken(Bigram(auto.vocab_size), 2), auto, [StreamItem(), StreamItem()], 2, max_length=60))


# -- drafting (speculative decoding) ---------------------------------------------------------------


class DraftBigram(Bigram):
    """A Bigram with ``verify`` and ``rewind``: its cache is the [B, t] tokens it has run, so a
    rewind that keeps a rejected draft, or a call that skips a committed token, is caught."""

    def __init__(self, *args, oracle: np.ndarray | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.oracle = None if oracle is None else torch.as_tensor(oracle)  # a program it writes: +20 on its tokens
        self.positions = 0

    def logits_at(self, tokens, slots, p):
        """The logits after position ``p`` (0-based): those Bigram gives for the prefix tokens[:, : p + 1]."""
        z = self.by_token[tokens[:, p]] + self.by_position[p + 1] + slots[:, p : p + 1].float() * 0.01 + self.bias
        if self.oracle is not None and p + 1 < len(self.oracle):
            z[:, self.oracle[p + 1]] += 20.0
        return z

    def logits(self, tokens, slots):
        return self.logits_at(tokens, slots, tokens.shape[1] - 1)

    def verify(self, tokens, slots, cache, n):
        seen = 0 if cache is None else cache.shape[1]
        if cache is not None:
            assert torch.equal(cache, tokens[:, :seen])
        assert tokens.shape[1] - seen >= n  # every position asked for is run now
        self.calls += 1
        self.positions += tokens.shape[1] - seen
        z = torch.stack([self.logits_at(tokens, slots, p) for p in range(tokens.shape[1] - n, tokens.shape[1])], 1)
        return z, tokens.clone()

    def __call__(self, tokens, slots, cache):
        z, cache = self.verify(tokens, slots, cache, 1)
        return z[:, 0], cache

    @staticmethod
    def rewind(cache, length):
        return cache[:, :length]


@pytest.mark.parametrize("profile", ["native", "ase"])
@pytest.mark.parametrize("sampling", [GREEDY, Sampling(temperature=0.9, top_p=0.8)], ids=["greedy", "top-p"])
@pytest.mark.parametrize("rows", [1, 3])
def test_drafting_gives_the_plain_loops_tokens(profile: str, sampling: Sampling, rows: int) -> None:
    # Drafts change how many calls a scene takes, never what it writes: with the same seed every
    # token and log-probability is the plain loop's, for any draft length, with prefixes and origins.
    auto = build_automaton(FULL, profile)
    room = FULL.read((_examples() / "room.ssl").read_text(encoding="utf-8"))
    origins = [(0.5 * k, -0.25 * k, 0.0) for k in range(rows)]
    prefix = [Scene(room.entities[:2], FULL)] + [None] * (rows - 1)
    bias = {auto.tokenizer.stop: -2.0, auto.tokenizer.part: 1.0}
    kw = dict(max_length=150, sampling=sampling, seed=5, origin=origins, prefix=prefix)
    plain = decode(DraftBigram(auto.vocab_size, seed=3, scale=0.7, bias=bias), auto, rows, **kw)
    for draft in (1, 3, 8, 70):
        step = DraftBigram(auto.vocab_size, seed=3, scale=0.7, bias=bias)
        out = decode(step, auto, rows, draft=draft, compact=True, **kw)
        assert [t.tolist() for t in out.tokens] == [t.tolist() for t in plain.tokens]
        for a, b in zip(out.token_logprobs, plain.token_logprobs, strict=True):
            assert np.allclose(a, b, atol=1e-5)
        assert out.scenes == plain.scenes and out.prefix_entities == plain.prefix_entities
        read_back(auto, out, 150)


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_drafts_of_repeated_values_are_kept(profile: str) -> None:
    # A model that writes the apartment example: its walls start where the last one ended and share
    # height and thickness, so most drafts are kept and the scene takes far fewer calls.
    auto = build_automaton(FULL, profile)
    scene = FULL.read((_examples() / "apartment.ssl").read_text(encoding="utf-8"))
    program = auto.tokenizer.tokenize(scene).tokens
    n = len(program) + 5
    plain_step = DraftBigram(auto.vocab_size, seed=1, scale=0.1, oracle=program)
    plain = decode(plain_step, auto, 1, max_length=n)
    assert plain.tokens[0].tolist() == program.tolist()
    step = DraftBigram(auto.vocab_size, seed=1, scale=0.1, oracle=program)
    out = decode(step, auto, 1, max_length=n, draft=6)
    assert out.tokens[0].tolist() == program.tolist()
    assert out.model_calls < 0.7 * plain.model_calls
    assert step.positions <= 7 * out.model_calls  # at most 6 drafts a call, and the pick before them


def test_bad_logits_at_a_drafted_position_raise_at_that_step() -> None:
    auto = build_automaton(FULL, "native")
    scene = FULL.read((_examples() / "room.ssl").read_text(encoding="utf-8"))
    program = auto.tokenizer.tokenize(scene).tokens
    step = DraftBigram(auto.vocab_size, scale=0.1, oracle=program)
    inner = step.logits_at

    def poisoned(tokens, slots, p):
        z = inner(tokens, slots, p)
        if p == 12:  # the logits of position 13: NaN on an allowed token
            z[:, int(program[13])] = float("nan")
        return z

    step.logits_at = poisoned
    with pytest.raises(DecodeError, match=r"step 13: row 0 \(state \d+: .*\): .*NaN"):
        decode(step, auto, 1, max_length=len(program) + 5, draft=6)


def test_draft_needs_a_step_that_can_verify_and_rewind() -> None:
    auto = build_automaton(load_language(), "native")
    with pytest.raises(ValueError, match="draft needs a step function with verify"):
        decode(Bigram(auto.vocab_size), auto, 1, max_length=20, draft=4)
    with pytest.raises(ValueError, match="draft must be >= 0"):
        decode(Bigram(auto.vocab_size), auto, 1, max_length=20, draft=-1)
