"""The decode loop with random-logits step functions: validity, caps, forced tokens, confidences."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sslang import available_extensions, load_language  # noqa: E402
from sslang.automaton import Automaton, build_automaton  # noqa: E402
from sslang.decoding import GREEDY, Sampling, choose, decode  # noqa: E402

FULL = load_language(tuple(available_extensions()))


class BigramStep:
    """Logits that depend only on the prefix (last token and position): a deterministic stand-in model.

    Counts calls and the positions it is shown, as a model with a cache would process them.
    """

    def __init__(self, vocab: int, seed: int = 0, scale: float = 3.0):
        g = torch.Generator().manual_seed(seed)
        self.by_token = torch.randn(vocab, vocab, generator=g) * scale
        self.by_position = torch.randn(4096, vocab, generator=g)
        self.calls = 0
        self.positions = 0

    def __call__(self, tokens, slots, cache):
        seen = 0 if cache is None else cache
        self.calls += 1
        self.positions += tokens.shape[1] - seen
        t = tokens.shape[1]
        return self.by_token[tokens[:, -1]] + self.by_position[t] + slots[:, -1:].float() * 0.01, t


class AdversarialStep:
    """Random logits pushed toward what the grammar forbids (STOP, out-of-range ids, wrong slots)."""

    def __init__(self, auto: Automaton, batch: int, caps: np.ndarray, seed: int, mode: str):
        self.auto, self.mode = auto, mode
        self.g = torch.Generator().manual_seed(seed)
        self.batch = auto.start(batch, caps, backend="torch")  # the model's own view of the prefixes
        self.seen = 1
        tok = auto.tokenizer
        self.special = torch.tensor([tok.part, tok.stop, *tok.command_token.values()])

    def __call__(self, tokens, slots, cache):
        for j in range(self.seen, tokens.shape[1]):
            self.batch.advance(tokens[:, j])
        self.seen = tokens.shape[1]
        b, v = tokens.shape[0], self.auto.vocab_size
        logits = torch.randn(b, v, generator=self.g) * 4
        forbidden = ~self.batch.mask()
        if self.mode == "forbidden":
            logits += forbidden * 30.0
        elif self.mode == "stop":
            logits[:, self.auto.tokenizer.stop] += 25.0
        elif self.mode == "high-ids":
            logits[:, -400:] += 20.0  # past the end of narrow fields (lengths, enums, classes)
        elif self.mode == "wrong-slot":
            logits[:, self.special] += 20.0
        return logits, cache


def check_sequences(auto: Automaton, out, caps: np.ndarray) -> None:
    tok = auto.tokenizer
    lang = auto.language
    for i, seq in enumerate(out.tokens):
        assert seq[0] == tok.start and seq[-1] == tok.stop and len(seq) <= caps[i]
        assert (out.slots[i] == auto.slot[auto.trace(seq, int(caps[i]))]).all()
        scene = out.scenes[i]
        assert lang.read(scene.write()) == scene  # the ordinary reader accepts it
        if tok.profile == "native":
            assert (tok.tokenize(scene).tokens == seq).all()  # canonical: tokenize(detokenize(t)) == t
        assert len(out.entity_logprobs[i]) == len(scene)


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_decodes_parse_and_respect_caps(profile: str) -> None:
    auto = build_automaton(FULL, profile)
    caps = np.array([2, 3, 12, 40, 99, 300, 2048, 17])
    out = decode(
        BigramStep(auto.vocab_size), auto, len(caps), max_length=caps, sampling=Sampling(temperature=1.5), seed=3
    )
    check_sequences(auto, out, caps)
    assert [len(t) for t in out.tokens][:2] == [2, 2]


@pytest.mark.parametrize(
    "sampling",
    [GREEDY, Sampling(temperature=0.7), Sampling(top_k=5), Sampling(top_p=0.5), Sampling(2.0, top_k=50, top_p=0.9)],
    ids=["greedy", "temperature", "top-k", "top-p", "all"],
)
def test_forced_tokens_do_not_change_outputs(sampling: Sampling) -> None:
    auto = build_automaton(FULL, "native")
    caps = np.array([2, 13, 60, 150, 400, 33])
    runs = []
    for skip in (True, False):
        step = BigramStep(auto.vocab_size, seed=5)
        out = decode(step, auto, len(caps), max_length=caps, sampling=sampling, seed=9, skip_forced=skip)
        runs.append((out, step))
    (a, sa), (b, sb) = runs
    for x, y in zip(a.tokens, b.tokens, strict=True):
        assert (x == y).all()
    for x, y in zip(a.token_logprobs, b.token_logprobs, strict=True):
        assert (x == y).all()
    assert a.model_calls < b.model_calls  # finished sequences and forced STOPs skip the model
    assert (sa.calls, sb.calls) == (a.model_calls, b.model_calls)


def test_forced_tokens_inside_entities_skip_the_model() -> None:
    """After make_wall_prim only make_wall_prim may follow: its command token is forced."""
    auto = build_automaton(FULL, "native")
    tok = auto.tokenizer
    prefix = [tok.part, tok.command_token["make_wall"]] + [tok.value_offset] * 8
    prefix += [tok.part, tok.command_token["make_wall_prim"], tok.value_offset] + [tok.value_offset] * 6

    class Teacher(BigramStep):
        def __call__(self, tokens, slots, cache):
            logits, cache = super().__call__(tokens, slots, cache)
            t = tokens.shape[1]
            if t <= len(prefix):
                logits[:, prefix[t - 1]] += 1000.0
            else:
                logits[:, tok.part] += 1000.0  # another entity, always
            return logits, cache

    out = decode(Teacher(auto.vocab_size), auto, 1, max_length=60, seed=0)
    seq = out.tokens[0]
    assert seq[1 : 1 + len(prefix)].tolist() == prefix
    after = seq[1 + len(prefix) :]
    assert after[0] == tok.part and after[1] == tok.command_token["make_wall_prim"]
    assert out.token_logprobs[0][2 + len(prefix)] == 0.0  # the forced command token costs nothing
    assert out.model_calls < len(seq) - 1


def test_entity_confidences_sum_token_logprobs() -> None:
    auto = build_automaton(FULL, "native")
    out = decode(
        BigramStep(auto.vocab_size, scale=1.0), auto, 4, max_length=300, sampling=Sampling(temperature=1.0), seed=1
    )
    for lp, ent, seq, slots in zip(out.token_logprobs, out.entity_logprobs, out.tokens, out.slots, strict=True):
        assert lp[0] == 0.0 and (lp <= 0).all()
        parts = np.flatnonzero(slots == auto.tokenizer.part_slot)
        assert len(ent) == len(parts)
        assert np.isclose(ent.sum() + lp[-1], lp.sum())  # every token but START and STOP is in an entity
        assert (ent <= 0).all()
        assert seq[-1] == auto.tokenizer.stop


def test_choose_never_picks_a_masked_token() -> None:
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(512, 300, generator=g) * 20
    allowed = torch.rand(512, 300, generator=g) < 0.02
    allowed[:, 7] = True
    masked = logits.masked_fill(~allowed, float("-inf"))
    for s in (GREEDY, Sampling(0.1), Sampling(10.0), Sampling(top_k=3), Sampling(top_p=0.05), Sampling(5.0, 2, 0.3)):
        for u in (torch.zeros(512), torch.full((512,), 1 - 2**-24), torch.rand(512, generator=g)):
            picked = choose(masked, s, u)
            assert allowed.gather(1, picked.unsqueeze(1)).all()


def test_sampling_validates() -> None:
    with pytest.raises(ValueError, match="top_p"):
        Sampling(top_p=0.0)
    with pytest.raises(ValueError, match="temperature"):
        Sampling(temperature=-1.0)


def test_half_precision_logits() -> None:
    auto = build_automaton(FULL, "ase")

    def step(tokens, slots, cache):
        return torch.randn(tokens.shape[0], auto.vocab_size).half(), cache

    out = decode(step, auto, 3, max_length=80, sampling=Sampling(top_p=0.5), seed=2)
    check_sequences(auto, out, np.full(3, 80))


MODES = ["forbidden", "stop", "high-ids", "wrong-slot", "plain"]


def fuzz(n_decodes: int, batch: int, seed: int) -> int:
    rng = np.random.default_rng(seed)
    done = 0
    k = 0
    while done < n_decodes:
        profile = ("native", "ase")[k % 2]
        auto = build_automaton(FULL, profile)
        mode = MODES[k % len(MODES)]
        # Mixed caps in one batch: tiny, mid-entity, a few long ones.
        caps = np.concatenate(
            [
                rng.integers(2, 16, batch // 4),
                rng.integers(16, 120, batch - batch // 4 - 2),
                rng.integers(120, 600, 2),
            ]
        )
        temperature = float(np.exp(rng.uniform(np.log(0.1), np.log(10.0))))
        top_p = float(rng.choice([1.0, 0.5, 0.9]))
        top_k = int(rng.choice([0, 0, 20]))
        out = decode(
            AdversarialStep(auto, batch, caps, seed + k, mode),
            auto,
            batch,
            max_length=caps,
            sampling=Sampling(temperature, top_k, top_p),
            seed=seed + k,
            skip_forced=bool(k % 3),
        )
        check_sequences(auto, out, caps)
        done += batch
        k += 1
    return done


def test_adversarial_decodes() -> None:
    assert fuzz(4000, 250, seed=100) >= 4000


@pytest.mark.slow
def test_adversarial_decodes_full() -> None:
    # 10^5 decodes (a few minutes): opt in with `pytest -m slow`.
    assert fuzz(100_000, 500, seed=1000) >= 100_000
